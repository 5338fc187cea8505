"""Damage the decoder reports and digest mismatches stop `trainer check` and `trainer fit` alike.

Every case is a small broken copy of the tiny actor; fit must refuse it before a run folder exists.
"""

import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from formats.media import open_frames
from tests.actordir.tiny import make_tiny_actor
from tests.capture.media import write_images
from trainer.actordir import ActorDirError, check_actor
from trainer.actordir.cli import check
from trainer.training.dataset import load_split
from trainer.training.options import load_options
from trainer.training.train import fit


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("actor") / "tiny"
    make_tiny_actor(root)
    return root


@pytest.fixture
def actor_dir(pristine, tmp_path):
    target = tmp_path / "tiny"
    shutil.copytree(pristine, target)
    return target


def strip_checksums(actor_dir):
    for shot_toml in actor_dir.glob("shots/*/shot.toml"):
        text = shot_toml.read_text()
        shot_toml.write_text(text[: text.index("[sha256]")])


def flip_a_byte_in_the_video(actor_dir, shot="scene_01"):
    video = actor_dir / "shots" / shot / "video.mkv"
    data = bytearray(video.read_bytes())
    data[len(data) // 2] ^= 0x55
    video.write_bytes(bytes(data))
    return video


def refused_by_fit(actor_dir, tmp_path) -> ActorDirError:
    options = load_options("tiny", None, {"runs_dir": str(tmp_path / "runs"), "cache_dir": str(tmp_path / "cache")})
    with pytest.raises(ActorDirError) as refused:
        fit(actor_dir, options, quiet=True)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir()), "fit left a run folder"
    return refused.value


def test_a_flipped_byte_in_ffv1_is_damage_for_check_and_fit(actor_dir, tmp_path):
    strip_checksums(actor_dir)  # the decoder's own report must be enough, without a digest to compare
    video = flip_a_byte_in_the_video(actor_dir)
    with open_frames(video) as source:  # OpenCV alone decodes every frame without an error
        assert len(list(source)) == source.frame_count
    (problem,) = check_actor(actor_dir)
    assert problem.shot == "scene_01" and problem.code == "truncated_video" and problem.frame is not None
    assert "damaged video: the decoder reports" in problem.message and "slice CRC mismatch" in problem.message
    result = CliRunner().invoke(check, [str(actor_dir), "--no-progress"])
    assert result.exit_code == 1 and "slice CRC mismatch" in result.output
    assert "slice CRC mismatch" in str(refused_by_fit(actor_dir, tmp_path))


def test_a_checksum_mismatch_stops_fit_as_it_stops_check(actor_dir, tmp_path):
    vertices = actor_dir / "shots" / "facs_01" / "vertices.npy"
    data = np.load(vertices)
    data[2] += 0.5  # a legal file with other numbers: only the digest can tell
    np.save(vertices, data)
    codes = [p.code for p in check_actor(actor_dir)]
    assert codes == ["checksum_mismatch"]
    error = refused_by_fit(actor_dir, tmp_path)
    assert [p.code for p in error.problems] == ["checksum_mismatch"] and "facs_01" in str(error)


@pytest.mark.parametrize("damage", ["cut", "not_png"])
def test_a_bad_frame_in_the_middle_of_an_image_sequence(actor_dir, tmp_path, damage):
    strip_checksums(actor_dir)
    shot = actor_dir / "shots" / "rom_01"
    with open_frames(shot / "video.mkv") as source:
        count = source.frame_count
    (shot / "video.mkv").unlink()
    frames = write_images(shot / "frames", frames=count, size=(64, 48))
    bad = frames / f"{count // 2:06d}.png"
    bad.write_bytes(bad.read_bytes()[:50] if damage == "cut" else b"not a picture at all")
    (problem,) = check_actor(actor_dir)
    assert problem.file.endswith(bad.name) and problem.frame == count // 2 and problem.shot == "rom_01"
    refused_by_fit(actor_dir, tmp_path)


def test_a_truncated_frame_cache_entry_is_rebuilt(actor_dir, tmp_path):
    from trainer.actordir import load_actor

    actor = load_actor(actor_dir)
    cache = tmp_path / "cache"
    first = load_split(actor, actor_dir, actor.train_shots, (24, 32), cache, "train")
    want = np.array(first.images)
    (entry,) = cache.glob("*.npy")
    del first
    entry.write_bytes(entry.read_bytes()[:-100])  # damaged after it was written
    again = load_split(actor, actor_dir, actor.train_shots, (24, 32), cache, "train")
    np.testing.assert_array_equal(np.asarray(again.images), want)
