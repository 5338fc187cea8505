"""Ports for the few tests that must name an endpoint before anything binds it.

Everything that can binds port 0 (`tcp://127.0.0.1:*`) and reads the endpoint back (a node's `ready` line,
a socket's LAST_ENDPOINT). A few layouts cannot: the capture node binds the frames socket that a solver
started earlier connects to, a node restarted mid-test must come back on the same port, a launcher's
`--base-port` lays out a block. Those take a port from here: one free now and outside the kernel's
ephemeral range (net.ipv4.ip_local_port_range), so no outgoing connection on this machine, and no port-0
bind of a parallel test, can take it before the node binds it. Parallel suites pick at random in
that range, so two of them collide only by a rare chance, and never with a port-0 bind.
"""

import random
import socket
from pathlib import Path

LOOPBACK = "127.0.0.1"
LOWEST = 10_000  # below: well-known and registered services


def _ephemeral_range() -> tuple[int, int]:
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        low, high = 32768, 60999  # Linux's default
    return low, high


def _candidates(count: int):
    low, high = _ephemeral_range()
    if low - LOWEST > count:
        yield from (random.randrange(LOWEST, low - count) for _ in range(200))
    if 65535 - high > count + LOWEST:  # a machine whose ephemeral range starts low
        yield from (random.randrange(high + 1, 65535 - count) for _ in range(200))


def _free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def port_block(count: int = 1) -> int:
    """The first of `count` consecutive loopback ports, all free now and outside the ephemeral range."""
    for base in _candidates(count):
        if all(_free(port) for port in range(base, base + count)):
            return base
    raise RuntimeError(f"no block of {count} free loopback ports outside the ephemeral range {_ephemeral_range()}")


def free_port() -> int:
    """One loopback port for a node that must bind a known endpoint later (see the module docstring)."""
    return port_block(1)


def tcp(port: int) -> str:
    return f"tcp://{LOOPBACK}:{port}"
