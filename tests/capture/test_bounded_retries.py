"""A recording that fails at the same frame gives up with a message naming the file and frame; no hang.

Each run is a real `capture-node run` process under a timeout: before the fix these retried for ever.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from capture_node.sources import RECORDING_TRIES, FileSource, ReconnectingSource
from formats.take import TakeReader
from tests.capture.media import write_images, write_video

REPO = Path(__file__).resolve().parents[2]
TIMEOUT_S = 60  # far beyond the few seconds of back-off a bounded retry takes


def capture_run(source: str, take: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [
        sys.executable,
        "-m",
        "capture_node.cli",
        "run",
        "--source",
        source,
        "--crop",
        "40,20,80,60",
        "--input-hw",
        "30x40",
        "--fast",
        "--take",
        str(take),
        "--publish",
        "",
        "--preview",
        "",
        "--no-progress",
        *extra,
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)


def truncated_video(tmp_path: Path, frames: int = 30, keep: float = 0.6) -> Path:
    video = write_video(tmp_path / "cut.mkv", frames=frames)
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * keep)])  # a copy that stopped part-way
    return video


def test_truncated_video_gives_up_naming_the_file_and_frame(tmp_path):
    video = truncated_video(tmp_path)
    result = capture_run(str(video), tmp_path / "take")
    assert result.returncode == 3, result.stderr[-2000:]
    given_up = re.search(
        r"cut\.mkv, frame (\d+): truncated or damaged video.*\((\d+) tries at frame (\d+);", result.stderr
    )
    assert given_up, result.stderr[-2000:]
    frame, tries, at = (int(g) for g in given_up.groups())
    assert frame == at and tries >= RECORDING_TRIES and result.stderr.count("retrying in") == tries - 1
    reader = TakeReader(tmp_path / "take")  # what was decoded before the damage is kept, closed
    assert reader.state == "closed" and 0 < reader.frame_count < 30
    assert [f.header.seq for f in reader] == list(range(reader.frame_count))


@pytest.mark.parametrize("bad_index", [0, 4])
def test_corrupt_png_in_an_image_sequence_gives_up(tmp_path, bad_index):
    frames = write_images(tmp_path / "frames", frames=8)
    bad = frames / f"{bad_index:06d}.png"
    bad.write_bytes(bad.read_bytes()[:60])  # a cut-off PNG: header only
    result = capture_run(f"images:{frames}", tmp_path / "take")
    assert result.returncode == 3, result.stderr[-2000:]
    assert bad.name in result.stderr and f"tries at frame {bad_index}" in result.stderr, result.stderr[-2000:]


def test_missing_recording_is_waited_for_saying_so_then_given_up(tmp_path):
    missing = tmp_path / "nonexistent"
    result = capture_run(f"images:{missing}", tmp_path / "take", "--source-wait-s", "1")
    assert result.returncode == 3, result.stderr[-2000:]
    assert f"{missing}: no such file or directory yet; waiting for it to appear (up to 1 s)" in result.stderr
    assert "never delivered a frame" in result.stderr and "s for it to appear" in result.stderr
    assert not (tmp_path / "take").exists()


def test_a_recording_that_fails_once_is_reopened_where_it_stopped(tmp_path):
    """One failure is retried (a network share that hiccups); only repeated failure at one frame gives up."""
    video = write_video(tmp_path / "ok.mkv", frames=10)
    source = FileSource(video, realtime=False)
    reconnecting = ReconnectingSource(source, backoff_s=(0.01, 0.02))
    assert reconnecting.open(timeout_s=5)
    frames = [reconnecting.read().index for _ in range(4)]
    source.close()  # as if the share dropped: the next read fails once
    while not reconnecting.ended:
        frame = reconnecting.read(timeout_s=0.05)
        if frame is not None:
            frames.append(frame.index)
    assert frames == list(range(10)) and reconnecting.gave_up is None and reconnecting.failures == 1
