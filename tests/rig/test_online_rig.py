"""rig/weights from a live solver node: real ZeroMQ sockets, the rig model run by onnxruntime."""

import numpy as np
import pytest
import zmq

from formats.model_file import read_card
from protocol import DescribeReply, RigWeights, VertexFrame, encode
from protocol.rig import check_weights
from solver_node.filtering import FilterSettingsError
from solver_node.model import SolverModel
from solver_node.online import OnlineConfig, OnlineSolver
from solver_node.rig import RigOutput, frame_time_s, parse_weight_filter
from tests.rig.conftest import INPUT_HW
from tests.solver.helpers import bound_socket, make_frame, random_images, request
from tests.solver.test_online import collect, ready_subscriber


@pytest.fixture
def context():
    ctx = zmq.Context()
    yield ctx
    ctx.destroy(linger=0)


@pytest.fixture(scope="module")
def model(rig_model):
    return SolverModel(rig_model, provider="cpu")


def _run(model, context, frames=40, **overrides):
    push, endpoint = bound_socket(context, zmq.PUSH)
    config = OnlineConfig(
        frames=endpoint, publish="tcp://127.0.0.1:*", control="tcp://127.0.0.1:*", heartbeat_s=0.05,
        frames_pattern="pull", lossless=True, **overrides,
    )  # fmt: skip
    node = OnlineSolver(model, config, context).start()
    try:
        sub = ready_subscriber(context, node, ["verts/f32", RigWeights.TOPIC])
        images = random_images(frames, INPUT_HW, seed=4)
        sent = [make_frame(seq, images[seq]) for seq in range(frames)]
        for frame in sent:
            push.send(encode(frame))
        got = collect(sub, 2 * frames, kinds=(VertexFrame, RigWeights))
        describe = request(context, node.endpoints["control"], "describe")
        stats = request(context, node.endpoints["control"], "stats").stats
    finally:
        node.stop()
        push.close()
    return sent, got, describe, stats


def test_every_solve_publishes_the_weights_of_its_vertices_with_the_same_header(model, context):
    sent, got, describe, stats = _run(model, context, rig_filter="off")
    assert isinstance(describe, DescribeReply) and describe.rig == model.card.rig
    assert "rig/weights" in describe.encodings and describe.meta["rig_filter"] == "off"
    assert describe.meta["vertex_filter"] == "off"
    verts = [m for m in got if isinstance(m, VertexFrame)]
    weights = [m for m in got if isinstance(m, RigWeights)]
    assert len(verts) == len(weights) == len(sent)
    solve = RigOutput.from_card(read_card(model.path)).solve
    low, high = solve.low, solve.high
    for v, w, frame in zip(verts, weights, sent, strict=True):
        assert w.header == v.header and w.header.timecode == frame.header.timecode
        assert (w.source_seq, w.model_id, w.rig_hash) == (frame.header.seq, model.card.model_id, describe.rig.hash)
        values = check_weights(w, describe.rig)
        assert np.all(values >= low) and np.all(values <= high)
        np.testing.assert_allclose(values, solve.solve(v.data), atol=1e-6)
        assert w.solve_ns >= v.solve_ns
    assert stats["rig_solve_ms_p50"] > 0


def test_the_filter_runs_on_the_timecode_and_is_reported(model, context):
    sent, got, describe, _ = _run(model, context, frames=30)
    assert describe.meta["rig_filter"] == parse_weight_filter("default").text() != "off"
    verts = [m for m in got if isinstance(m, VertexFrame)]
    weights = np.stack([m.weights for m in got if isinstance(m, RigWeights)])
    offline = RigOutput.from_card(read_card(model.path), parse_weight_filter("default"))
    times = [frame_time_s(f.header) for f in sent]
    expected = offline.weights_many(np.stack([v.data for v in verts]), np.array(times))
    np.testing.assert_allclose(weights, expected, atol=1e-5)  # online and batch: the same filter, same output
    raw = offline.solve.solve_many(np.stack([v.data for v in verts]))
    second = lambda w: np.sqrt(np.mean(np.diff(w, 2, axis=0) ** 2))  # noqa: E731
    assert second(weights) < second(raw)  # random images give jittery weights; the filter calms them


def test_no_rig_flag_and_bad_filter_settings(model, context):
    _, got, describe, _ = _run(model, context, frames=5, rig=False)
    assert describe.rig is None and not any(isinstance(m, RigWeights) for m in got)
    with pytest.raises(FilterSettingsError, match="--rig-filter 'lips=3:1'.*eyes, mouth, rest"):
        parse_weight_filter("lips=3:1")
