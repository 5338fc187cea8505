"""The viewer's client takes rig/weights of the described rig, and its HUD line shows the strongest ones."""

import time

import numpy as np
import zmq

from protocol import encode
from protocol.rig import Rig, RigTarget
from solver_node.model import SolverModel
from solver_node.online import OnlineConfig, OnlineSolver
from tests.rig.conftest import INPUT_HW
from tests.solver.helpers import bound_socket, make_frame, random_images
from viewer.client import StreamClient
from viewer.hud import strongest_weights


def test_the_hud_line_lists_the_largest_weights_first():
    rig = Rig(tuple(RigTarget(n, (-1.0, 1.0)) for n in ("jawOpen", "smile_L", "blink_L", "gazeX")))
    assert strongest_weights(rig, [0.1, 0.62, 0.0, -0.7]) == "rig gazeX -0.70  smile_L 0.62  jawOpen 0.10"


def test_the_client_keeps_the_latest_weights_of_a_live_solver(rig_model):
    context = zmq.Context()
    push, endpoint = bound_socket(context, zmq.PUSH)
    config = OnlineConfig(frames=endpoint, publish="tcp://127.0.0.1:*", control="tcp://127.0.0.1:*",
                          heartbeat_s=0.05, frames_pattern="pull", lossless=True)  # fmt: skip
    node = OnlineSolver(SolverModel(rig_model, provider="cpu"), config, context).start()
    images = random_images(100, INPUT_HW, seed=3)
    try:
        with StreamClient(node.endpoints["publish"], node.endpoints["control"]) as client:
            deadline, seq = time.monotonic() + 30, 0
            while client.latest_weights is None and time.monotonic() < deadline:
                if client.describe is not None and seq < len(images):
                    push.send(encode(make_frame(seq, images[seq])))
                    seq += 1
                client.poll(20)
            weights = client.latest_weights
            assert weights is not None, f"no rig/weights reached the viewer's client: {client.counts}"
            assert weights.rig_hash == client.describe.rig.hash and client.counts.decode_errors == 0
            line = strongest_weights(client.describe.rig, weights.weights)
            top = int(np.argmax(np.abs(weights.weights)))
            assert line.startswith(f"rig {client.describe.rig.targets[top].name} ")
    finally:
        node.stop()
        context.destroy(linger=0)
