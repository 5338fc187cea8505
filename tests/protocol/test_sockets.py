"""Live sockets over tcp loopback and ipc: delivery, bookkeeping, back-pressure, conflation, control."""

import socket as pysocket
import threading
import time

import numpy as np
import pytest
import zmq

from protocol import DescribeReply, ErrorReply, Pong, Request, StatsReply, VertexFrame, encode, topology_hash
from protocol.sockets import (
    ControlClient,
    ControlServer,
    ControlTimeout,
    Publisher,
    Puller,
    Pusher,
    RemoteError,
    SendTimeout,
    Subscriber,
)
from protocol.vectors.generate import VECTOR_DIR
from tests.protocol.helpers import vertex_frame, wait_joined


@pytest.fixture(params=["tcp", "ipc"])
def endpoint(request, tmp_path):
    return "tcp://127.0.0.1:*" if request.param == "tcp" else f"ipc://{tmp_path}/verts.sock"


@pytest.mark.parametrize("encoding", ["f32", "f16", "pca"])
def test_vertex_frames_arrive_bit_exact(endpoint, encoding):
    with Publisher(endpoint) as pub, Subscriber(pub.endpoint, [f"verts/{encoding}"], latest_only=False) as sub:
        wait_joined(pub, sub)
        sent = [vertex_frame(seq, encoding) for seq in range(20)]
        for message in sent:
            pub.send(message)
        got = [sub.recv(timeout_ms=2000) for _ in sent]
        assert [m.header.seq for m in got] == list(range(20))
        for a, b in zip(sent, got, strict=True):
            assert b.data.dtype == a.data.dtype and b.data.tobytes() == a.data.tobytes()
        assert sub.stats.sequence_gaps == 0 and sub.stats.received == 20


def test_topic_prefix_filters_other_encodings():
    with Publisher("tcp://127.0.0.1:*") as pub, Subscriber(pub.endpoint, ["verts/pca"], latest_only=False) as sub:
        wait_joined(pub, sub)
        pub.send(vertex_frame(0, "f32"))
        pub.send(vertex_frame(0, "pca"))
        first = sub.recv(timeout_ms=2000)
        assert first.encoding == "pca" and sub.recv(timeout_ms=100) is None


def test_gaps_restarts_and_bad_messages_are_counted():
    with Publisher("tcp://127.0.0.1:*") as pub, Subscriber(pub.endpoint, None, latest_only=False) as sub:
        wait_joined(pub, sub)
        for seq in (0, 1, 2, 5, 6):  # 3 and 4 lost
            pub.send(vertex_frame(seq, stream=1))
        pub.send(vertex_frame(0, stream=2))  # the solver restarted
        pub.send_bytes(b"\x83 certainly not msgpack")
        pub.send_bytes((VECTOR_DIR / "unknown_major_version.bin").read_bytes())
        pub.send(vertex_frame(1, stream=2))
        pub.heartbeat("solver", "idle")  # repeats seq 1: no gap
        pub.last_data_header.seq = 4  # frames 2..4 "lost" just before going idle
        pub.heartbeat("solver", "idle")
        while sub.recv(timeout_ms=300) is not None:
            pass
        stats = sub.stats
        assert stats.received == 7
        assert stats.restarts == 1
        assert stats.sequence_gaps == 2 + 3 and stats.gap_events == 2
        assert stats.decode_errors == 1 and stats.version_mismatches == 1
        assert "hdr.ver" in stats.last_error
        assert not sub.stale and sub.tracker.last_heartbeat.state == "idle"


def test_staleness_follows_heartbeats():
    with Publisher("tcp://127.0.0.1:*") as pub, Subscriber(pub.endpoint, ["verts/f32"], stale_after_s=0.3) as sub:
        assert sub.stale  # never heard anything
        wait_joined(pub, sub)
        assert not sub.stale and sub.idle  # alive, but no data yet
        pub.send(vertex_frame(0))
        assert sub.recv(timeout_ms=2000) is not None
        assert not sub.stale and not sub.idle
        time.sleep(0.4)
        assert sub.stale


