"""The ZeroMQ pitfalls PROTOCOL.md and protocol/sockets.py design around, measured with raw pyzmq.

If one of these starts failing after a pyzmq/libzmq upgrade, the library changed; revisit the
workaround named in each test before deleting it.
"""

import time

import numpy as np
import zmq

from protocol.messages import topic_prefix


def _pub_sub(rcvhwm=1000, sndhwm=1000):
    ctx = zmq.Context.instance()
    pub, sub = ctx.socket(zmq.PUB), ctx.socket(zmq.SUB)
    for sock in (pub, sub):
        sock.linger = 0
    pub.sndhwm = sndhwm
    sub.rcvhwm = rcvhwm
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(f"tcp://127.0.0.1:{port}")
    deadline = time.monotonic() + 5
    while not sub.poll(20):  # wait for the subscription to reach the publisher
        assert time.monotonic() < deadline
        pub.send(b"join")
    while sub.poll(50):
        sub.recv()
    return pub, sub


def _send_reusing_one_buffer(nbytes: int, frames: int) -> int:
    """Send `frames` zero-copy messages from ONE numpy buffer refilled each time; count corrupted ones."""
    pub, sub = _pub_sub(rcvhwm=2)
    try:
        buffer = np.zeros(nbytes, np.uint8)
        for index in range(frames):
            buffer[:] = index
            pub.send(buffer, copy=False)
        buffer[:] = 255  # everything still queued inside ZeroMQ now points at this
        corrupted = 0
        for index in range(frames):
            assert sub.poll(5000), f"frame {index} never arrived"
            got = np.frombuffer(sub.recv(), np.uint8)
            corrupted += int(not np.all(got == index))
        return corrupted
    finally:
        pub.close(0)
        sub.close(0)


def test_copy_false_below_threshold_still_copies():
    # 60,000 B is an f32 V=5000 payload: under pyzmq's 64 KiB copy_threshold, so copy=False copies.
    assert zmq.COPY_THRESHOLD == 65536
    assert _send_reusing_one_buffer(60_000, 40) == 0


def test_reusing_a_buffer_still_queued_under_zero_copy_corrupts_frames():
    # 1 MB frames really are zero-copy; with the reader not yet reading, 40 MB stays queued in
    # ZeroMQ pointing at the one buffer, so later frames arrive with whatever it holds now.
    assert _send_reusing_one_buffer(1_000_000, 40) > 0


def test_conflate_with_two_subscriptions_loses_one():
    # Why protocol.sockets.Subscriber opens one conflating socket per topic: libzmq 4.3.5 conflates
    # the SUB's outgoing subscription commands too, and one of two subscriptions never takes effect.
    ctx = zmq.Context.instance()
    pub, sub = ctx.socket(zmq.PUB), ctx.socket(zmq.SUB)
    for sock in (pub, sub):
        sock.linger = 0
    try:
        port = pub.bind_to_random_port("tcp://127.0.0.1")
        sub.setsockopt(zmq.CONFLATE, 1)
        topics = ("verts/f32", "heartbeat")
        for topic in topics:
            sub.setsockopt(zmq.SUBSCRIBE, topic_prefix(topic))
        sub.connect(f"tcp://127.0.0.1:{port}")
        heard = set()
        for _ in range(40):
            for topic in topics:
                pub.send(topic_prefix(topic) + b"...")
                if sub.poll(10):
                    heard.add(sub.recv())
        assert len(heard) == 1, heard
    finally:
        pub.close(0)
        sub.close(0)
