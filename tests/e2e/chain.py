"""Running the real chain from a test: the nodes' console scripts as child processes on loopback ports.

Processes are started through facecap.processes (the launcher's own Node: argv from a dict of flags, a
log file per node, SIGINT then kill on stop), so the tests start nodes exactly as `facecap run` does.
Everything here waits with a deadline; nothing may block a test forever or leave a child behind.
"""

import re
import subprocess
import time
from pathlib import Path

from facecap.processes import Node, NodeNotReady, node_argv
from protocol.sockets import ControlClient, ControlTimeout


def start(name: str, command: str, options: dict, log_dir: Path) -> Node:
    """Start `command` (e.g. "solver-node online") with `options` as flags; its output goes to log_dir/name.log."""
    return Node(name, node_argv(command, options), Path(log_dir) / f"{name}.log").start()


def log_text(node: Node) -> str:
    try:
        return node.log_path.read_text(errors="replace")
    except OSError:
        return ""


def wait_for_log(node: Node, pattern: str, timeout_s: float = 30.0) -> re.Match:
    """The first match of `pattern` in the node's log; fails with the log's tail if the node dies or time runs out."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = re.search(pattern, log_text(node))
        if found:
            return found
        if not node.running:
            raise AssertionError(
                f"{node.name} exited ({node.process.returncode}) before printing {pattern!r}:\n{node.log_tail(40)}"
            )
        if time.monotonic() > deadline:
            raise AssertionError(f"{node.name}: no {pattern!r} within {timeout_s} s:\n{node.log_tail(40)}")
        time.sleep(0.05)


def wait_exit(node: Node, timeout_s: float) -> int:
    try:
        return node.wait(timeout_s)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{node.name} still running after {timeout_s} s:\n{node.log_tail(40)}") from None


def solver_options(model: Path, frames: str, publish: str, control: str, **extra) -> dict:
    """solver-node online flags for tests: CPU, fp32, two threads at most (the test machine is shared)."""
    return {
        "model": str(model),
        "connect": frames,
        "publish": publish,
        "control": control,
        "provider": "cpu",
        "precision": "fp32",
        "threads": 1,
        "no_spin": True,
        "heartbeat_s": 0.2,
        **extra,
    }


def start_solver(
    name: str,
    log_dir: Path,
    model: Path,
    frames: str,
    publish: str = "tcp://127.0.0.1:*",
    control: str = "tcp://127.0.0.1:*",
    timeout_s: float = 60.0,
    **extra,
) -> tuple[Node, str, str]:
    """Start `solver-node online` and wait until it is serving; returns (node, publish endpoint, control endpoint)."""
    node = start(name, "solver-node online", solver_options(model, frames, publish, control, **extra), log_dir)
    try:
        ready = node.wait_ready(timeout_s)
    except NodeNotReady as error:
        raise AssertionError(str(error)) from None
    return node, ready["publish"], ready["control"]


def solver_stats(control: str, timeout_ms: int = 2000, curve=None) -> dict:
    with ControlClient(control, timeout_ms=timeout_ms, retries=1, curve=curve) as client:
        return client.stats().stats


def try_solver_stats(control: str) -> dict | None:
    try:
        return solver_stats(control, timeout_ms=500)
    except ControlTimeout:
        return None


def established_to(pid: int, port: int) -> bool:
    """Whether process `pid` holds an established TCP connection to loopback `port` (read off `ss -tnp`)."""
    out = subprocess.run(
        ["ss", "-Htnp", "state", "established", "dport", f"= :{port}"], capture_output=True, text=True, timeout=10
    ).stdout
    return f"pid={pid}," in out


def listening_addresses(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket process `pid` listens on (`ss -ltnp`)."""
    out = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True, timeout=10).stdout
    found = []
    for line in out.splitlines():
        if f"pid={pid}," not in line:
            continue
        local = line.split()[3]  # State Recv-Q Send-Q Local:Port Peer:Port Process
        address, _, port = local.rpartition(":")
        found.append((address.strip("[]"), int(port)))
    return found


def stop(*nodes: Node) -> None:
    """SIGINT each running node (then kill after 10 s), in the order given."""
    for node in nodes:
        if node is not None:
            node.stop(timeout_s=10.0)
