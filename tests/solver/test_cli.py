"""The solver-node command line as a real process: online with a TOML config, clean stop, clear errors."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import zmq

from common.logs import find_ready
from protocol import Heartbeat, Pong, VertexFrame, encode
from protocol.sockets import ControlClient, Pusher, Subscriber
from tests.solver.conftest import INPUT_HW
from tests.solver.helpers import make_frame, random_images

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def solver_command(*args):
    return [sys.executable, "-m", "solver_node.cli", *args]


def test_online_process_with_config_file(tiny_model, tmp_path):
    frames_ep, publish_ep, control_ep = (f"ipc://{tmp_path}/{name}" for name in ("frames", "verts", "control"))
    config = tmp_path / "solver.toml"
    # top-level keys apply to every command, the [online] table only to `online`; the flag below wins
    config.write_text(
        f'model = "{tiny_model[0]}"\nthreads = 1\n\n[online]\nconnect = "{frames_ep}"\n'
        f'publish = "{publish_ep}"\ncontrol = "{control_ep}"\nencodings = "f16"\nlossless = true\n'
        f'connect-pattern = "pull"\nheartbeat-s = 0.1\n'
    )
    context = zmq.Context()
    pusher = Pusher(frames_ep, context=context)
    process = subprocess.Popen(
        solver_command("online", "--config", str(config), "--encodings", "f32,pca"),
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        control = ControlClient(control_ep, timeout_ms=3000, retries=3, context=context)
        assert isinstance(control.ping(), Pong)
        describe = control.describe()
        assert describe.encodings == ["verts/f32", "verts/pca"]
        verts = Subscriber(publish_ep, ["verts/f32", "verts/pca", Heartbeat.TOPIC], latest_only=False, context=context)
        while not isinstance(verts.recv(3000), Heartbeat):
            pass
        images = random_images(5, INPUT_HW)
        for seq, image in enumerate(images):
            pusher.send(make_frame(seq, image))
        got = []
        while len(got) < 10:
            message = verts.recv(5000)
            assert message is not None, "no vertex frames from the solver process"
            if isinstance(message, VertexFrame):
                got.append(message)
        assert sorted((m.encoding, m.source_seq) for m in got) == sorted(
            (e, s) for e in ("f32", "pca") for s in range(5)
        )
        assert control.stats().stats["frames_solved"] == 5
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=10)
        assert process.returncode == 0, stderr
        assert "stopped after 5 frames solved" in stderr
        # the ready line names the endpoints the node actually holds (what a launcher or a test reads back)
        assert find_ready(stderr) == {"frames": frames_ep, "publish": publish_ep, "control": control_ep}
    finally:
        if process.poll() is None:
            process.kill()
        context.destroy(linger=0)


def test_clear_errors_for_bad_model_and_options(tiny_model, tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"nope")
    result = subprocess.run(
        solver_command("online", "--model", str(junk)), cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 1 and "junk.onnx" in result.stderr and "Traceback" not in result.stderr
    result = subprocess.run(
        solver_command("online", "--model", str(tiny_model[0]), "--encodings", "f64"),
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and "f64" in result.stderr
    bad_config = tmp_path / "bad.toml"
    bad_config.write_text('frame = "tcp://127.0.0.1:5550"\n')
    result = subprocess.run(
        solver_command("online", "--config", str(bad_config), "--model", str(tiny_model[0])),
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and "unknown key 'frame'" in result.stderr
    help_text = subprocess.run(
        solver_command("batch", "--help"), cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60
    ).stdout
    assert "--batch" in help_text and "default: pc2,npy" in help_text


def test_frame_encoding_roundtrip_helper_is_protocol_encode():
    # the test sender speaks the real protocol: one message decodes to what was sent
    from protocol import decode

    frame = make_frame(3, random_images(1, INPUT_HW)[0])
    again = decode(encode(frame))
    assert again.header.seq == 3 and again.image.shape == INPUT_HW


def test_solver_never_imports_torch(tiny_model, tmp_path):
    """The node runs on machines without torch: loading, solving and batch writing must not pull it in."""
    code = (
        "import sys, numpy as np\n"
        "from solver_node import batch, cli, online\n"
        "from solver_node.model import SolverModel\n"
        f"m = SolverModel({str(tiny_model[0])!r})\n"
        "m.solve(np.zeros((1, *m.input_hw), np.uint8))\n"
        "assert 'torch' not in sys.modules, sorted(k for k in sys.modules if k.startswith('torch'))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
