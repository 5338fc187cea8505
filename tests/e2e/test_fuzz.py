"""Random and mutated bytes at every socket of the real nodes: the solver's frame socket (PULL and SUB), its
control REP, its vertex PUB (junk subscriptions from an XSUB), the capture node's PUB/PUSH sockets, and
raw non-ZeroMQ TCP at every port. No node may crash, and what reaches the solver's code is counted: on the
lossless PULL socket every message sent is accounted for, exactly, in the solver's stats.
"""

import socket
import time

import numpy as np
import zmq

from formats.take import TakeReader
from protocol import ErrorReply, Header, Request, decode, encode
from protocol.sockets import Subscriber
from tests.e2e.chain import (
    listening_addresses,
    solver_stats,
    start,
    start_solver,
    stop,
    wait_exit,
)
from tests.ports import free_port, tcp
from tests.solver.helpers import make_frame, random_images
from tests.waiting import wait_until

INPUT_HW = (60, 80)


def mutations(valid: list[bytes], count: int, rng: np.random.Generator) -> list[bytes]:
    """Random bytes, and valid messages with flipped bytes, cut short, grown, or spliced together."""
    out = []
    for i in range(count):
        base = bytearray(valid[i % len(valid)])
        kind = i % 6
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 2000))))
            continue
        if kind == 1:
            for at in rng.integers(0, len(base), int(rng.integers(1, 8))):
                base[at] ^= int(rng.integers(1, 256))
        elif kind == 2:
            base = base[: int(rng.integers(0, len(base)))]
        elif kind == 3:
            at = int(rng.integers(0, len(base)))
            base[at:at] = rng.bytes(int(rng.integers(1, 64)))
        elif kind == 4:
            other = valid[(i + 1) % len(valid)]
            base = base[: len(base) // 2] + other[len(other) // 2 :]
        else:
            base[: min(40, len(base))] = rng.bytes(min(40, len(base)))  # the map header and topic mangled
        out.append(bytes(base))
    return out


def raw_tcp_junk(port: int, rng: np.random.Generator, connections: int = 5) -> None:
    """Not ZeroMQ at all: random bytes, and a ZMTP greeting with a mechanism that does not exist."""
    greeting = b"\xff" + b"\x00" * 8 + b"\x7f" + b"\x03\x00" + b"BOGUS".ljust(20, b"\x00") + b"\x00" * 32
    for i in range(connections):
        with socket.create_connection(("127.0.0.1", port), timeout=2) as conn:
            try:
                conn.sendall(greeting if i == 0 else rng.bytes(int(rng.integers(1, 4096))))
                time.sleep(0.02)
            except OSError:
                pass  # libzmq may hang up on us first: that is the point


def junk_subscriptions(context: zmq.Context, endpoint: str, rng: np.random.Generator) -> None:
    """An XSUB sends subscription messages of its own making: odd prefixes, unsubscribes never subscribed,
    and frames that are not subscription messages at all."""
    xsub = context.socket(zmq.XSUB)
    xsub.linger = 0
    xsub.connect(endpoint)
    try:
        time.sleep(0.2)
        for i in range(200):
            first = [b"\x01", b"\x00", b"\x02", b""][i % 4]
            xsub.send(first + rng.bytes(int(rng.integers(0, 300))))
        time.sleep(0.2)
    finally:
        xsub.close(0)


def accounted(stats: dict) -> int:
    return (
        stats["frames_received"]
        + stats["drops_bad_message"]
        + stats["drops_bad_version"]
        + stats["drops_wrong_size"]
        + stats["drops_wrong_topic"]
        + stats["source_heartbeats"]
    )


def test_garbage_at_every_solver_socket_is_counted_and_never_crashes_it(model_path, logs, tmp_path):
    rng = np.random.default_rng(0)
    context = zmq.Context.instance()
    push = context.socket(zmq.PUSH)
    push.linger = 0
    frames_port = push.bind_to_random_port("tcp://127.0.0.1")
    images = random_images(8, INPUT_HW)
    valid = [encode(make_frame(i, images[i])) for i in range(8)]
    wrong = [
        encode(make_frame(100, random_images(1, (30, 40))[0])),  # a picture of the wrong size
        encode(Request(Header(1, 1, 0), "ping")),
    ]  # not a frame at all
    junk = mutations(valid, 600, rng) + wrong
    solver = None
    try:
        solver, publish, control = start_solver(
            "solver", logs, model_path, tcp(frames_port), lossless=True, connect_pattern="pull"
        )
        viewer = Subscriber(publish, topics=["verts/f32"], latest_only=False)
        for data in junk:
            push.send(data)
        stats = wait_until(
            lambda: (s := solver_stats(control)) and accounted(s) >= len(junk) and s,
            30,
            what="the solver to account for every message",
        )
        assert accounted(stats) == len(junk)
        assert stats["drops_bad_message"] > 300 and stats["drops_wrong_size"] >= 1 and stats["drops_wrong_topic"] >= 1
        solved_before = stats["frames_solved"]

        control_counts = fuzz_control(context, control, rng)
        stats_after_control = solver_stats(control)
        junk_subscriptions(context, publish, rng)
        for address in listening_addresses(solver.process.pid):
            raw_tcp_junk(address[1], rng)
        # Still solving, still publishing to a well-behaved client, still answering.
        time.sleep(0.3)
        for i in range(len(valid)):
            push.send(encode(make_frame(1000 + i, images[i])))
        wait_until(
            lambda: solver_stats(control)["frames_solved"] >= solved_before + len(valid),
            20,
            what="the solver to solve valid frames after the garbage",
        )
        got = wait_until(lambda: viewer.recv(timeout_ms=200), 10, what="a vertex frame after the garbage")
        assert got.source_seq >= 1000 or got.source_seq < 8
        final = solver_stats(control)
        assert solver.running
    finally:
        push.close(0)
        stop(solver)
    assert final["control_errors"] - stats["control_errors"] >= control_counts["errors"]
    assert stats_after_control["control_requests"] - stats["control_requests"] == control_counts["sent"] + 1
    print(
        f"\nfuzz solver: {len(junk)} messages on the PULL socket -> {stats['frames_received']} frames "
        f"(mutations that stayed valid), {stats['drops_bad_message']} bad, {stats['drops_wrong_size']} wrong size, "
        f"{stats['drops_wrong_topic']} wrong topic; control: {control_counts}; solver solved "
        f"{final['frames_solved']} and kept running"
    )


def fuzz_control(context: zmq.Context, control: str, rng: np.random.Generator) -> dict:
    """Send junk, mutated requests, wrong message kinds and multipart messages to the REP socket; every one
    must get exactly one reply, an ErrorReply unless the mutation left a valid request."""
    valid = [encode(Request(Header(9, i, 0), kind)) for i, kind in enumerate(("describe", "stats", "ping"))]
    sent = errors = 0
    req = context.socket(zmq.REQ)
    req.linger = 0
    req.connect(control)
    try:
        payloads = mutations(valid, 150, rng) + [encode(make_frame(0, random_images(1, INPUT_HW)[0])), b""]
        for data in payloads + [[b"a", b"b", b"c"]]:
            if isinstance(data, list):
                req.send_multipart(data)
            else:
                req.send(data)
            sent += 1
            assert req.poll(5000), f"the control socket did not answer message {sent}"
            reply = decode(req.recv())
            errors += isinstance(reply, ErrorReply)
    finally:
        req.close(0)
    assert errors > 100
    return {"sent": sent, "errors": errors}


def test_garbage_through_a_live_frame_stream_and_at_the_capture_node(long_video, model_path, logs, tmp_path):
    """A real capture node feeding a solver while junk subscriptions and raw TCP hit every capture socket
    (frame PUB, preview PUB, lossless PUSH): the take stays complete and the stream stays clean."""
    rng = np.random.default_rng(1)
    context = zmq.Context.instance()
    frames_port, preview_port, lossless_port = free_port(), free_port(), free_port()
    solver = capture = None
    try:
        solver, publish, control = start_solver("solver", logs, model_path, tcp(frames_port))
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": str(long_video),
                "model": str(model_path),
                "fps": 60,
                "frames": 240,
                "publish": tcp(frames_port),
                "preview": tcp(preview_port),
                "lossless": tcp(lossless_port),
                "take": str(tmp_path / "take"),
                "drain_s": 0,
                "no_progress": True,
            },
            logs,
        )
        wait_until(lambda: solver_stats(control)["frames_solved"] >= 10, 30, what="live frames solved")
        for port in (frames_port, preview_port, lossless_port):
            junk_subscriptions(context, tcp(port), rng)
            raw_tcp_junk(port, rng)
        assert wait_exit(capture, 60) == 0, capture.log_tail(20)
        live = solver_stats(control)
    finally:
        stop(capture, solver)
    reader = TakeReader(tmp_path / "take")
    assert reader.state == "closed" and reader.frame_count == 240
    assert [f.header.seq for f in reader] == list(range(240))
    assert live["frames_solved"] > 100 and live["drops_bad_message"] == 0