def test_slow_subscriber_never_blocks_publisher():
    big = vertex_frame(0, vertex_count=5000)  # 60 KB payload
    with (
        Publisher("tcp://127.0.0.1:*", sndhwm=16) as pub,
        Subscriber(pub.endpoint, ["verts/f32"], latest_only=False, rcvhwm=4) as slow,
        Subscriber(pub.endpoint, ["verts/f32"], latest_only=True) as fast,
    ):
        wait_joined(pub, slow)
        wait_joined(pub, fast)
        done = threading.Event()

        def blast():
            for seq in range(3000):
                big.header.seq = seq
                pub.send(big)
            done.set()

        sender = threading.Thread(target=blast, daemon=True)
        sender.start()
        # The slow subscriber never reads; 3000 x 60 KB is 180 MB, far beyond every queue, so a
        # blocking publisher would stall here forever.
        sender.join(timeout=30)
        assert done.is_set(), "publisher blocked on a subscriber that does not read"
        # The fast one may have lost some of the burst too (PUB drops past SNDHWM for anyone), but a
        # frame sent at a calm pace afterwards must reach it: nothing is wedged behind the slow one.
        big.header.seq = 3000
        latest = None
        deadline = time.monotonic() + 5
        while (latest is None or latest.header.seq != 3000) and time.monotonic() < deadline:
            pub.send(big)
            latest = fast.recv(timeout_ms=100) or latest
        assert latest is not None and latest.header.seq == 3000
        received = 0
        while slow.recv(timeout_ms=200) is not None:
            received += 1
        assert received < 3001 and slow.stats.sequence_gaps > 0  # the slow one lost frames, nobody waited


def test_conflating_subscriber_sees_only_the_newest():
    # inproc hands each message to the receiving socket's pipe before send() returns, so the whole burst has
    # landed when the loop ends and nothing depends on how fast the reader polls (over TCP it trickles in).
    context = zmq.Context()
    try:
        with (
            Publisher("inproc://conflate", context=context) as pub,
            Subscriber(pub.endpoint, ["verts/f32"], latest_only=True, context=context) as sub,
        ):
            wait_joined(pub, sub)
            pub.send(vertex_frame(0))
            assert sub.recv(timeout_ms=2000).header.seq == 0
            for seq in range(1, 100):
                pub.send(vertex_frame(seq))
            seqs = []
            while (message := sub.recv(timeout_ms=100)) is not None:
                seqs.append(message.header.seq)
            assert seqs == [99], seqs  # the socket's single slot keeps only the newest
            assert sub.recv(timeout_ms=100) is None  # nothing stale left behind
            assert sub.stats.sequence_gaps == 99 - len(seqs)  # conflated away locally, and counted
    finally:
        context.destroy(linger=0)


def test_push_pull_is_lossless_and_times_out_without_puller(tmp_path):
    with Pusher(f"ipc://{tmp_path}/frames.sock") as push, Puller(push.endpoint) as pull:

        def send_all():
            for seq in range(500):
                push.send(vertex_frame(seq))

        sender = threading.Thread(target=send_all, daemon=True)
        sender.start()
        got = [pull.recv(timeout_ms=5000) for _ in range(500)]
        sender.join(timeout=10)
        assert [m.header.seq for m in got] == list(range(500))
        assert pull.stats.sequence_gaps == 0
    with Pusher("tcp://127.0.0.1:*") as lonely, pytest.raises(SendTimeout, match="no puller"):
        lonely.send(vertex_frame(0), timeout_ms=100)


def _handler(server_box):
    def handle(request: Request):
        if request.kind == "stats":
            return StatsReply(server_box[0].header(), {"frames": 3, "fps": 59.9})
        if request.kind == "describe":
            raise RuntimeError("no model loaded")
        return None  # ping: the server answers Pong itself

    return handle


def test_control_round_trip_and_errors():
    box = []
    with ControlServer(_handler(box), "tcp://127.0.0.1:*") as server:
        box.append(server)
        server.start()
        with ControlClient(server.endpoint, timeout_ms=2000) as client:
            assert isinstance(client.ping(), Pong)
            assert client.stats().stats == {"frames": 3, "fps": 59.9}
            with pytest.raises(RemoteError, match="internal: describe failed: RuntimeError: no model loaded"):
                client.describe()
        assert server.counters.handler_errors == 1


