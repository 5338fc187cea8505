"""Socket helpers for the solver tests: a fake capture sender and vertex/control clients on real ZeroMQ sockets."""

import time

import cv2
import numpy as np
import zmq

from protocol import Frame, Header, Request, Timecode, decode, encode
from protocol.messages import topic_prefix

SOURCE_STREAM = 0x5EED_0000_0000_0001


def make_frame(seq: int, image: np.ndarray, stream: int = SOURCE_STREAM) -> Frame:
    header = Header(stream, seq, time.monotonic_ns(), time.time_ns(), Timecode.from_frame_count(1000 + seq))
    return Frame(header, image, (0, 0, 320, 240), (320, 240), take="t1")


def random_images(count: int, hw, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (count, *hw), dtype=np.uint8)


def bound_socket(context: zmq.Context, kind: int, endpoint: str = "tcp://127.0.0.1:*") -> tuple[zmq.Socket, str]:
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind(endpoint)
    return sock, sock.getsockopt_string(zmq.LAST_ENDPOINT)


def subscriber(context: zmq.Context, endpoint: str, topics) -> zmq.Socket:
    sock = context.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVHWM, 0)
    for topic in topics:
        sock.setsockopt(zmq.SUBSCRIBE, topic_prefix(topic))
    sock.connect(endpoint)
    return sock


def receive(sock: zmq.Socket, timeout_s: float = 5.0):
    """Next decoded message, or None after timeout_s."""
    if sock.poll(int(timeout_s * 1000)):
        return decode(sock.recv())
    return None


def request(context: zmq.Context, endpoint: str, kind_or_bytes, timeout_s: float = 5.0):
    sock = context.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    try:
        payload = (
            kind_or_bytes
            if isinstance(kind_or_bytes, bytes)
            else encode(Request(Header(7, 1, time.monotonic_ns()), kind_or_bytes))
        )
        sock.send(payload)
        if not sock.poll(int(timeout_s * 1000)):
            raise TimeoutError(f"no control reply from {endpoint} within {timeout_s} s")
        return decode(sock.recv())
    finally:
        sock.close()


def face_like_frames(count: int, size_wh, seed: int = 0) -> np.ndarray:
    """(count, h, w, 3) BGR frames: a lit ellipse 'face' whose mouth opens and eyes move over time."""
    w, h = size_wh
    rng = np.random.default_rng(seed)
    frames = np.empty((count, h, w, 3), np.uint8)
    background = rng.integers(20, 60, (h, w, 3), dtype=np.uint8)
    for t in range(count):
        image = background.copy()
        cv2.ellipse(image, (w // 2, h // 2), (w // 4, h // 3), 0, 0, 360, (150, 170, 200), -1)
        open_px = int(4 + 10 * (0.5 + 0.5 * np.sin(t / 5)))
        cv2.ellipse(image, (w // 2, int(h * 0.68)), (w // 10, open_px), 0, 0, 360, (40, 30, 90), -1)
        gaze = int(3 * np.sin(t / 7))
        for side in (-1, 1):
            cv2.circle(image, (w // 2 + side * w // 9 + gaze, int(h * 0.42)), 5, (20, 20, 20), -1)
        frames[t] = image
    return frames
