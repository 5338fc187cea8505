"""A capture node running all day (real process, real REP socket): takes started and stopped on command,
refusals, the take log, `capture-node takes` / `record`, and a kill -9 in the middle of a take."""

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capture_node.takelog import read_day
from facecap.processes import Node
from formats.preprocess import preprocess
from formats.take import TakeReader
from protocol.record_client import RecordClient
from tests.capture.media import frame_image, write_video
from tests.e2e.chain import wait_exit, wait_for_log
from tests.waiting import wait_until

SIZE = (64, 48)
CROP = (8, 6, 48, 36)
HW = (24, 32)
BIN = Path(sys.executable).parent


START_TC = ("--timecode", "start", "--tc-start", "01:00:00:00")


def capture_node(tmp_path: Path, day: Path, frames: int = 1800, extra=(), timecode=START_TC) -> Node:
    video = tmp_path / "source.mkv"
    if not video.exists():
        write_video(video, frames=frames, size=SIZE)
    argv = [
        str(BIN / "capture-node"),
        "run",
        "--source",
        str(video),
        "--crop",
        ",".join(map(str, CROP)),
        "--input-hw",
        "{}x{}".format(*HW),
        "--day-dir",
        str(day),
        "--control",
        "tcp://127.0.0.1:*",
        "--publish",
        "",
        "--preview",
        "",
        *timecode,
        "--segment-frames",
        "8",
        "--min-free-mb",
        "1",
        "--no-progress",
        *extra,
    ]
    return Node("capture", argv, tmp_path / f"capture-{len(list(tmp_path.glob('capture-*.log')))}.log").start()


def control_endpoint(node: Node) -> str:
    return wait_for_log(node, r"record control on (tcp://\S+)").group(1)


def wait_frames(client: RecordClient, at_least: int) -> None:
    wait_until(lambda: client.state().frames >= at_least, 30, what=f"{at_least} frames in the take")


def check_take(path: Path, frames: int) -> list[int]:
    """Every record of the take is the source frame its seq names, in order; returns the seqs."""
    reader = TakeReader(path)
    assert reader.frame_count == frames
    seqs = []
    for frame in reader:
        seqs.append(frame.header.seq)
        assert np.array_equal(frame.image, preprocess(frame_image(frame.header.seq, SIZE), CROP, HW))
    assert seqs == list(range(seqs[0], seqs[0] + frames)), "frames missing or out of order"
    return seqs