def test_control_server_survives_garbage():
    box = []
    with ControlServer(_handler(box), "tcp://127.0.0.1:*") as server:
        box.append(server)
        server.start()
        raw = zmq.Context.instance().socket(zmq.REQ)
        raw.linger = 0
        raw.rcvtimeo = 2000
        raw.connect(server.endpoint)
        replies = []
        for junk in (
            [b"\xc1\xc1\xc1"],
            [b""],
            [b"a", b"b"],
            [encode(vertex_frame(0))],
            [(VECTOR_DIR / "unknown_topic.bin").read_bytes()],
            [(VECTOR_DIR / "unknown_major_version.bin").read_bytes()],
        ):
            raw.send_multipart(junk)
            replies.append(__import__("protocol").decode(raw.recv()))
        raw.close()
        assert all(isinstance(r, ErrorReply) for r in replies)
        assert [r.code for r in replies] == ["bad-request"] * 4 + ["unknown-request", "unsupported-version"]
        # Bytes that are not even ZMTP, straight into the TCP port.
        host, port = server.endpoint.removeprefix("tcp://").rsplit(":", 1)
        with pysocket.create_connection((host, int(port)), timeout=2) as tcp:
            tcp.sendall(bytes(range(256)) * 8)
        with ControlClient(server.endpoint, timeout_ms=2000) as client:
            assert isinstance(client.ping(), Pong)
        assert server.counters.bad_requests == 6


def test_control_client_reconnects_after_timeout():
    probe = zmq.Context.instance().socket(zmq.REP)
    port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(0)
    endpoint = f"tcp://127.0.0.1:{port}"
    with ControlClient(endpoint, timeout_ms=100, retries=1) as client:
        with pytest.raises(ControlTimeout, match="no reply to req.ping"):
            client.ping()
        assert client.reconnects == 2
        box = []
        with ControlServer(_handler(box), endpoint) as server:
            box.append(server)
            server.start()
            client.timeout_ms = 2000
            assert isinstance(client.ping(), Pong)  # a stuck REQ socket would raise EFSM here


def test_publisher_owns_its_bytes_so_callers_may_reuse_arrays():
    """encode() copies into a fresh bytes object: overwriting the source array right after send() is safe."""
    vertices = np.zeros((30000, 3), "<f4")  # 360 KB payload: above pyzmq's copy threshold, sent zero-copy
    with (
        Publisher("tcp://127.0.0.1:*", sndhwm=1000) as pub,
        Subscriber(pub.endpoint, ["verts/f32"], latest_only=False, rcvhwm=2) as sub,
    ):
        wait_joined(pub, sub)
        message = VertexFrame(vertex_frame(0).header, "f32", vertices, 0, 0, "m", "0" * 16, 0, 0)
        for seq in range(60):
            vertices[...] = seq
            message.header.seq = seq
            pub.send(message)
        vertices[...] = -1.0  # the messages are still queued (the reader has not read yet)
        got = [sub.recv(timeout_ms=3000) for _ in range(60)]
        assert all(m is not None and np.all(m.data == m.header.seq) for m in got)


def test_latest_only_with_two_topics_gets_both():
    """The workaround for CONFLATE's lost subscriptions (test_pitfalls): one conflating socket per topic."""
    with (
        Publisher("tcp://127.0.0.1:*") as pub,
        Subscriber(pub.endpoint, ["verts/f32", "verts/pca"], latest_only=True) as sub,
    ):
        wait_joined(pub, sub)
        seen = set()
        deadline = time.monotonic() + 5
        while seen != {"f32", "pca"} and time.monotonic() < deadline:
            pub.send(vertex_frame(0, "f32"))
            pub.send(vertex_frame(0, "pca"))
            message = sub.recv(timeout_ms=50)
            if message is not None:
                seen.add(message.encoding)
        assert seen == {"f32", "pca"}


