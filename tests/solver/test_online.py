"""Online mode over real ZeroMQ sockets with a real exported model.onnx run by onnxruntime."""

import time

import numpy as np
import pytest
import zmq

from protocol import (
    DescribeReply,
    ErrorReply,
    Frame,
    Heartbeat,
    Pong,
    Preview,
    StatsReply,
    VertexFrame,
    encode,
)
from protocol.vertices import decode_vertices
from solver_node.confidence import ConfidenceScorer
from solver_node.model import SolverModel
from solver_node.online import OnlineConfig, OnlineSolver
from tests.solver.conftest import INPUT_HW
from tests.solver.helpers import (
    SOURCE_STREAM,
    bound_socket,
    make_frame,
    random_images,
    receive,
    request,
    subscriber,
)
from tests.waiting import wait_until


@pytest.fixture
def context():
    ctx = zmq.Context()
    yield ctx
    ctx.destroy(linger=0)


@pytest.fixture(scope="module")
def model(tiny_model):
    return SolverModel(tiny_model[0], provider="cpu")


def start_node(model, context, frames_endpoint, **overrides):
    config = OnlineConfig(
        frames=frames_endpoint, publish="tcp://127.0.0.1:*", control="tcp://127.0.0.1:*", heartbeat_s=0.05, **overrides
    )
    return OnlineSolver(model, config, context).start()


def ready_subscriber(context, node, topics):
    """A vertex-stream SUB whose subscription has reached the node (it has seen a heartbeat)."""
    sock = subscriber(context, node.endpoints["publish"], [*topics, Heartbeat.TOPIC])
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        if isinstance(receive(sock, 0.5), Heartbeat):
            return sock
    raise AssertionError("no heartbeat from the solver within 5 s")


def collect(sock, count, timeout_s=10.0, kinds=(VertexFrame,)):
    out, deadline = [], time.monotonic() + timeout_s
    while len(out) < count and time.monotonic() < deadline:
        message = receive(sock, 0.2)
        if isinstance(message, kinds):
            out.append(message)
    return out


def test_lossless_every_frame_in_order_all_encodings(model, context):
    push, endpoint = bound_socket(context, zmq.PUSH)
    node = start_node(
        model, context, endpoint, frames_pattern="pull", lossless=True, max_batch=8, encodings=["f32", "f16", "pca"]
    )
    try:
        verts = ready_subscriber(context, node, ["verts/f32", "verts/f16", "verts/pca"])
        images = random_images(60, INPUT_HW, seed=1)
        sent = [make_frame(seq, images[seq]) for seq in range(len(images))]
        for frame in sent:
            push.send(encode(frame))
        got = collect(verts, 3 * len(sent))
        assert len(got) == 3 * len(sent), f"frames in {len(sent)}, vertex frames out {len(got)} / 3"
        describe = request(context, node.endpoints["control"], "describe")
        by_encoding = {e: [m for m in got if m.encoding == e] for e in ("f32", "f16", "pca")}
        want_vertices, want_coeffs = model.solve(images)
        want_confidence = ConfidenceScorer.from_card(model.card).score(want_coeffs)
        for encoding, messages in by_encoding.items():
            assert [m.source_seq for m in messages] == list(range(len(sent))), encoding
            assert [m.header.seq for m in messages] == [m.header.seq for m in by_encoding["f32"]]
            for m, frame in zip(messages, sent, strict=True):
                assert m.source_stream == SOURCE_STREAM
                assert m.header.t_capture_ns == frame.header.t_capture_ns
                assert m.header.t_wall_ns == frame.header.t_wall_ns
                assert m.header.timecode == frame.header.timecode
                assert m.topology_hash == model.card.topology_hash and m.model_id == model.card.model_id
                assert m.solve_ns > 0 and m.t_publish_ns >= m.header.t_capture_ns
            decoded = np.stack([decode_vertices(m, describe) for m in messages])
            tolerance = {"f32": 1e-5, "f16": 2e-2, "pca": 1e-4}[encoding]
            np.testing.assert_allclose(decoded, want_vertices, atol=tolerance, err_msg=encoding)
            np.testing.assert_allclose([m.confidence for m in messages], want_confidence, rtol=1e-4)
        # f16 must be the published f32 result rounded, not a different solve
        f16 = np.stack([m.data for m in by_encoding["f16"]])
        np.testing.assert_array_equal(f16, np.stack([m.data for m in by_encoding["f32"]]).astype(np.float16))
        # counted before sent (solver_node/stats.py): every frame received is already in the counters
        stats = request(context, node.endpoints["control"], "stats").stats
        assert stats["frames_received"] == stats["frames_solved"] == len(sent)
        assert stats["frames_skipped"] == 0 and stats["frames_lost"] == 0
        assert stats["messages_published"] == 3 * len(sent)
    finally:
        node.stop()


