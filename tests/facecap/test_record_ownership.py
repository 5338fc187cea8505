"""Recorders never destroy an earlier recording, with real processes: a real solver-node online fed frames over
ZeroMQ, real `facecap record` processes into one folder, and `python -m protocol.recording record` into one file.

A second run without a flag is refused; a run given --overwrite that receives nothing leaves every byte as
it was; a second recorder into a folder that one is writing is refused naming it; --append adds after the
earlier frames, which stay bit for bit."""

import signal
import threading
import time

import numpy as np
import pytest

from common.errors import ExitCode
from formats.pointcache import read_pc2
from protocol import Frame
from protocol.recording import RecordingReader
from protocol.sockets import Publisher, make_header, new_stream_id
from tests.e2e.chain import established_to, log_text, start, start_solver, stop, wait_exit, wait_for_log
from tests.solver.conftest import INPUT_HW, grid_mesh
from tests.solver.helpers import random_images
from tests.waiting import wait_until

FILES = ("mesh.obj", "vertices.pc2", "stream.fcrec", "frames.json")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    from trainer.training.export import make_test_model

    path = tmp_path_factory.mktemp("model") / "model.onnx"
    make_test_model(path, grid_mesh(), input_hw=INPUT_HW, seed=0, source_size=(320, 240))
    return path


class Feed:
    """Capture frames published to the solver for as long as `running` (the solver solves each)."""

    def __init__(self):
        self.publisher = Publisher("tcp://127.0.0.1:*")
        self.stream = new_stream_id()
        self.seq = 0
        self.sending = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        images = random_images(8, INPUT_HW)
        while not self._stop.is_set():
            if self.sending.is_set():
                image = images[self.seq % len(images)]
                self.publisher.send(Frame(make_header(self.stream, self.seq), image, (0, 0, 320, 240), (320, 240)))
                self.seq += 1
            time.sleep(0.02)

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.publisher.close()


def snapshot(folder):
    return {name: (folder / name).read_bytes() for name in FILES if (folder / name).exists()}


def recorder(name, publish, control, out, logs, **options):
    node = start(name, "facecap record", {"connect": publish, "control": control, "out": str(out), **options}, logs)
    return node


def subscribed(node, publish):
    port = int(publish.rsplit(":", 1)[1])
    wait_until(lambda: established_to(node.process.pid, port) or not node.running, 30, f"{node.name} to subscribe")


def test_facecap_record_never_destroys_an_earlier_recording(model_path, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    out = tmp_path / "rec"
    feed = Feed()
    solver = first = None
    try:
        solver, publish, control = start_solver("solver", logs, model_path, feed.publisher.endpoint)
        first = recorder("first", publish, control, out, logs, frames=10)
        subscribed(first, publish)
        feed.sending.set()
        assert wait_exit(first, 60) == 0, first.log_tail(20)
        feed.sending.clear()
        before = snapshot(out)
        assert set(before) == set(FILES) and len(read_pc2(out / "vertices.pc2")) == 10

        again = recorder("again", publish, control, out, logs, frames=5)
        assert wait_exit(again, 60) == ExitCode.CONFLICT
        said = log_text(again)
        assert "holds an earlier recording" in said and "--overwrite" in said and "--append" in said, said[-800:]
        assert "Traceback" not in said

        # --overwrite, but nothing arrives before Ctrl-C; meanwhile a second recorder into the folder is refused
        idle = recorder("idle", publish, control, out, logs, overwrite=True)
        wait_for_log(idle, "replacing the earlier recording", 30)
        intruder = recorder("intruder", publish, control, out, logs, overwrite=True)
        assert wait_exit(intruder, 60) == ExitCode.CONFLICT
        assert f"another run is writing here: pid {idle.process.pid}" in log_text(intruder), log_text(intruder)[-800:]
        subscribed(idle, publish)
        idle.process.send_signal(signal.SIGINT)
        assert wait_exit(idle, 30) == ExitCode.UNAVAILABLE
        assert "no frame arrived" in log_text(idle) and "left as it was" in log_text(idle)
        assert snapshot(out) == before  # every byte of the earlier recording
        assert not [p.name for p in out.iterdir() if p.name.endswith(".partial")]

        more = recorder("more", publish, control, out, logs, frames=6, append=True)
        subscribed(more, publish)
        feed.sending.set()
        assert wait_exit(more, 60) == 0, more.log_tail(20)
        assert "recorded 6 frames, 16 in all," in log_text(more), more.log_tail(5)
        feed.sending.clear()
    finally:
        stop(first, solver)
        feed.close()
    cache = read_pc2(out / "vertices.pc2")
    assert len(cache) == 16
    np.testing.assert_array_equal(cache[:10], np.frombuffer(before["vertices.pc2"][32:], "<f4").reshape(10, -1, 3))
    assert len(RecordingReader(out / "stream.fcrec")) == 16
    assert (out / "stream.fcrec").read_bytes().startswith(before["stream.fcrec"])


def test_stream_recorder_refuses_an_existing_file_and_keeps_it_when_nothing_arrives(tmp_path):
    from click.testing import CliRunner

    from protocol.recording import cli
    from tests.protocol.test_recording import _write

    out = tmp_path / "take.fcrec"
    _write(out, 3)
    before = out.read_bytes()
    with Publisher("tcp://127.0.0.1:*") as pub:
        refused = CliRunner().invoke(cli, ["record", str(out), "--connect", pub.endpoint, "--seconds", "0.2"])
        assert (
            refused.exit_code == ExitCode.CONFLICT and "--append" in refused.output and "--overwrite" in refused.output
        )
        quiet = CliRunner().invoke(
            cli, ["record", str(out), "--connect", pub.endpoint, "--seconds", "0.3", "--overwrite"]
        )
    assert quiet.exit_code == ExitCode.UNAVAILABLE and "left as it was" in quiet.output, quiet.output
    assert out.read_bytes() == before and not (tmp_path / "take.fcrec.partial").exists()
    from protocol.recording import record_file
    from protocol.sockets import Subscriber
    from tests.protocol.helpers import vertex_frame, wait_joined

    with Publisher("tcp://127.0.0.1:*") as pub, Subscriber(pub.endpoint, ["verts/f32"], latest_only=False) as sub:
        wait_joined(pub, sub)
        sender = threading.Thread(target=lambda: [pub.send(vertex_frame(seq)) for seq in range(3, 8)])
        sender.start()
        assert record_file(sub, out, append=True, max_messages=5, duration_s=10) == 5
        sender.join()
    assert len(RecordingReader(out)) == 8 and out.read_bytes().startswith(before)
