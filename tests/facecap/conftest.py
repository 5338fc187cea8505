"""Fixtures for the launcher and demo tests: a tiny synthetic actor and a real model.onnx for it."""

import socket
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def tiny_actor(tmp_path_factory) -> Path:
    from trainer.synth.actor import synthesize_actor

    out = tmp_path_factory.mktemp("facecap") / "actor"
    synthesize_actor(out, minutes=0.05, seed=1, source_size=(300, 400), progress=False)
    return out


def free_port_block(count: int) -> int:
    """A base port whose next `count` ports were free a moment ago (loopback only)."""
    for _ in range(50):
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            base = probe.getsockname()[1]
        if base + count >= 65535:
            continue
        try:
            held = []
            for port in range(base, base + count):
                s = socket.socket()
                held.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
    raise RuntimeError("no free block of loopback ports")
