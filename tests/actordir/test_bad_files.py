"""Files of the wrong encoding, type or kind are one problem naming the file and field, never a traceback."""

import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from tests.actordir.tiny import make_tiny_actor
from trainer.actordir import check_actor
from trainer.actordir.cli import check
from trainer.training.runs import RunError, read_options


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("actor") / "tiny"
    make_tiny_actor(root)
    for shot_toml in root.glob("shots/*/shot.toml"):  # edits below must not also show as checksum mismatches
        text = shot_toml.read_text()
        shot_toml.write_text(text[: text.index("[sha256]")])
    return root


@pytest.fixture
def actor_dir(pristine, tmp_path):
    target = tmp_path / "tiny"
    shutil.copytree(pristine, target)
    return target


MESH_HEAD = "format = 1\nvertex_count = 120\n"


@pytest.mark.parametrize(
    "file, content, expected",
    [
        ("mesh.toml", MESH_HEAD.encode() + b'note = "caf\xe9"\n', "not UTF-8 text: byte 0xe9 on line 3"),
        ("actor.toml", b'name = "caf\xe9"\n', "not UTF-8 text: byte 0xe9 on line 1"),
        ("shots/rom_01/shot.toml", b'kind = "rom"\nsplit = "train"\nnotes = "\xe9"\n', "not UTF-8 text"),
        ("mesh.toml", (MESH_HEAD + "regions = 5\n").encode(), "field regions: expected a table ([regions]), got 5"),
        ("mesh.toml", (MESH_HEAD + 'animated = "all"\n').encode(), "field animated: expected a table"),
        ("mesh.toml", b'vertex_count = "120"\n', "field vertex_count: expected an integer, got '120'"),
        ("mesh.toml", (MESH_HEAD + '[animated]\nvertices = "all"\n').encode(), "expected a list of integer"),
    ],
    ids=["mesh-latin1", "actor-latin1", "shot-latin1", "regions-int", "animated-str", "count-str", "vertices-str"],
)
def test_bad_toml_is_one_problem_naming_file_and_field(actor_dir, file, content, expected):
    (actor_dir / file).write_bytes(content)
    problems = check_actor(actor_dir)
    assert len(problems) == 1 and problems[0].file == file, problems
    assert expected in str(problems[0])
    result = CliRunner().invoke(check, [str(actor_dir), "--no-progress"])
    assert result.exit_code == 1 and expected in result.output and "Traceback" not in result.output


def test_an_npz_saved_as_vertices_npy(actor_dir):
    vertices = actor_dir / "shots" / "rom_01" / "vertices.npy"
    with open(vertices, "wb") as fh:
        np.savez(fh, vertices=np.zeros((6, 120, 3), "f4"))
    (problem,) = check_actor(actor_dir)
    assert problem.file == "shots/rom_01/vertices.npy" and problem.shot == "rom_01"
    assert "an .npz archive saved under a .npy name" in problem.message


@pytest.mark.parametrize(
    "text, expected",
    [("[1, 2]", "got a JSON list"), ('{"options": ', "not valid JSON"), ('{"options": {}}', "missing 'actor_dir'")],
)
def test_a_damaged_options_json_names_the_file(tmp_path, text, expected):
    (tmp_path / "options.json").write_text(text)
    with pytest.raises(RunError, match=expected) as error:
        read_options(tmp_path)
    assert str(tmp_path / "options.json") in str(error.value)
