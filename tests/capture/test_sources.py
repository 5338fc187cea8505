"""Every source kind on real inputs made here: OpenCV files and streams, depthai ReplayVideo, image
sequences, synthetic actor shots; plus reconnecting a source that fails and comes back."""

import time

import cv2
import numpy as np
import pytest

from capture_node.sources import (
    CameraSource,
    FileSource,
    OakReplaySource,
    OakSource,
    ReconnectingSource,
    SourceConfigError,
    SourceError,
    SynthShotSource,
    open_source,
)
from tests.capture.media import frame_image, write_actor, write_images, write_video
from tests.waiting import wait_until

SIZE = (160, 120)


def decoded(path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            return frames
        frames.append(image)


def test_opencv_file_ffv1_is_lossless_with_size_fps_and_indexes(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=9, size=SIZE, fps=25.0)
    source = open_source(str(video), realtime=False)
    assert isinstance(source, FileSource)
    with source:
        assert source.size == SIZE and source.fps == pytest.approx(25.0)
        frames = list(source)
    assert [f.index for f in frames] == list(range(9))
    assert all(np.array_equal(f.image, frame_image(f.index, SIZE)) for f in frames)
    times = [f.t_capture_ns for f in frames]
    assert times == sorted(times) and abs(frames[0].t_capture_ns - time.monotonic_ns()) < 10e9


def test_realtime_playback_keeps_the_frame_rate(tmp_path):
    video = write_video(tmp_path / "a.mp4", frames=7, size=SIZE, fps=30.0, fourcc="mp4v")
    with open_source(str(video), realtime=True) as source:
        frames = list(source)
    assert len(frames) == 7
    span_s = (frames[-1].t_capture_ns - frames[0].t_capture_ns) / 1e9
    assert span_s >= 6 / 30 * 0.95  # never faster than the file's own rate


def test_image_sequence_with_given_rate(tmp_path):
    directory = write_images(tmp_path / "seq", frames=5, size=SIZE)
    with open_source(f"images:{directory}", realtime=False, fps=24.0) as source:
        assert source.size == SIZE and source.fps == 24.0
        frames = list(source)
    assert len(frames) == 5 and all(np.array_equal(f.image, frame_image(f.index, SIZE)) for f in frames)


def test_opencv_stream_reader_on_a_file_url(tmp_path):
    """The stream/URL path (CAP_FFMPEG) is live: running out of frames is a failure, not an end."""
    video = write_video(tmp_path / "a.mkv", frames=4, size=SIZE)
    source = CameraSource(str(video)).open()
    try:
        assert source.size == SIZE
        frames = [source.read() for _ in range(4)]
        assert [f.index for f in frames] == [0, 1, 2, 3]
        assert np.array_equal(frames[2].image, frame_image(2, SIZE))
        with pytest.raises(SourceError, match="stopped delivering"):
            source.read()
    finally:
        source.close()


def test_missing_camera_device_is_a_retryable_error():
    with pytest.raises(SourceError, match="cannot open"):
        CameraSource(97).open()


@pytest.mark.parametrize("name,fourcc", [("a.mkv", "FFV1"), ("a.mp4", "mp4v")])
def test_depthai_replay_video_host_only(tmp_path, name, fourcc):
    video = write_video(tmp_path / name, frames=12, size=SIZE, fourcc=fourcc)
    expected = decoded(video)
    source = open_source(f"oak-replay:{video}", realtime=False)
    assert isinstance(source, OakReplaySource)
    with source:
        assert source.size == SIZE and source.fps == pytest.approx(30.0)
        frames = []
        for frame in source:
            frames.append(frame)
            time.sleep(0.005)  # a reader slower than the replay must still get the last queued frames
    assert [f.index for f in frames] == list(range(12))
    assert all(np.array_equal(f.image, e) for f, e in zip(frames, expected, strict=True))
    # depthai's host timestamps are on the monotonic clock the rest of the node uses.
    assert abs(frames[-1].t_capture_ns - time.monotonic_ns()) < 5e9


def test_depthai_replay_missing_file_and_no_device():
    with pytest.raises(SourceError, match="no such video"):
        OakReplaySource("/nonexistent/clip.mp4").open()
    import depthai

    # The live device path cannot run without hardware; at least the v3 API it calls must exist.
    for owner, name in (
        (depthai.node.Camera, "build"),
        (depthai.node.Camera, "requestOutput"),
        (depthai.CameraBoardSocket, "CAM_A"),
        (depthai.ImgFrame.Type, "BGR888i"),
        (depthai.Device, "getAllAvailableDevices"),
        (depthai.MessageQueue, "QueueException"),
    ):
        assert hasattr(owner, name), f"depthai {depthai.__version__} lacks {owner.__name__}.{name}"
    if not depthai.Device.getAllAvailableDevices():
        with pytest.raises(SourceError, match="no OAK device"):
            OakSource().open()


def test_synthetic_actor_shot_plays_with_the_actors_crop(tmp_path):
    actor = write_actor(
        tmp_path / "actor", frames=6, size=(200, 150), crop=(40, 15, 120, 90), shots=("pangram_01", "rom_01")
    )
    source = open_source(f"synth:{actor}:rom_01", realtime=False)
    assert isinstance(source, SynthShotSource)
    with source:
        assert source.size == (200, 150) and source.fps == 30.0
        assert source.crop_hint.as_tuple() == (40, 15, 120, 90)
        frames = list(source)
    assert len(frames) == 6
    assert all(np.array_equal(f.image, frame_image(f.index, (200, 150), seed=2)) for f in frames)
    default = open_source(f"synth:{actor}", realtime=False)
    assert default.shot.name == "pangram_01"  # the validation shot: footage the network never saw
    with pytest.raises(SourceConfigError, match="no shot 'nope'"):
        open_source(f"synth:{actor}:nope")


@pytest.mark.parametrize(
    "spec,match",
    [
        ("cam:x", "device index"),
        ("/no/such/file.mp4", "not a known source"),
        ("synth:/no/actor", "not an actor directory"),
    ],
)
def test_bad_specs_say_what_was_expected(spec, match):
    with pytest.raises(SourceConfigError, match=match):
        open_source(spec)


class FailsOnce(FileSource):
    """A real video source whose first connection breaks at frame 5, like a cable pulled mid-take."""

    opens = 0

    def open(self, resume_from=0):
        FailsOnce.opens += 1
        return super().open(resume_from)

    def read(self):
        if FailsOnce.opens == 1 and self._index == 5:
            raise SourceError("USB link lost")
        return super().read()


def test_a_source_that_fails_and_returns_resumes_without_losing_a_frame(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=10, size=SIZE)
    events = []
    source = ReconnectingSource(FailsOnce(video, realtime=False), on_event=events.append, backoff_s=(0.05, 0.2))
    assert source.open(timeout_s=5)
    frames, nones = [], 0
    while not source.ended:
        frame = source.read(timeout_s=0.5)
        if frame is None:
            nones += 1
        else:
            frames.append(frame)
    assert [f.index for f in frames] == list(range(10))
    assert all(np.array_equal(f.image, frame_image(f.index, SIZE)) for f in frames)
    assert [e.kind for e in events] == ["opened", "failed", "opened", "ended"]
    assert "USB link lost" in events[1].message and "retrying in 0.05 s" in events[1].message
    assert source.failures == 1 and source.reconnects == 1 and nones >= 1


def test_backoff_grows_while_the_source_stays_missing(tmp_path):
    events = []
    source = ReconnectingSource(
        FileSource(tmp_path / "later.mkv", realtime=False), on_event=events.append, backoff_s=(0.02, 0.08)
    )
    assert not source.open(timeout_s=0.3)
    delays = [float(e.message.rsplit("retrying in ", 1)[1].split()[0]) for e in events if e.kind == "failed"]
    assert delays[:4] == [0.02, 0.04, 0.08, 0.08]
    write_video(tmp_path / "later.mkv", frames=3, size=SIZE)
    assert source.open(timeout_s=2)
    assert [source.read().index for _ in range(3)] == [0, 1, 2]


def test_rotated_source_turns_frames_and_size(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=3, size=SIZE)
    with open_source(str(video), realtime=False, rotate_deg=90) as source:
        assert source.size == (SIZE[1], SIZE[0])
        frames = list(source)
    assert [f.index for f in frames] == [0, 1, 2]
    assert all(np.array_equal(f.image, np.rot90(frame_image(f.index, SIZE), k=-1)) for f in frames)
    with pytest.raises(SourceConfigError, match="--rotate 45"):
        open_source(str(video), rotate_deg=45)


def test_live_sources_are_read_on_a_grabber_thread_that_keeps_every_frame(tmp_path):
    from capture_node.sources import GrabberSource

    video = write_video(tmp_path / "a.mkv", frames=8, size=SIZE)
    source = GrabberSource(CameraSource(str(video))).open()
    try:
        # a busy capture loop that reads nothing: the camera keeps delivering meanwhile, all 8 frames are
        # pulled, then the stream's end as a failure
        wait_until(lambda: source.backlog == 9, 10, what="the grabber to hold all 8 frames and the end")
        assert [source.read().index for _ in range(8)] == list(range(8))
        with pytest.raises(SourceError, match="stopped delivering"):
            source.read()
    finally:
        source.close()
    assert isinstance(open_source("rtsp://127.0.0.1:9/none"), GrabberSource)


class Silent(CameraSource):
    """A camera that opens, delivers two frames, then hangs in read (a wedged driver)."""

    def read(self):
        if self._count >= 2:
            time.sleep(1.0)
        return super().read()


def test_a_stalled_camera_becomes_a_reconnect(tmp_path):
    from capture_node.sources import GrabberSource

    video = write_video(tmp_path / "a.mkv", frames=8, size=SIZE)
    source = GrabberSource(Silent(str(video)), stall_s=0.3).open()
    try:
        assert [source.read().index for _ in range(2)] == [0, 1]
        with pytest.raises(SourceError, match=r"no frame for 0.3 s \(camera stalled\)"):
            source.read()
    finally:
        source.close()
