"""Shots in another unit, up axis or vertex order fail `trainer check`, and `trainer fit` refuses them."""

import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from formats.pointcache import write_npy
from tests.actordir.tiny import make_tiny_actor
from trainer.actordir import ActorDirError, check_actor
from trainer.actordir.cli import check
from trainer.training.options import load_options
from trainer.training.train import fit


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("actor") / "tiny"
    make_tiny_actor(root)
    for shot_toml in root.glob("shots/*/shot.toml"):  # the edits below must not also be checksum mismatches
        text = shot_toml.read_text()
        shot_toml.write_text(text[: text.index("[sha256]")])
    return root


@pytest.fixture
def actor_dir(pristine, tmp_path):
    target = tmp_path / "tiny"
    shutil.copytree(pristine, target)
    return target


def metres(v):
    return v * 0.01


def millimetres(v):
    return v * 10.0


def z_up(v):
    return np.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)  # +Y up turned into +Z up


def reordered(v):
    return v[:, np.random.default_rng(0).permutation(v.shape[1])]


def small_turn(v):
    angle = np.radians(5.0)  # a little head motion left in: legal
    c, s = np.cos(angle), np.sin(angle)
    return v @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float32).T


CASES = [
    (metres, "bad_units", "shot facs_01 looks like metres (x100 smaller than mesh.obj)"),
    (millimetres, "bad_units", "shot facs_01 looks like millimetres (x10 larger than mesh.obj)"),
    (z_up, "bad_axes", "shot facs_01 is turned 90 degrees about -X against mesh.obj: another up axis"),
    (reordered, "bad_correspondence", "shot facs_01: vertices do not correspond to mesh.obj's"),
]


def break_shot(actor_dir, transform, shot="facs_01"):
    path = actor_dir / "shots" / shot / "vertices.npy"
    write_npy(path, transform(np.load(path)).astype(np.float32))


@pytest.mark.parametrize("transform, code, message", CASES, ids=[c[0].__name__ for c in CASES])
def test_check_names_the_shot_and_what_is_wrong(actor_dir, transform, code, message):
    break_shot(actor_dir, transform)
    (problem,) = check_actor(actor_dir)
    assert (problem.code, problem.shot, problem.file) == (code, "facs_01", "shots/facs_01/vertices.npy")
    assert message in problem.message
    result = CliRunner().invoke(check, [str(actor_dir), "--no-progress"])
    assert result.exit_code == 1 and message in result.output


def test_a_little_head_motion_and_the_clean_actor_pass(actor_dir):
    assert check_actor(actor_dir) == []
    break_shot(actor_dir, small_turn)
    assert check_actor(actor_dir) == []


@pytest.mark.parametrize("transform", [metres, reordered], ids=["metres", "reordered"])
def test_fit_refuses_what_check_refuses_before_a_run_folder(actor_dir, tmp_path, transform):
    break_shot(actor_dir, transform)
    options = load_options("tiny", None, {"runs_dir": str(tmp_path / "runs"), "cache_dir": str(tmp_path / "c")})
    with pytest.raises(ActorDirError) as refused:
        fit(actor_dir, options, quiet=True)
    assert [p.code for p in refused.value.problems] == [p.code for p in check_actor(actor_dir)]
    assert not (tmp_path / "runs").exists()
