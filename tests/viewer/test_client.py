"""StreamClient against a real solver stand-in on real ZeroMQ sockets (ephemeral loopback ports)."""

import time

import numpy as np
import pytest

from protocol.messages import topic_prefix
from tests.ports import free_port, tcp
from tests.viewer.meshes import describe_reply, face_mesh, open_jaw
from tests.viewer.solver_double import SolverDouble
from viewer.client import StreamClient


@pytest.fixture(scope="module")
def mesh():
    return face_mesh()


def poll_until(client, condition, publish=None, timeout_s=5.0):
    """Poll (publishing between polls, since SUB joins late) until condition() holds; returns the last frame."""
    deadline, last = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        if publish is not None:
            publish()
        frame = client.poll(20)
        last = frame if frame is not None else last
        if condition():
            return last
    raise AssertionError(f"timed out; status {client.status()}, counts {client.counts}, error {client.last_error!r}")


def test_describe_retries_until_the_solver_answers_then_frames_flow(mesh):
    rest, triangles = mesh
    pub, control = tcp(free_port()), tcp(free_port())  # bound later, when the solver comes up
    with StreamClient(pub, control, describe_timeout_ms=100, stale_ms=500) as client:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.35:
            assert client.poll(20) is None
        assert client.status() == "waiting" and client.counts.describe_retries >= 2
        solver = SolverDouble(describe_reply(rest, triangles), pub, control)
        try:
            poll_until(client, lambda: client.describe is not None)
            assert client.describe.model_id == "synthetic-jaw" and client.encoding == "f32"
            target = open_jaw(rest, 20.0)
            frame = poll_until(client, lambda: client.counts.frames > 0, lambda: solver.publish(target))
            np.testing.assert_array_equal(frame.vertices, target)
            assert client.status() == "connected"
            assert frame.latency_ms is not None and 0 <= frame.latency_ms < 1000
        finally:
            solver.close()


def test_publisher_restart_is_shown_and_recovered_without_restarting_the_client(mesh):
    rest, triangles = mesh
    solver = SolverDouble(describe_reply(rest, triangles, model_id="model-a"))
    pub, control = solver.pub_endpoint, solver.control_endpoint
    with StreamClient(pub, control, describe_timeout_ms=150, stale_ms=200, restarted_hold_ms=300) as client:
        poll_until(client, lambda: client.counts.frames >= 3, lambda: solver.publish(rest))
        assert client.status() == "connected" and client.model_id == "model-a"
        solver.close()  # the solver process goes away: once what was queued is drained, silence is stale
        poll_until(client, lambda: client.status() == "stale")
        solver = SolverDouble(describe_reply(rest, triangles, model_id="model-b"), pub, control)
        try:
            jaw = open_jaw(rest, 15.0)
            poll_until(client, lambda: client.counts.restarts == 1, lambda: solver.publish(jaw))
            assert client.status() == "restarted"
            frame = poll_until(
                client, lambda: client.model_id == "model-b" and client.counts.frames >= 4, lambda: solver.publish(jaw)
            )
            assert client.counts.describes == 2 and solver.describes_answered == 1
            time.sleep(0.35)
            frame = poll_until(client, lambda: client.status() == "connected", lambda: solver.publish(jaw))
            np.testing.assert_array_equal(frame.vertices, jaw)
            assert client.counts.restarts == 1 and client.counts.dropped == 0
        finally:
            solver.close()


def test_bad_and_mismatched_messages_are_skipped_and_counted(mesh):
    rest, triangles = mesh
    solver = SolverDouble(describe_reply(rest, triangles))
    try:
        with StreamClient(solver.pub_endpoint, solver.control_endpoint) as client:
            poll_until(client, lambda: client.counts.frames > 0, lambda: solver.publish(rest))
            before = client.counts.frames
            solver.send_raw(topic_prefix("verts/f32") + b"\x82\xa3hdr\xc0")  # a truncated, invalid map
            solver.publish(rest[:100])  # a valid message, wrong vertex count for the described model
            target = open_jaw(rest, 10.0)
            solver.publish(target)
            frame = poll_until(client, lambda: client.counts.frames > before)
            assert client.counts.decode_errors == 1 and client.counts.mismatched == 1
            assert "expected data of shape [1280, 3]" in client.last_error
            np.testing.assert_array_equal(frame.vertices, target)
    finally:
        solver.close()


