"""Faults with real processes: the solver killed (-9) mid-stream and restarted, a head-cam stream that drops
and comes back, a client that never reads, and a full disk under the take.

What must hold: the take has every frame whatever happens downstream; clients (viewer, recorder) recover
by themselves and count the restart; a stalled client costs nobody else anything; a full disk ends the
take with a clear error and leaves every recorded frame readable.
"""

import json
import re
import subprocess
import threading
import time

import pytest
import zmq

from bench.soak import MjpegCamera
from common.logs import find_ready
from formats.media import open_frames
from formats.pointcache import read_pc2
from formats.take import TakeReader
from protocol import Frame
from protocol.sockets import Publisher, Subscriber, make_header, new_stream_id
from tests.e2e.chain import (
    established_to,
    log_text,
    solver_stats,
    start,
    start_solver,
    stop,
    try_solver_stats,
    wait_exit,
    wait_for_log,
)
from tests.ports import free_port, tcp
from tests.solver.helpers import random_images
from tests.waiting import wait_until


def capture_counts(node) -> dict:
    """The JSON line capture-node prints last: {"counts": {...}, "endpoints": {...}}."""
    for line in reversed(log_text(node).splitlines()):
        if line.startswith('{"counts"'):
            return json.loads(line)["counts"]
    raise AssertionError(f"capture-node printed no counts:\n{node.log_tail(30)}")


def test_solver_killed_mid_stream_and_restarted(long_video, model_path, logs, tmp_path):
    frames_port, publish_port, control_port = free_port(), free_port(), free_port()
    publish, control = tcp(publish_port), tcp(control_port)
    total = open_frames(long_video).frame_count
    take = tmp_path / "take"
    solver, _, _ = start_solver("solver", logs, model_path, tcp(frames_port), publish, control)
    capture = viewer = recorder = solver2 = None
    try:
        recorder = start(
            "recorder", "facecap record", {"connect": publish, "control": control, "out": str(tmp_path / "rec")}, logs
        )
        viewer = start(
            "viewer",
            "viewer",
            {
                "connect": publish,
                "control": control,
                "screenshot": str(tmp_path / "v.png"),
                "frames": 60,
                "timeout_s": 60,
                "size": "160x120",
                "stale_ms": 500,
                "describe_timeout_ms": 300,
                "msaa": "0",
            },
            logs,
        )
        wait_until(
            lambda: (
                established_to(recorder.process.pid, publish_port) and established_to(viewer.process.pid, publish_port)
            ),
            30,
            what="recorder and viewer to connect",
        )
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": str(long_video),
                "model": str(model_path),
                "realtime": True,
                "publish": tcp(frames_port),
                "preview": "",
                "take": str(take),
                "no_progress": True,
            },
            logs,
        )
        wait_until(
            lambda: (try_solver_stats(control) or {}).get("frames_solved", 0) >= 10,
            30,
            what="the first solver to publish",
        )
        solver.process.kill()  # SIGKILL: no goodbye heartbeat, no socket close
        solver.process.wait(10)
        time.sleep(0.5)  # a real outage: clients see silence first
        solver2, _, _ = start_solver("solver2", logs, model_path, tcp(frames_port), publish, control)
        wait_until(
            lambda: (try_solver_stats(control) or {}).get("frames_solved", 0) >= 30,
            30,
            what="the restarted solver to publish",
        )
        assert wait_exit(viewer, 60) == 0, viewer.log_tail(20)
        assert wait_exit(capture, 60) == 0, capture.log_tail(20)
        time.sleep(0.5)  # the last frames reach the recorder
        recorder.stop()
    finally:
        stop(capture, viewer, recorder, solver2, solver)

    reader = TakeReader(take)  # every frame, whatever happened to the solver
    assert reader.state == "closed" and reader.frame_count == total
    assert [f.header.seq for f in reader] == list(range(total))
    counts = capture_counts(capture)
    assert counts["captured"] == counts["recorded"] == counts["published"] == total

    shown = re.search(r"(\d+) frames shown, status (\w+), counts StreamCounts\((.*)\)", log_text(viewer))
    assert shown and int(shown.group(1)) == 60, viewer.log_tail(20)
    viewer_counts = dict(kv.split("=") for kv in shown.group(3).split(", "))
    assert int(viewer_counts["restarts"]) == 1 and int(viewer_counts["describes"]) == 2
    assert int(viewer_counts["decode_errors"]) == 0 and int(viewer_counts["mismatched"]) == 0

    index = json.loads((tmp_path / "rec" / "frames.json").read_text())
    assert index["restarts"] == 1 and index["decode_errors"] == 0
    cache = read_pc2(tmp_path / "rec" / "vertices.pc2")
    assert cache.shape[0] == index["frames"] == len(index["source_seq"]) > 40
    seqs = index["source_seq"]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # capture frames, in order, none twice
    print(
        f"\nkill -9 restart: take {reader.frame_count}/{total} frames; viewer {viewer_counts}; "
        f"recorder frames {index['frames']} gaps {index['sequence_gaps']} restarts {index['restarts']}"
    )