def test_mutated_frames_on_the_solvers_subscriber_socket(model_path, logs):
    rng = np.random.default_rng(2)
    context = zmq.Context.instance()
    pub = context.socket(zmq.PUB)
    pub.linger = 0
    frames_port = pub.bind_to_random_port("tcp://127.0.0.1")
    images = random_images(8, INPUT_HW)
    valid = [encode(make_frame(i, images[i])) for i in range(8)]
    solver = None
    try:
        solver, publish, control = start_solver("solver", logs, model_path, tcp(frames_port))
        wait_until(
            lambda: (pub.send(valid[0]), solver_stats(control)["frames_received"] > 0)[1],
            20,
            what="the solver's subscription",
        )
        # PUB frames only reach the topic the solver subscribed to ("frame"): mutate past the topic too.
        junk = mutations(valid, 300, rng)
        for data in junk:
            pub.send(data)
            time.sleep(0.002)  # the latest-only receiver keeps a short queue: do not measure its drops here
        time.sleep(1.0)
        stats = solver_stats(control)
        for i in range(4):
            pub.send(encode(make_frame(2000 + i, images[i], stream=7)))
            time.sleep(0.05)
        after = wait_until(
            lambda: (s := solver_stats(control))["frames_solved"] > stats["frames_solved"] and s,
            10,
            what="valid frames solved after the garbage",
        )
        assert solver.running
    finally:
        pub.close(0)
        stop(solver)
    assert stats["drops_bad_message"] > 50
    print(
        f"\nfuzz SUB: {len(junk)} mutated messages -> {stats['drops_bad_message']} counted bad, "
        f"{stats['frames_received']} still valid frames; solved {after['frames_solved']} and kept running"
    )