def test_every_vertex_frame_is_counted_before_it_leaves(model, context):
    """The stats guarantee, checked at the moment each message is handed to the socket: a client can only
    receive a message after that moment, so whatever it asks afterwards includes the frame."""
    push, endpoint = bound_socket(context, zmq.PUSH)
    node = start_node(
        model, context, endpoint, frames_pattern="pull", lossless=True, max_batch=4, encodings=["f32", "f16"]
    )
    publisher, real_send, at_send = node._publisher, node._publisher.send, []

    def send_and_note_counters(message):
        if isinstance(message, VertexFrame):
            stats = node.stats_dict()
            at_send.append((message.source_seq, stats["frames_solved"], stats["messages_published"]))
        return real_send(message)

    publisher.send = send_and_note_counters
    try:
        verts = ready_subscriber(context, node, ["verts/f32", "verts/f16"])
        images = random_images(12, INPUT_HW, seed=3)
        for seq in range(len(images)):
            push.send(encode(make_frame(seq, images[seq])))
        got = collect(verts, 2 * len(images))
        assert len(got) == 2 * len(images)
        assert [seq for seq, _, _ in at_send] == [m.source_seq for m in got]
        for i, (seq, frames_solved, messages_published) in enumerate(at_send):
            assert frames_solved >= seq + 1, f"vertex frame for source seq {seq} left before it was counted"
            assert messages_published >= i + 1, f"message {i} left before it was counted"
        # and over the wire: the reply to a request made after the last frame arrived counts all of them
        stats = request(context, node.endpoints["control"], "stats").stats
        assert stats["frames_solved"] == len(images) and stats["messages_published"] == 2 * len(images)
        assert stats["last_seq"] == max(m.header.seq for m in got)
    finally:
        publisher.send = real_send
        node.stop()


def test_latest_only_skips_stale_frames_under_overload(model, context):
    pub, endpoint = bound_socket(context, zmq.PUB)
    pub.setsockopt(zmq.SNDHWM, 0)
    node = start_node(model, context, endpoint)
    real_solve = model.solve

    def slow_solve(images):
        # The real network still runs; the delay stands in for a network far heavier than the tiny test one.
        time.sleep(0.02)
        return real_solve(images)

    try:
        verts = ready_subscriber(context, node, ["verts/f32"])
        image = random_images(1, INPUT_HW)[0]
        seq = 0
        while not collect(verts, 1, timeout_s=0.05):  # the node's SUB may still be joining
            pub.send(encode(make_frame(seq, image)))
            seq += 1
            assert seq < 500, "solver never answered a frame"
        wait_until(lambda: collect(verts, 1, timeout_s=0.05) == [], 5, what="the vertex stream to fall silent")
        node.model.solve = slow_solve
        first = seq
        for seq in range(first, first + 200):
            pub.send(encode(make_frame(seq, image)))
            time.sleep(0.001)
        last = seq
        got = collect(verts, 200, timeout_s=1.5)
        source_seqs = [m.source_seq for m in got]
        assert source_seqs == sorted(set(source_seqs)), "vertex frames must come out in frame order"
        assert source_seqs[-1] == last, "the newest frame must always be solved"
        assert len(got) < 100, f"{len(got)} of 200 frames solved at 20 ms each: stale work was queued"
        stats = request(context, node.endpoints["control"], "stats").stats
        assert stats["frames_skipped"] + stats["frames_lost"] >= 200 - len(got) - 2
        assert stats["frames_skipped"] > 0
        assert stats["solve_ms_p50"] >= 20 and stats["e2e_latency_ms_p99"] >= stats["solve_ms_p50"]
    finally:
        node.model.solve = real_solve
        node.stop()


