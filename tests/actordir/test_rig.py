"""rig/ in an actor_dir (formats.rig): round trips, and `trainer check` naming file and field of each problem."""

import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from formats.mesh import write_obj
from formats.rig import ActorRig, RigError, load_rig, read_rig, write_rig
from formats.toml import read_toml, write_toml
from protocol.rig import Rig, RigTarget
from tests.actordir.tiny import make_tiny_actor, tiny_template
from trainer.actordir import check_actor, load_actor
from trainer.actordir.cli import check


def tiny_rig(count: int | None = None) -> ActorRig:
    template = tiny_template()
    v = template.vertex_count
    rng = np.random.default_rng(5)
    targets = (
        RigTarget("jawOpen", (0.0, 1.0), "jawOpen", "jaw"),
        RigTarget("smile_L", (0.0, 1.0), "mouthSmileLeft", "mouth", "smile_R"),
        RigTarget("smile_R", (0.0, 1.0), "mouthSmileRight", "mouth", "smile_L"),
        RigTarget("lipTwist", (-1.0, 1.0)),
    )
    return ActorRig("tiny", Rig(targets), rng.normal(0, 0.2, (len(targets), count or v, 3)).astype(np.float32))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("actor") / "tiny"
    make_tiny_actor(root)
    write_rig(root, tiny_rig())
    return root


@pytest.fixture
def actor_dir(pristine, tmp_path):
    target = tmp_path / "tiny"
    shutil.copytree(pristine, target)
    return target


def _problems(actor_dir):
    return [(p.code, p.file, p.field) for p in check_actor(actor_dir, decode="none")]


def test_the_rig_round_trips_and_loads_with_the_actor(actor_dir):
    expected = tiny_rig()
    actor = load_actor(actor_dir, decode="none")
    assert actor.rig.rig == expected.rig and actor.rig.name == "tiny"
    np.testing.assert_array_equal(actor.rig.deltas, expected.deltas)
    toml = read_toml(actor_dir / "rig" / "rig.toml")
    assert [t["name"] for t in toml["target"]] == expected.names
    assert "arkit" not in toml["target"][3]  # no ARKit curve: the key is left out, not written empty


def test_a_target_given_as_an_obj_is_its_delta_from_rest(actor_dir):
    template = tiny_template()
    rig = tiny_rig()
    write_obj(actor_dir / "rig" / "twist.obj", template.with_vertices(template.vertices + rig.deltas[3]))
    toml = read_toml(actor_dir / "rig" / "rig.toml")
    toml["target"][3]["obj"] = "twist.obj"
    write_toml(actor_dir / "rig" / "rig.toml", toml)
    data = np.load(actor_dir / "rig" / "targets.npz")
    np.savez(actor_dir / "rig" / "targets.npz", **{k: data[k] for k in data.files if k != "lipTwist"})
    loaded = load_actor(actor_dir, decode="none").rig
    np.testing.assert_allclose(loaded.deltas[3], rig.deltas[3], atol=1e-5)


def test_no_rig_is_fine(tmp_path):
    make_tiny_actor(tmp_path / "plain", shots=(("a", "rom", "train", 3), ("b", "in_character", "val", 3)))
    assert load_actor(tmp_path / "plain", decode="none").rig is None


def test_targets_not_matching_the_mesh(actor_dir):
    write_rig(actor_dir, tiny_rig(count=tiny_template().vertex_count - 1))
    problems = _problems(actor_dir)
    assert ("rig_vertex_count", "rig/targets.npz", "jawOpen") in problems and len(problems) == 4


def test_an_obj_target_with_other_faces(actor_dir):
    template = tiny_template()
    flipped = template.triangles[:, ::-1].copy()
    write_obj(actor_dir / "rig" / "jaw.obj", type(template)(template.vertices, flipped))
    toml = read_toml(actor_dir / "rig" / "rig.toml")
    toml["target"][0]["obj"] = "jaw.obj"
    write_toml(actor_dir / "rig" / "rig.toml", toml)
    problems = _problems(actor_dir)
    assert ("rig_topology", "rig/jaw.obj", "target[0].obj") in problems
    assert ("rig_unused_target", "rig/targets.npz", None) in problems  # jawOpen's array no longer used


def test_nan_targets(actor_dir):
    rig = tiny_rig()
    rig.deltas[1, 7, 2] = np.nan
    write_rig(actor_dir, rig)
    problems = check_actor(actor_dir, decode="none")
    assert [(p.code, p.file, p.field) for p in problems] == [("rig_not_finite", "rig/targets.npz", "smile_L")]
    assert "vertex 7" in problems[0].message


@pytest.mark.parametrize(
    "edit, code, field",
    [
        (lambda t: t[1].update(name="jawOpen"), "rig_duplicate", "target[1].name"),
        (lambda t: t[0].update(arkit="jawOpened"), "rig_arkit", "target[0].arkit"),
        (lambda t: t[2].update(arkit="mouthSmileLeft"), "rig_arkit", "target[2].arkit"),
        (lambda t: t[0].update(range=[1.0, 0.0]), "rig_range", "target[0].range"),
        (lambda t: t[0].update(range=[0.0, float("nan")]), "rig_range", "target[0].range"),
        (lambda t: t[2].update(pair="jawOpen"), "rig_pair", "target[1].pair"),
        (lambda t: t[3].update(name="other"), "rig_missing_target", "target[3]"),
    ],
)
def test_rig_toml_problems_name_the_field(actor_dir, edit, code, field):
    toml = read_toml(actor_dir / "rig" / "rig.toml")
    edit(toml["target"])
    write_toml(actor_dir / "rig" / "rig.toml", toml)
    problems = _problems(actor_dir)
    assert (code, "rig/rig.toml", field) in problems
    with pytest.raises(RigError, match="rig.toml"):
        load_rig(actor_dir, tiny_template().vertices)


def test_trainer_check_prints_the_rig_problem(actor_dir):
    rig = tiny_rig()
    rig.deltas[0] = np.inf
    write_rig(actor_dir, rig)
    result = CliRunner().invoke(check, [str(actor_dir), "--decode", "none"])
    assert result.exit_code == 1
    assert "rig/targets.npz, field jawOpen: target 'jawOpen'" in result.output


def test_read_rig_reports_nothing_without_a_rig_dir(tmp_path):
    problems = []
    assert read_rig(tmp_path, tiny_template().vertices, None, lambda *a, **k: problems.append(a)) is None
    assert problems == []