def test_binding_subscriber_collects_from_connecting_publishers(tmp_path):
    with Subscriber(f"ipc://{tmp_path}/collect.sock", ["verts/f32"], latest_only=False, bind=True) as sub:
        with Publisher(sub.endpoint, bind=False) as a, Publisher(sub.endpoint, bind=False) as b:
            wait_joined(a, sub)
            wait_joined(b, sub)
            a.send(vertex_frame(0, stream=1))
            b.send(vertex_frame(0, stream=2))
            got = {sub.recv(timeout_ms=2000).header.stream for _ in range(2)}
            assert got == {1, 2}
    with pytest.raises(ValueError, match="exactly one data topic"):
        Subscriber("tcp://127.0.0.1:*", ["verts/f32", "verts/pca"], latest_only=True, bind=True)


def test_control_server_survives_bad_replies_and_oversized_requests():
    with ControlServer(lambda request: {"not": "a message"}, "tcp://127.0.0.1:*") as server:
        server.start()
        with ControlClient(server.endpoint, timeout_ms=2000) as client:
            with pytest.raises(RemoteError, match="internal: reply not encodable"):
                client.stats()
        raw = zmq.Context.instance().socket(zmq.REQ)
        raw.linger = 0
        raw.connect(server.endpoint)
        raw.send(bytes(2_000_000))  # over MAX_REQUEST_BYTES: libzmq drops this peer unread
        assert not raw.poll(300)
        raw.close(0)
        with ControlClient(server.endpoint, timeout_ms=2000) as client:
            with pytest.raises(RemoteError):
                client.ping()
        assert server.counters.requests == 2 and server.counters.handler_errors == 2


def test_publisher_restart_on_the_same_endpoint_is_seen(tmp_path):
    endpoint = f"ipc://{tmp_path}/verts.sock"
    with Subscriber(endpoint, ["verts/f32"], latest_only=False) as sub:
        with Publisher(endpoint) as first:
            wait_joined(first, sub)
            first.send(vertex_frame(0, stream=first.stream))
            first.send(vertex_frame(1, stream=first.stream))
            assert [sub.recv(timeout_ms=2000).header.seq for _ in range(2)] == [0, 1]
        with Publisher(endpoint) as second:  # the node came back: new stream id, seq from 0
            wait_joined(second, sub)  # ZeroMQ reconnected by itself
            second.send(vertex_frame(0, stream=second.stream))
            assert sub.recv(timeout_ms=2000).header.stream == second.stream
        assert sub.stats.restarts == 1 and sub.stats.regressions == 0 and sub.stats.sequence_gaps == 0


def test_full_size_describe_over_control():
    """V = 5000, K = 160: a 9.8 MB describe arrives in 1 MiB parts and equals what the handler built."""
    v, k = 5000, 160
    rng = np.random.default_rng(0)
    triangles = rng.integers(0, v, (9900, 3)).astype(np.uint32)
    arrays = (rng.standard_normal((v, 3)), rng.standard_normal((k, 3 * v)), np.zeros(3 * v))
    rest, basis, mean = (a.astype(np.float32) for a in arrays)

    def handle(request):
        if request.kind != "describe":
            return None
        return DescribeReply(
            server.header(), "m", topology_hash(v, triangles), "cm", triangles, rest, basis, mean,
            np.ones(v, np.uint8), (0, 0, 8, 8), (8, 8), (240, 320),
        )  # fmt: skip

    with ControlServer(handle, "tcp://127.0.0.1:*") as server:
        server.start()
        with ControlClient(server.endpoint, timeout_ms=5000) as client:
            got = client.describe()
    assert got.basis.tobytes() == basis.tobytes() and got.rest.tobytes() == rest.tobytes()
    assert np.array_equal(got.triangles, triangles) and np.array_equal(got.mean, mean)
    assert server.counters.parts_served == 10 + 1 + 1 + 1  # basis 9.6 MB in 1 MiB chunks, then one each


@pytest.mark.parametrize(("asked", "queue"), [(None, 4096), (0, 0), (7, 7)])
def test_receive_queue_follows_zeromq_meaning(asked, queue):
    """0 means unbounded in ZeroMQ, and the solver's lossless mode relies on it."""
    with Subscriber("tcp://127.0.0.1:*", ["verts/f32"], latest_only=False, rcvhwm=asked, bind=True) as sub:
        assert sub._sock.rcvhwm == queue