def test_bad_input_is_counted_and_the_node_keeps_serving(model, context):
    push, endpoint = bound_socket(context, zmq.PUSH)
    node = start_node(model, context, endpoint, frames_pattern="pull", lossless=True)
    try:
        verts = ready_subscriber(context, node, ["verts/f32"])
        image = random_images(1, INPUT_HW)[0]
        good = encode(make_frame(5, image))
        push.send(b"\x00garbage that is not msgpack \xff\xff")
        push.send(good[: len(good) // 2])  # truncated
        push.send(encode(make_frame(1, random_images(1, (INPUT_HW[0] + 2, INPUT_HW[1]))[0])))  # wrong size
        push.send(encode(make_frame(2, np.zeros((*INPUT_HW, 3), np.uint8))))  # colour, not gray
        preview = make_frame(3, image)
        push.send(encode(Preview(preview.header, image, preview.crop, preview.source_size)))  # not a frame
        # a multipart message: frames are single-part, so the stray second part is a bad message
        push.send_multipart([encode(make_frame(4, image)), b"extra part"])
        push.send(good)
        got = collect(verts, 2)
        assert [m.source_seq for m in got] == [4, 5]
        stats = request(context, node.endpoints["control"], "stats").stats
        assert stats["drops_bad_message"] == 3
        assert stats["drops_wrong_size"] == 2
        assert stats["drops_wrong_topic"] == 1
        assert stats["frames_solved"] == 2
        pong = request(context, node.endpoints["control"], "ping")
        assert isinstance(pong, Pong) and pong.node == "solver"
    finally:
        node.stop()


def test_subscriber_drops_garbage_with_the_frame_prefix(model, context):
    from protocol.messages import topic_prefix

    pub, endpoint = bound_socket(context, zmq.PUB)
    node = start_node(model, context, endpoint)
    try:
        verts = ready_subscriber(context, node, ["verts/f32"])
        good = make_frame(0, random_images(1, INPUT_HW)[0])
        seq = 0
        while not collect(verts, 1, timeout_s=0.05):
            good.header.seq = seq = seq + 1
            pub.send(encode(good))
        before = request(context, node.endpoints["control"], "stats").stats["drops_bad_message"]
        pub.send(topic_prefix(Frame.TOPIC) + b"\x00\x01 truncated junk")
        good.header.seq = seq + 1
        pub.send(encode(good))
        assert [m.source_seq for m in collect(verts, 1)] == [seq + 1]
        assert request(context, node.endpoints["control"], "stats").stats["drops_bad_message"] == before + 1
    finally:
        node.stop()


def test_control_describe_stats_ping_and_bad_requests(model, context):
    push, endpoint = bound_socket(context, zmq.PUSH)
    node = start_node(model, context, endpoint, frames_pattern="pull", encodings=["f16", "pca"])
    try:
        card = model.card
        describe = request(context, node.endpoints["control"], "describe")
        assert isinstance(describe, DescribeReply)
        assert describe.topology_hash == card.topology_hash and describe.model_id == card.model_id
        np.testing.assert_array_equal(describe.triangles, card.triangles)
        np.testing.assert_array_equal(describe.rest, card.rest)
        np.testing.assert_array_equal(describe.basis, card.basis)
        np.testing.assert_array_equal(describe.mean, card.mean)
        np.testing.assert_array_equal(describe.mask, card.mask)
        assert set(describe.regions) == set(card.regions)
        assert describe.crop == tuple(card.crop) and describe.input_hw == tuple(card.input_hw)
        assert describe.encodings == ["verts/f16", "verts/pca"]
        assert describe.meta["provider"] == "CPUExecutionProvider"
        stats = request(context, node.endpoints["control"], "stats")
        assert isinstance(stats, StatsReply)
        for key in (
            "fps_in",
            "fps_out",
            "solve_ms_p50",
            "solve_ms_p99",
            "frames_skipped",
            "e2e_latency_ms_p50",
            "e2e_latency_ms_p99",
            "drops_bad_message",
            "uptime_s",
        ):
            assert key in stats.stats
        assert isinstance(request(context, node.endpoints["control"], "ping"), Pong)
        garbage = request(context, node.endpoints["control"], b"\x93not a request")
        assert isinstance(garbage, ErrorReply) and garbage.code == "bad-request"
        wrong_kind = request(context, node.endpoints["control"], encode(make_frame(0, np.zeros(INPUT_HW, np.uint8))))
        assert isinstance(wrong_kind, ErrorReply) and wrong_kind.code == "bad-request"
        # the node still answers after bad requests
        assert isinstance(request(context, node.endpoints["control"], "ping"), Pong)
        assert request(context, node.endpoints["control"], "stats").stats["control_errors"] == 2
    finally:
        node.stop()


def test_heartbeats_while_idle_repeat_the_last_seq(model, context):
    push, endpoint = bound_socket(context, zmq.PUSH)
    node = start_node(model, context, endpoint, frames_pattern="pull", lossless=True)
    try:
        sock = ready_subscriber(context, node, ["verts/f32"])
        push.send(encode(make_frame(0, random_images(1, INPUT_HW)[0])))
        push.send(encode(make_frame(1, random_images(1, INPUT_HW)[0])))
        solved = collect(sock, 2)
        beats = collect(sock, 3, timeout_s=2, kinds=(Heartbeat,))
        assert len(beats) == 3 and all(b.node == "solver" for b in beats)
        assert all(b.header.stream == solved[-1].header.stream for b in beats)
        assert all(b.header.seq == solved[-1].header.seq for b in beats)
    finally:
        node.stop()


def test_curve_secured_node_refuses_unknown_clients(model, context, tmp_path):
    from protocol.curve import CurveClient, CurveServer, generate_keypair
    from protocol.sockets import ControlClient, ControlTimeout, Pusher, Subscriber

    _, solver_secret = generate_keypair(tmp_path, "solver")
    capture_public, capture_secret = generate_keypair(tmp_path / "capture", "capture")
    viewer_public, viewer_secret = generate_keypair(tmp_path / "clients", "viewer")
    _, intruder_secret = generate_keypair(tmp_path / "intruders", "intruder")
    capture_server = CurveServer.from_files(capture_secret, tmp_path / "solver.key")
    pusher = Pusher("tcp://127.0.0.1:*", curve=capture_server, context=context)
    config = OnlineConfig(
        frames=pusher.endpoint,
        publish="tcp://127.0.0.1:*",
        control="tcp://127.0.0.1:*",
        frames_pattern="pull",
        lossless=True,
        heartbeat_s=0.05,
        server_curve=CurveServer.from_files(solver_secret, tmp_path / "clients"),
        frames_curve=CurveClient.from_files(solver_secret, capture_public),
    )
    node = OnlineSolver(model, config, context).start()
    try:
        viewer = CurveClient.from_files(viewer_secret, tmp_path / "solver.key")
        verts = Subscriber(
            node.endpoints["publish"], ["verts/f32", Heartbeat.TOPIC], latest_only=False, curve=viewer, context=context
        )
        assert isinstance(verts.recv(5000), Heartbeat), "the allowed viewer never got through"
        pusher.send(make_frame(0, random_images(1, INPUT_HW)[0]))
        message = None
        while not isinstance(message, VertexFrame):
            message = verts.recv(5000)
            assert message is not None, "no vertex frame over CURVE"
        assert message.source_seq == 0
        with ControlClient(node.endpoints["control"], timeout_ms=3000, curve=viewer, context=context) as client:
            assert isinstance(client.ping(), Pong)
        intruder = CurveClient.from_files(intruder_secret, tmp_path / "solver.key")
        with ControlClient(
            node.endpoints["control"], timeout_ms=300, retries=0, curve=intruder, context=context
        ) as client:
            with pytest.raises(ControlTimeout):
                client.ping()
    finally:
        node.stop()
        pusher.close()


def test_lossless_subscriber_solves_every_frame_in_order(model, context):
    from protocol.sockets import Publisher

    publisher = Publisher("tcp://127.0.0.1:*", context=context, sndhwm=0)
    node = start_node(model, context, publisher.endpoint, lossless=True, max_batch=4)
    try:
        verts = ready_subscriber(context, node, ["verts/f32"])
        image = random_images(1, INPUT_HW)[0]
        probe = 0
        while not collect(verts, 1, timeout_s=0.05):  # until the node's subscription has joined
            publisher.send(make_frame(probe, image))
            probe += 1
        wait_until(lambda: not collect(verts, 1, timeout_s=0.05), 5, what="the vertex stream to fall silent")
        first = probe + 10
        for seq in range(first, first + 150):
            publisher.send(make_frame(seq, image))
        got = collect(verts, 150)
        assert [m.source_seq for m in got] == list(range(first, first + 150))
    finally:
        node.stop()
        publisher.close()
