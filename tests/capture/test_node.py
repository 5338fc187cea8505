"""The capture loop end to end on real sockets: frames received by a real SUB and PULL, preview pictures,
heartbeats while the source is missing, and a source that fails mid-take without disturbing the take."""

import threading
import time

import numpy as np
import pytest

from capture_node.node import CaptureConfig, CaptureNode
from capture_node.sources import FileSource, SourceError
from formats.preprocess import preprocess
from formats.take import TakeReader
from protocol import Frame, Heartbeat, Preview
from protocol.sockets import Puller, Subscriber
from tests.capture.media import frame_image, write_video

SIZE = (320, 240)
CROP = (40, 20, 240, 180)
HW = (30, 40)
ANY_PORT = "tcp://127.0.0.1:*"


def start(config: CaptureConfig) -> tuple[CaptureNode, threading.Thread, dict]:
    node = CaptureNode(config)
    result = {}

    def target():
        try:
            result["counts"] = node.run()
        except Exception as error:  # surfaced by the test
            result["error"] = error

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    assert node.ready.wait(10), "sockets never came up"
    return node, thread, result


def expected_image(index: int) -> np.ndarray:
    return preprocess(frame_image(index, SIZE), CROP, HW)


def test_live_frames_reach_a_real_subscriber(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=45, size=SIZE)
    config = CaptureConfig(
        source=str(video), realtime=True, crop="40,20,240,180", out_hw=HW, publish=ANY_PORT, preview=None
    )
    node, thread, result = start(config)
    subscriber = Subscriber(node.endpoints["publish"], topics=["frame"], latest_only=False)
    got = []
    try:
        deadline = time.monotonic() + 10
        while thread.is_alive() and time.monotonic() < deadline:
            message = subscriber.recv(timeout_ms=100)
            if message is not None:
                got.append(message)
        thread.join(5)
    finally:
        subscriber.close()
    assert "error" not in result, result.get("error")
    assert result["counts"].captured == 45 and result["counts"].published == 45
    assert len(got) >= 20  # the subscription lands a moment after the bind; from then on, every frame
    seqs = [m.header.seq for m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(got)))
    for message in got:
        assert isinstance(message, Frame) and message.crop == CROP and message.source_size == SIZE
        assert message.header.stream == node.stamper.stream and message.header.timecode is not None
        # seq == source frame index here (one file, no failure), so the picture can be checked exactly
        assert np.array_equal(message.image, expected_image(message.header.seq))


def test_lossless_push_from_the_take_reaches_a_late_puller(tmp_path):
    """No solver pulling while capturing: the backlog waits on disk, and a late puller gets every frame."""
    video = write_video(tmp_path / "a.mkv", frames=40, size=SIZE)
    config = CaptureConfig(
        source=str(video),
        realtime=False,
        crop="40,20,240,180",
        out_hw=HW,
        publish=None,
        preview=None,
        lossless=ANY_PORT,
        take=str(tmp_path / "T"),
        segment_frames=16,
        drain_s=15,
    )
    node, thread, result = start(config)
    deadline = time.monotonic() + 15
    while node.counts.captured < 40 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert node.counts.captured == 40
    puller = Puller(node.endpoints["lossless"])
    got = []
    try:
        while len(got) < 40 and time.monotonic() < deadline:
            message = puller.recv(timeout_ms=200)
            if message is not None:
                got.append(message)
        thread.join(10)
    finally:
        puller.close()
    assert "error" not in result, result.get("error")
    counts = result["counts"]
    assert (counts.captured, counts.recorded, counts.pushed, counts.push_undelivered) == (40, 40, 40, 0)
    assert [m.header.seq for m in got] == list(range(40))
    take = list(TakeReader(tmp_path / "T"))
    for message, recorded in zip(got, take, strict=True):
        assert message.take == "T" and np.array_equal(message.image, recorded.image)
        assert np.array_equal(message.image, expected_image(message.header.seq))
        assert message.header.t_capture_ns == recorded.header.t_capture_ns


def test_heartbeats_while_the_source_is_missing_then_previews_when_it_appears(tmp_path):
    late = tmp_path / "late.mkv"
    config = CaptureConfig(
        source=FileSource(late, realtime=True),
        crop="40,20,240,180",
        out_hw=HW,
        publish=None,
        preview=ANY_PORT,
        preview_hz=20.0,
        preview_width_px=160,
        heartbeat_s=0.1,
        backoff_s=(0.05, 0.1),
    )
    node, thread, result = start(config)
    subscriber = Subscriber(node.endpoints["preview"], topics=["preview", "heartbeat"], latest_only=False)
    heartbeats, previews = [], []
    try:
        deadline = time.monotonic() + 10
        while not heartbeats and time.monotonic() < deadline:
            message = subscriber.recv(timeout_ms=100)
            if isinstance(message, Heartbeat):
                heartbeats.append(message)
        write_video(late, frames=20, size=SIZE)
        while thread.is_alive() and time.monotonic() < deadline:
            message = subscriber.recv(timeout_ms=100)
            if isinstance(message, Preview):
                previews.append(message)
        thread.join(5)
    finally:
        subscriber.close()
    assert "error" not in result, result.get("error")
    assert heartbeats and heartbeats[0].state == "source-lost" and heartbeats[0].node == "capture"
    assert result["counts"].captured == 20 and result["counts"].source_failures >= 1
    assert previews, "no preview picture arrived"
    assert all(p.image.shape == (120, 160, 3) and p.source_size == SIZE for p in previews)
    seqs = [p.header.seq for p in previews]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