def test_camera_stream_drops_and_comes_back(long_video, model_path, logs, tmp_path):
    with open_frames(long_video) as video:
        camera = MjpegCamera([image for _, image in zip(range(60), video.iter(), strict=False)])
    frames_port, total = free_port(), 150
    solver = capture = None
    try:
        solver, _, control = start_solver("solver", logs, model_path, tcp(frames_port))
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": camera.url,
                "model": str(model_path),
                "publish": tcp(frames_port),
                "preview": "",
                "take": str(tmp_path / "take"),
                "frames": total,
                "heartbeat_s": 0.2,
                "no_progress": True,
            },
            logs,
        )
        wait_until(
            lambda: (try_solver_stats(control) or {}).get("frames_solved", 0) >= 20,
            40,
            what="frames from the camera through the solver",
        )
        camera.drop()
        wait_for_log(capture, r"source failed", 15)
        before = try_solver_stats(control)
        time.sleep(1.5)  # unplugged for a while: the node keeps retrying and sends heartbeats
        during = try_solver_stats(control)
        camera.resume()
        assert wait_exit(capture, 60) == 0, capture.log_tail(30)
        after = solver_stats(control)
    finally:
        camera.close()
        stop(capture, solver)

    counts = capture_counts(capture)
    assert counts["captured"] == counts["recorded"] == total
    assert counts["source_failures"] >= 1 and counts["reconnects"] >= 1
    reader = TakeReader(tmp_path / "take")  # one take across the outage, nothing lost or doubled
    assert reader.state == "closed" and reader.frame_count == total
    assert [f.header.seq for f in reader] == list(range(total))
    assert during["frames_received"] - before["frames_received"] <= 1  # the outage was real
    assert during["source_heartbeats"] > before["source_heartbeats"]  # ... and the capture node said so
    assert after["frames_solved"] > during["frames_solved"] + 20  # the solver carried on when it came back
    assert after["source_restarts"] == 0  # the same capture stream: a camera outage is not a node restart
    print(
        f"\ncamera outage: capture {counts['source_failures']} failures, {counts['reconnects']} reconnects, "
        f"{counts['captured']} captured = {reader.frame_count} in the take; solver solved {after['frames_solved']}"
    )


class CountingClient:
    """A subscriber that keeps up: reads every vertex frame on its own thread, noting when each arrived."""

    def __init__(self, endpoint: str):
        self.subscriber = Subscriber(endpoint, topics=["verts/f32"], latest_only=False)
        self.arrivals_s: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            if self.subscriber.recv(timeout_ms=50) is not None:
                self.arrivals_s.append(time.monotonic())

    def fps(self, start_s: float, end_s: float) -> float:
        return sum(start_s <= t < end_s for t in self.arrivals_s) / (end_s - start_s)

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.subscriber.close()


def test_a_client_that_never_reads_slows_nobody(long_video, model_path, logs):
    frames_port, window_s = free_port(), 2.0
    solver = capture = fast = None
    context = zmq.Context.instance()
    stalled = context.socket(zmq.SUB)
    try:
        solver, publish, control = start_solver("solver", logs, model_path, tcp(frames_port))
        fast = CountingClient(publish)
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": str(long_video),
                "model": str(model_path),
                "fps": 60,
                "realtime": True,
                "publish": tcp(frames_port),
                "preview": "",
                "no_progress": True,
            },
            logs,
        )
        wait_until(lambda: len(fast.arrivals_s) >= 10, 30, what="the fast client's first frames")
        t0 = time.monotonic()
        time.sleep(window_s)
        alone = fast.fps(t0, t0 + window_s), solver_stats(control)
        # The stalled client: a tiny receive queue and TCP buffer it never drains, subscribed to everything.
        stalled.setsockopt(zmq.RCVHWM, 1)
        stalled.setsockopt(zmq.RCVBUF, 4096)
        stalled.setsockopt(zmq.LINGER, 0)
        stalled.setsockopt(zmq.SUBSCRIBE, b"")
        stalled.connect(publish)
        time.sleep(1.0)  # long enough to fill its queues: 1 s is ~5 MB of vertex frames at 60 fps
        t1 = time.monotonic()
        time.sleep(window_s)
        beside, stats = fast.fps(t1, t1 + window_s), solver_stats(control)
        backed_up = bool(stalled.getsockopt(zmq.EVENTS) & zmq.POLLIN)  # it really had frames waiting
        assert capture.running, "the capture ended before both windows were measured; use a longer video"
    finally:
        stalled.close(0)
        if fast is not None:
            fast.close()
        stop(capture, solver)

    print(
        f"\nslow client: fast client {alone[0]:.1f} fps alone, {beside:.1f} fps beside a stalled client "
        f"(ratio {beside / alone[0]:.2f}); solver fps_out {alone[1]['fps_out']:.1f} -> {stats['fps_out']:.1f}"
    )
    # The reference must be a real stream, whatever this machine's speed: the solver published in that window
    # and the fast client kept up with it. Then every comparison below is a ratio within one run.
    assert alone[1]["fps_out"] > 0 and alone[0] >= 0.7 * alone[1]["fps_out"], "the reference window is no stream"
    assert beside >= 0.7 * alone[0] and stats["fps_out"] >= 0.7 * alone[1]["fps_out"]
    assert fast.subscriber.stats.sequence_gaps == 0  # the fast client lost nothing while the other stalled
    assert backed_up