def test_f16_and_pca_streams_decode_to_vertices(mesh):
    rest, triangles = mesh
    reply = describe_reply(rest, triangles, encodings=("verts/pca",))
    solver = SolverDouble(reply)
    try:
        with StreamClient(solver.pub_endpoint, solver.control_endpoint) as client:
            coeffs = np.array([2.5, 0.0, 0.1, -0.2], np.float32)
            frame = poll_until(
                client, lambda: client.counts.frames > 0, lambda: solver.publish(encoding="pca", coeffs=coeffs)
            )
            assert client.encoding == "pca"
            expected = (reply.mean + coeffs @ reply.basis).reshape(-1, 3)
            np.testing.assert_allclose(frame.vertices, expected, atol=1e-5)
        with StreamClient(solver.pub_endpoint, solver.control_endpoint, encoding="f16") as client:
            target = open_jaw(rest, 12.0)
            frame = poll_until(client, lambda: client.counts.frames > 0, lambda: solver.publish(target, encoding="f16"))
            assert frame.vertices.dtype == np.float32
            np.testing.assert_allclose(frame.vertices, target, atol=1e-2)
    finally:
        solver.close()


def inproc_solver(reply, name: str) -> SolverDouble:
    """A solver double on inproc endpoints (the client shares zmq.Context.instance()): inproc hands each
    message to the subscriber's queue before publish() returns, so a burst has fully landed when the test
    polls, with no sleep and no race against a TCP I/O thread."""
    return SolverDouble(reply, f"inproc://{name}-vertices", f"inproc://{name}-control")


def test_latest_only_counts_skipped_and_dropped_frames(mesh):
    rest, triangles = mesh
    solver = inproc_solver(describe_reply(rest, triangles), "skipped")
    try:
        with StreamClient(solver.pub_endpoint, solver.control_endpoint) as client:
            poll_until(client, lambda: client.counts.frames > 0, lambda: solver.publish(rest))
            while client.poll(50) is not None:  # settle: nothing left in flight
                pass
            skipped, frames = client.counts.skipped, client.counts.frames
            for i in range(5):
                solver.publish(open_jaw(rest, float(i)))
            solver.publish(open_jaw(rest, 9.0), skip_seq=3)  # three frames lost on the way
            frame = client.poll(100)
            assert frame is not None and client.counts.frames == frames + 1
            np.testing.assert_allclose(frame.vertices, open_jaw(rest, 9.0))
            assert client.counts.skipped - skipped == 5
            assert client.counts.dropped == 3
    finally:
        solver.close()


def test_heartbeats_keep_the_stream_connected_without_frames(mesh):
    rest, triangles = mesh
    solver = SolverDouble(describe_reply(rest, triangles))
    try:
        with StreamClient(solver.pub_endpoint, solver.control_endpoint, stale_ms=150) as client:
            poll_until(client, lambda: client.counts.heartbeats > 0, solver.heartbeat)
            assert client.status() == "connected" and client.counts.frames == 0
            poll_until(client, lambda: client.status() == "stale")  # heartbeats stopped: stale after 150 ms
    finally:
        solver.close()


def test_describe_reply_with_a_wrong_topology_hash_is_refused(mesh):
    rest, triangles = mesh
    reply = describe_reply(rest, triangles)
    reply.topology_hash = "0" * 16
    solver = SolverDouble(reply)
    try:
        with StreamClient(solver.pub_endpoint, solver.control_endpoint, describe_timeout_ms=100) as client:
            # The protocol reader refuses it (PROTOCOL.md: readers check topo against the triangles).
            poll_until(client, lambda: "body.topo" in client.last_error)
            assert client.describe is None and client.counts.decode_errors >= 1
    finally:
        solver.close()


def test_unknown_encoding_is_refused():
    with pytest.raises(ValueError, match="encoding"):
        StreamClient("tcp://127.0.0.1:1", "tcp://127.0.0.1:2", encoding="f64")


def test_a_frame_with_non_finite_vertices_is_counted_and_never_shown(mesh):
    rest, triangles = mesh
    solver = inproc_solver(describe_reply(rest, triangles), "non-finite")
    try:
        with StreamClient(solver.pub_endpoint, solver.control_endpoint) as client:
            poll_until(client, lambda: client.counts.frames > 0, lambda: solver.publish(rest))
            while client.poll(50) is not None:
                pass
            broken = rest.copy()
            broken[7] = np.nan
            solver.publish(broken)
            assert client.poll(100) is None
            assert client.counts.mismatched == 1 and "non-finite" in client.last_error
    finally:
        solver.close()