class BreaksAt(FileSource):
    """A real video whose connection drops twice mid-take (frames 7 and 13)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.breaks = [7, 13]

    def read(self):
        if self.breaks and self._index == self.breaks[0]:
            self.breaks.pop(0)
            raise SourceError("stream dropped")
        return super().read()


def test_a_failing_source_does_not_disturb_the_recording(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=20, size=SIZE)
    events = []
    config = CaptureConfig(
        source=BreaksAt(video, realtime=False),
        crop="40,20,240,180",
        out_hw=HW,
        publish=None,
        preview=None,
        take=str(tmp_path / "T"),
        backoff_s=(0.02, 0.05),
    )
    counts = CaptureNode(config, on_event=events.append).run()
    assert (counts.captured, counts.recorded, counts.source_failures, counts.reconnects) == (20, 20, 2, 2)
    assert sum("source failed: stream dropped" in e for e in events) == 2
    reader = TakeReader(tmp_path / "T")
    assert reader.state == "closed" and reader.frame_count == 20
    frames = list(reader)
    assert [f.header.seq for f in frames] == list(range(20))
    assert all(np.array_equal(f.image, expected_image(i)) for i, f in enumerate(frames))


def test_frames_option_stops_and_crop_outside_the_frame_is_refused(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=30, size=SIZE)
    counts = CaptureNode(
        CaptureConfig(
            source=str(video), realtime=False, crop="0,0,64,48", out_hw=HW, publish=None, preview=None, frames=7
        )
    ).run()
    assert counts.captured == 7
    from capture_node.crop import CropConfigError

    with pytest.raises(CropConfigError, match=r"outside the 320x240 source frame"):
        CaptureNode(CaptureConfig(source=str(video), crop="300,0,64,48", publish=None, preview=None)).run()


def test_curve_only_an_allowed_key_receives_frames(tmp_path):
    from protocol.curve import CurveClient, CurveServer, generate_keypair

    capture_public, capture_secret = generate_keypair(tmp_path / "keys", "capture")
    solver_public, solver_secret = generate_keypair(tmp_path / "keys", "solver")
    _, stranger_secret = generate_keypair(tmp_path / "others", "stranger")
    video = write_video(tmp_path / "a.mkv", frames=10, size=SIZE)
    config = CaptureConfig(
        source=str(video),
        realtime=False,
        crop="40,20,240,180",
        out_hw=HW,
        publish=None,
        preview=None,
        lossless=ANY_PORT,
        drain_s=10,
        curve=CurveServer.from_files(capture_secret, solver_public),
    )
    node, thread, result = start(config)
    endpoint = node.endpoints["lossless"]
    stranger = Puller(endpoint, curve=CurveClient.from_files(stranger_secret, capture_public))
    allowed = Puller(endpoint, curve=CurveClient.from_files(solver_secret, capture_public))
    got, stolen = [], []
    try:
        deadline = time.monotonic() + 15
        while len(got) < 10 and time.monotonic() < deadline:
            message = allowed.recv(timeout_ms=100)
            if message is not None:
                got.append(message)
            message = stranger.recv(timeout_ms=0)
            if message is not None:
                stolen.append(message)
        thread.join(10)
    finally:
        allowed.close()
        stranger.close()
    assert "error" not in result, result.get("error")
    assert [m.header.seq for m in got] == list(range(10)) and stolen == []


def test_a_slow_disk_is_reported_and_still_loses_nothing(tmp_path, monkeypatch):
    from formats import take as take_module

    real = take_module._write_all
    warned = threading.Event()

    def stalled_disk(fd, data):
        # The disk stalls until the node has said it is behind: how far behind it gets then does not
        # depend on how fast this machine decodes the video.
        warned.wait(30)
        real(fd, data)

    monkeypatch.setattr(take_module, "_write_all", stalled_disk)
    video = write_video(tmp_path / "a.mkv", frames=120, size=(160, 120))
    events = []

    def on_event(event):
        events.append(event)
        if "frames behind: the disk is slower" in event:
            warned.set()

    config = CaptureConfig(
        source=str(video),
        realtime=False,
        crop="0,0,160,120",
        out_hw=(12, 16),
        publish=None,
        preview=None,
        take=str(tmp_path / "T"),
    )
    counts = CaptureNode(config, on_event=on_event).run()
    assert counts.captured == counts.recorded == 120 and counts.max_take_queue > 30
    assert any("frames behind: the disk is slower" in e for e in events)
    assert [f.header.seq for f in TakeReader(tmp_path / "T")] == list(range(120))


def test_an_existing_take_is_refused_before_capture_starts(tmp_path):
    (tmp_path / "T").mkdir()
    (tmp_path / "T" / "manifest.json").write_text("{}")
    from capture_node.node import CaptureError

    with pytest.raises(CaptureError, match="never overwritten"):
        CaptureNode(
            CaptureConfig(source="/nonexistent.mkv", take=str(tmp_path / "T"), publish=None, preview=None)
        ).run()


def test_bound_endpoints_are_announced_before_the_first_frame(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=3, size=SIZE)
    events = []
    node = CaptureNode(
        CaptureConfig(
            source=str(video), realtime=False, crop="0,0,64,48", out_hw=HW, publish="tcp://127.0.0.1:*", preview=None
        ),
        on_event=events.append,
    )
    node.run()
    announced = [i for i, e in enumerate(events) if e.startswith("sockets: ")]
    crop_line = next(i for i, e in enumerate(events) if e.startswith("crop "))
    assert len(announced) == 1 and announced[0] < crop_line
    port = node.endpoints["publish"].rsplit(":", 1)[1]
    assert port != "*" and events[announced[0]] == f"sockets: publish tcp://127.0.0.1:{port}"