def test_three_takes_in_one_run_each_complete_and_logged(tmp_path):
    day = tmp_path / "day1"
    node = capture_node(tmp_path, day)
    client = RecordClient(control_endpoint(node), timeout_ms=20_000)
    try:
        wait_until(lambda: client.start("12A").code != "no-source", 30, what="the source's first frame")
        # the loop above started take 1 as soon as frames came
        refused = client.start("12A", description="again")
        assert (refused.accepted, refused.code, refused.take) == (False, "already-recording", 1)
        assert "recording" in refused.reason
        wait_frames(client, 10)
        first = client.stop()
        assert first.accepted and not first.recording and first.take == 1 and first.next_take == 2
        assert first.tc_end is not None and first.frames >= 10
        assert client.stop().code == "not-recording"

        second = client.start("12A", description="wide, line 3")
        assert second.accepted and second.take == 2 and second.directory == "12A_002"
        wait_frames(client, 10)
        second = client.stop()
        assert client.start("12A", take=2).code == "take-exists"

        third = client.start("14", take=5)
        assert third.accepted and third.directory == "14_005"
        wait_frames(client, 5)
        third = client.stop()
        assert client.circle("12A", 2).circled and client.circle("99", 1).code == "no-such-take"
        assert node.running, "the node keeps running between takes"
    finally:
        client.close()
        node.stop()
    assert node.process.returncode == 0, node.log_tail()
    total = first.frames + second.frames + third.frames
    assert f"recorded {total} in" in node.log_path.read_text(), "the run's count is every take's frames"

    seqs = [check_take(day / r.directory, r.frames) for r in (first, second, third)]
    assert seqs[0][-1] < seqs[1][0] and seqs[1][-1] < seqs[2][0], "one stream, takes in order"
    for reply in (first, second, third):
        assert TakeReader(day / reply.directory).state == "closed"
    # the take log: JSON and CSV, one row per take, matching the takes on disk
    rows = read_day(day)
    assert [(r.slate, r.take, r.state, r.frames) for r in rows] == [
        ("12A", 1, "closed", first.frames),
        ("12A", 2, "closed", second.frames),
        ("14", 5, "closed", third.frames),
    ]
    assert [r.circled for r in rows] == [False, True, False] and rows[1].description == "wide, line 3"
    # timecode counted from the start timecode and the source frame: take 2's first frame is its first seq
    assert rows[1].tc_start == f"01:00:{seqs[1][0] // 30:02d}:{seqs[1][0] % 30:02d}"
    assert rows[0].crop == ",".join(map(str, CROP))
    assert json.loads((day / "takes.json").read_text())["takes"][2]["take"] == 5
    csv_lines = (day / "takes.csv").read_text().splitlines()
    assert len(csv_lines) == 4 and csv_lines[0].startswith("slate,take,subject")

    printed = subprocess.run([str(BIN / "capture-node"), "takes", str(day)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    print(printed.stdout)
    assert re.search(r"12A\s+2\s+-\s+closed\s+01:00:\S+\s+01:00:\S+\s+\d+\s+[\d.]+\s+\*\s+wide, line 3", printed.stdout)
    assert "3 takes, 1 circled" in printed.stdout


def test_kill_9_during_a_take_keeps_the_day(tmp_path):
    day = tmp_path / "day1"
    node = capture_node(tmp_path, day)
    client = RecordClient(control_endpoint(node), timeout_ms=20_000)
    try:
        wait_until(lambda: client.start("7", take=1).code != "no-source", 30, what="the source's first frame")
        wait_frames(client, 12)
        done = client.stop()
        assert client.start("7").accepted
        wait_frames(client, 20)  # a couple of closed segments (8 frames each) and an open one
        live = read_day(day)[1]  # the node still runs: its take is live, not interrupted
        assert live.state == "recording" and live.frames >= 20
        second = capture_node(tmp_path, day)  # a second node for the same subject and day is refused
        assert wait_exit(second, 60) == 4 and "another run is writing here" in second.log_path.read_text()
        os.kill(node.process.pid, signal.SIGKILL)
        wait_exit(node, 10)
    finally:
        client.close()
    check_take(day / done.directory, done.frames)
    assert TakeReader(day / done.directory).state == "closed"
    killed = TakeReader(day / "7_002")
    assert killed.state == "recording" and killed.frame_count >= 20
    check_take(day / "7_002", killed.frame_count)
    # the log on disk lists both (the killed one as recording); the reader reconciles it with the take
    on_disk = json.loads((day / "takes.json").read_text())["takes"]
    assert [(t["take"], t["state"]) for t in on_disk] == [(1, "closed"), (2, "recording")]
    rows = read_day(day)
    assert rows[1].state == "interrupted" and rows[1].frames == killed.frame_count and rows[1].tc_end
    # the node started again on the same day: the log is repaired and the next take is 3
    node = capture_node(tmp_path, day)
    client = RecordClient(control_endpoint(node), timeout_ms=20_000)
    try:
        wait_until(lambda: client.start("7").code != "no-source", 30, what="the source's first frame")
        again = client.stop()
        assert again.take == 3
    finally:
        client.close()
        node.stop()
    on_disk = json.loads((day / "takes.json").read_text())["takes"]
    assert [(t["take"], t["state"]) for t in on_disk] == [(1, "closed"), (2, "interrupted"), (3, "closed")]
    assert on_disk[1]["frames"] == killed.frame_count


def test_record_command_line_drives_a_node(tmp_path):
    day = tmp_path / "day1"
    node = capture_node(tmp_path, day, frames=3600)  # each command starts a Python: slow on a busy machine
    endpoint = control_endpoint(node)

    def record(*args):
        return subprocess.run(
            [str(BIN / "capture-node"), "record", *args, "--control", endpoint, "--timeout-s", "20"],
            capture_output=True,
            text=True,
            timeout=60,
        )

    try:
        wait_until(lambda: record("start", "--slate", "3B").returncode == 0, 30, what="a take to start")
        refused = record("start", "--slate", "3B")
        assert refused.returncode != 0 and "already-recording" in refused.stderr + refused.stdout
        assert "REC" in record("state").stdout
        stopped = record("stop")
        assert stopped.returncode == 0 and "3B take 1 [3B_001]" in stopped.stdout
        circled = record("circle")
        assert circled.returncode == 0 and "circled" in circled.stdout
    finally:
        node.stop()
    rows = read_day(day)
    assert len(rows) == 1 and rows[0].circled and rows[0].state == "closed"


@pytest.mark.parametrize("bad", [["--take", "x", "--day-dir", "d"], ["--subject", "no spaces"]])
def test_run_refuses_bad_day_options(tmp_path, bad):
    result = subprocess.run(
        [str(BIN / "capture-node"), "run", "--source", "nothing.mkv", *bad],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert result.returncode == 2, result.stderr
    assert ("--take" in result.stderr) or ("--subject" in result.stderr)
