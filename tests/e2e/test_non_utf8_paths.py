"""Paths that are not UTF-8 (a shot folder copied from a Latin-1 server) work in every command, never crash.

OpenCV's binding segfaults on such a str path; each command runs in its own process here, so a crash
shows up as exit status 139 instead of taking the test run down with it.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formats.cvfiles import read_image, video_capture
from formats.media import open_frames
from formats.png import write_png
from formats.pointcache import read_pc2
from formats.take import TakeReader
from tests.actordir.tiny import CROP, SOURCE_SIZE, make_tiny_actor, tiny_template

REPO = Path(__file__).resolve().parents[2]
LATIN1 = os.fsdecode(b"prise_caf\xe9")  # "café" in Latin-1: the 0xE9 byte is not valid UTF-8
INPUT_HW = (48, 64)


def run(*args, timeout_s=180):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        timeout=timeout_s,
        encoding="utf-8",
        errors="backslashreplace",  # the commands print the Latin-1 path's own bytes
    )


@pytest.fixture(scope="module")
def latin1_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("paths") / LATIN1
    make_tiny_actor(root / "actor")  # the writer itself opens its FFV1 writer under the Latin-1 folder
    return root


@pytest.fixture(scope="module")
def model(latin1_root) -> Path:
    from trainer.training.export import make_test_model

    path = latin1_root / "model.onnx"  # onnxruntime is given the bytes of a file whose path is not UTF-8
    make_test_model(path, tiny_template(), input_hw=INPUT_HW, seed=0, source_size=SOURCE_SIZE, crop=CROP)
    return path


def test_the_name_really_is_not_utf8(latin1_root):
    with pytest.raises(UnicodeDecodeError):
        os.fsencode(latin1_root).decode("utf-8")


def test_video_and_images_open_in_process(latin1_root, tmp_path):
    video = latin1_root / "actor" / "shots" / "rom_01" / "video.mkv"
    capture = video_capture(video)
    assert capture.isOpened()
    ok, frame = capture.read()
    capture.release()
    assert ok and frame.shape == (SOURCE_SIZE[1], SOURCE_SIZE[0], 3)
    with open_frames(video) as source:
        assert source.frame_count == 6 and source.verify() == 6
    picture = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64).astype(np.uint8)
    png = tmp_path / LATIN1 / "000000.png"
    png.parent.mkdir()
    write_png(png, picture)
    assert np.array_equal(read_image(png), picture)


def test_trainer_check(latin1_root):
    result = run("trainer.cli", "check", str(latin1_root / "actor"), "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "OK, actor 'tiny'" in result.stdout


def test_trainer_fit(latin1_root):
    runs = latin1_root / "runs"  # export, its onnxruntime round trip and eval all under the Latin-1 name
    result = run(
        "trainer.cli",
        "fit",
        str(latin1_root / "actor"),
        "--preset",
        "tiny",
        "--epochs",
        "1",
        "--runs-dir",
        str(runs),
        "--cache-dir",
        str(latin1_root / "cache"),
    )
    assert result.returncode == 0, result.stdout + result.stderr[-3000:]
    (run_dir,) = runs.iterdir()
    assert (run_dir / "model.onnx").is_file()


def test_solver_node_batch(latin1_root, model):
    video = latin1_root / "actor" / "shots" / "scene_01" / "video.mkv"
    out = latin1_root / "solved"
    result = run("solver_node.cli", "batch", "--model", str(model), str(video), "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr[-3000:]
    assert read_pc2(out / "video.pc2").shape == (8, tiny_template().vertex_count, 3)


@pytest.mark.parametrize("kind", ["video", "images"])
def test_capture_node_run(latin1_root, tmp_path, kind):
    video = latin1_root / "actor" / "shots" / "pangram_01" / "video.mkv"
    if kind == "video":
        source = str(video)
    else:
        frames = tmp_path / LATIN1 / "frames"
        frames.mkdir(parents=True)
        with open_frames(video) as media:
            for index, frame in enumerate(media):
                write_png(frames / f"{index:06d}.png", frame)
        source = f"images:{frames}"
    take = tmp_path / LATIN1 / "take"
    result = run(
        "capture_node.cli",
        "run",
        "--source",
        source,
        "--crop",
        ",".join(map(str, CROP)),
        "--input-hw",
        "24x32",
        "--fast",
        "--take",
        str(take),
        "--publish",
        "",
        "--preview",
        "",
        "--no-progress",
        timeout_s=60,
    )
    assert result.returncode == 0, result.stdout + result.stderr[-3000:]
    reader = TakeReader(take)
    assert reader.frame_count == 7 and [f.header.seq for f in reader] == list(range(7))