@pytest.fixture
def small_disk(tmp_path):
    """small_disk(size) -> a fresh tmpfs of that size ("300k"): a disk that fills within a second of recording."""
    mounted_points = []

    def mount(size: str):
        point = tmp_path / f"disk{len(mounted_points)}"
        point.mkdir()
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)], capture_output=True, text=True
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
        mounted_points.append(point)
        return point

    yield mount
    for point in mounted_points:
        subprocess.run(["umount", "-l", str(point)], check=False)


def test_full_disk_under_the_take_is_a_clear_error_and_the_take_stays_readable(
    long_video, model_path, logs, small_disk
):
    tiny_disk = small_disk("300k")
    frames_port = free_port()
    solver = capture = None
    try:
        solver, _, control = start_solver("solver", logs, model_path, tcp(frames_port))
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": str(long_video),
                "model": str(model_path),
                "fast": True,
                "publish": tcp(frames_port),
                "preview": "",
                "take": str(tiny_disk / "take"),
                "segment_frames": 10,
                "no_progress": True,
            },
            logs,
        )
        code = wait_exit(capture, 60)
        alive = solver.running and solver_stats(control)["frames_received"] > 0
    finally:
        stop(capture, solver)
    output = log_text(capture)
    assert code == 3, output[-3000:]
    assert "disk full after" in output and "intact" in output, output[-3000:]
    reader = TakeReader(tiny_disk / "take")
    frames = list(reader)
    assert reader.state == "failed" and 10 < reader.frame_count < 465 and len(frames) == reader.frame_count
    assert [f.header.seq for f in frames] == list(range(reader.frame_count))
    assert alive  # the solver downstream neither noticed nor cared
    print(
        f"\nfull disk: capture exit {code}, take {reader.state} with {reader.frame_count} readable frames; "
        f"{[line for line in output.splitlines() if 'disk full' in line][0]}"
    )


def test_full_disk_under_the_recorder_is_a_clear_error_and_no_complete_looking_cache(model_path, logs, small_disk):
    tiny_disk = small_disk("1m")  # room for mesh.obj (~0.5 MB) and a few vertex frames (84 kB each)

    solver = recorder = None
    feed = Publisher("tcp://127.0.0.1:*")
    try:
        solver, publish, control = start_solver("solver", logs, model_path, feed.endpoint)
        recorder = start(
            "recorder", "facecap record", {"connect": publish, "control": control, "out": str(tiny_disk / "rec")}, logs
        )
        # ready: its subscription has reached the solver (or it already failed on the full disk)
        wait_until(
            lambda: find_ready(log_text(recorder)) or not recorder.running,
            60,
            what="the recorder to be ready",
        )
        stream = new_stream_id()
        for seq, image in enumerate(random_images(60, (60, 80))):
            feed.send(Frame(make_header(stream, seq), image, (0, 0, 300, 400), (300, 400)))
            time.sleep(0.02)
            if not recorder.running:
                break
        code = wait_exit(recorder, 30)
    finally:
        stop(recorder, solver)
        feed.close()
    output = log_text(recorder)
    assert code not in (0, None), output[-3000:]
    assert "No space left" in output or "disk full" in output, output[-3000:]
    assert "Traceback" not in output, f"a full disk should be a clear message, not a traceback:\n{output[-3000:]}"
    assert not (tiny_disk / "rec" / "vertices.pc2").exists()  # only a .partial: nothing that looks complete


def test_stream_recording_on_a_full_disk_keeps_every_whole_record(small_disk):
    from protocol.recording import RecordingReader, RecordingWriteError, RecordingWriter

    path = small_disk("200k") / "stream.fcrec"
    writer = RecordingWriter(path, fsync_interval_s=0.0)
    message = bytes(range(256)) * 40  # 10 kB: the disk holds about twenty
    with pytest.raises(RecordingWriteError, match=r"stream\.fcrec: cannot write record \d+ .*records before it are"):
        for i in range(100):
            writer.append(message, t_recv_ns=i)
    writer.close()  # after the failure: nothing more to do, no second error
    reader = RecordingReader(path)
    records = list(reader)
    assert 5 < len(records) == writer.records < 100
    assert all(r.data == message for r in records) and [r.t_recv_ns for r in records] == list(range(len(records)))
    assert reader.torn_tail_bytes == 0  # cut back to the last whole record
