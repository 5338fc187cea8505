"""Access control with real processes: CURVE keys from `facecap keys`, every node with its CURVE flags; an
allowed client receives, a client with another key or none receives nothing. Defaults bind to loopback
only (checked in a private network namespace, so the default ports are free and nobody else's). The
control socket has no request that writes a file or runs anything.
"""

import hashlib
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from protocol import DescribeReply, ErrorReply, Header, Pong, Request, StatsReply, decode, encode
from protocol.curve import CurveClient
from protocol.sockets import ControlClient, ControlTimeout, Subscriber
from tests.e2e.chain import (
    log_text,
    start,
    start_solver,
    stop,
    wait_exit,
)
from tests.ports import free_port, tcp
from tests.waiting import wait_until

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("keys")
    made = subprocess.run(
        [str(Path(sys.executable).with_name("facecap")), "keys", str(directory)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    for role in ("capture", "solver", "viewer", "recorder", "engine"):
        assert (directory / f"{role}.key").is_file()
        assert (directory / f"{role}.key_secret").stat().st_mode & 0o077 == 0  # secrets: owner only
    allowed = directory / "solver-clients"
    allowed.mkdir()
    for role in ("viewer", "recorder"):  # the engine's key is made but not allowed in
        shutil.copy(directory / f"{role}.key", allowed)
    allowed = directory / "capture-clients"  # the solver (frames) and the operator's viewer (preview)
    allowed.mkdir()
    for role in ("solver", "viewer"):
        shutil.copy(directory / f"{role}.key", allowed)
    return directory


def received_anything(subscriber: Subscriber, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        if subscriber.recv(timeout_ms=100) is not None:
            return True
    return subscriber.stats.heartbeats > 0


def test_only_allowed_keys_receive(long_video, model_path, keys, logs, tmp_path):
    frames_port, preview_port = free_port(), free_port()
    capture_key = keys / "capture.key"
    solver = capture = recorder = viewer = None
    try:
        solver, publish, control = start_solver(
            "solver",
            logs,
            model_path,
            tcp(frames_port),
            curve_secret=str(keys / "solver.key_secret"),
            curve_clients=str(keys / "solver-clients"),
            curve_server_key=str(capture_key),
        )
        capture = start(
            "capture",
            "capture-node run",
            {
                "source": str(long_video),
                "model": str(model_path),
                "publish": tcp(frames_port),
                "preview": tcp(preview_port),
                "preview_hz": 20,
                "no_progress": True,
                "curve_secret": str(keys / "capture.key_secret"),
                "curve_clients": str(keys / "capture-clients"),
            },
            logs,
        )
        recorder = start(
            "recorder",
            "facecap record",
            {
                "connect": publish,
                "control": control,
                "out": str(tmp_path / "rec"),
                "frames": 20,
                "curve_secret": str(keys / "recorder.key_secret"),
                "curve_server_key": str(keys / "solver.key"),
            },
            logs,
        )
        viewer = start(
            "viewer",
            "viewer",
            {
                "connect": publish,
                "control": control,
                "preview": tcp(preview_port),
                "screenshot": str(tmp_path / "v.png"),
                "frames": 30,
                "timeout_s": 40,
                "size": "160x120",
                "msaa": "0",
                "curve_secret": str(keys / "viewer.key_secret"),
                "curve_server_key": str(keys / "solver.key"),
                "curve_preview_key": str(capture_key),
            },
            logs,
        )

        engine = CurveClient.from_files(keys / "engine.key_secret", keys / "solver.key")
        strangers = {
            "engine key (not allowed) on the vertex stream": Subscriber(
                publish, ["verts/f32"], latest_only=False, curve=engine
            ),
            "no key on the vertex stream": Subscriber(publish, ["verts/f32"], latest_only=False),
            "no key on the capture's frames": Subscriber(tcp(frames_port), ["frame"], latest_only=False),
            "no key on the capture's preview": Subscriber(tcp(preview_port), ["preview"], latest_only=False),
            "engine key on the capture's frames": Subscriber(
                tcp(frames_port),
                ["frame"],
                latest_only=False,
                curve=CurveClient.from_files(keys / "engine.key_secret", capture_key),
            ),
        }
        try:
            assert wait_exit(recorder, 60) == 0, recorder.log_tail(20)
            assert wait_exit(viewer, 60) == 0, viewer.log_tail(20)
            leaks = {name: received_anything(sub, 1.0) for name, sub in strangers.items()}
            assert capture.running, "the stream ended before the strangers were checked: nothing to leak"
        finally:
            for sub in strangers.values():
                sub.close()
        with ControlClient(control, timeout_ms=500, retries=0, curve=engine) as stranger:
            with pytest.raises(ControlTimeout):
                stranger.stats()
        with ControlClient(control, timeout_ms=500, retries=0) as stranger:
            with pytest.raises(ControlTimeout):
                stranger.ping()
        allowed = CurveClient.from_files(keys / "viewer.key_secret", keys / "solver.key")
        with ControlClient(control, timeout_ms=2000, curve=allowed) as client:
            stats = client.stats().stats
    finally:
        stop(capture, recorder, viewer, solver)
    assert not any(leaks.values()), leaks
    index = json.loads((tmp_path / "rec" / "frames.json").read_text())
    assert index["frames"] == 20 and index["decode_errors"] == 0
    shown = re.search(r"(\d+) frames shown, status \w+, counts StreamCounts\((.*)\)", log_text(viewer))
    assert shown and int(shown.group(1)) == 30, viewer.log_tail(20)
    assert int(dict(kv.split("=") for kv in shown.group(2).split(", "))["previews"]) > 0  # the capture's pictures
    assert stats["frames_solved"] >= 20 and stats["drops_bad_message"] == 0
    print(
        f"\ncurve: recorder got {index['frames']} frames, viewer {shown.group(2)}; strangers got {leaks}; "
        f"solver solved {stats['frames_solved']}"
    )


# --- defaults bind to loopback ------------------------------------------------------------------------

PROBE = """
import json, subprocess, sys, time
from pathlib import Path
from tests.e2e.chain import listening_addresses, start, stop, wait_for_log, established_to
from tests.waiting import wait_until
subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
model, video, logs, out = sys.argv[1:5]
solver = start("solver", "solver-node online", {"model": model, "provider": "cpu", "threads": 1, "no_spin": True}, logs)
capture = start("capture", "capture-node run", {"source": video, "model": model, "no_progress": True,
                                                "lossless": "tcp://127.0.0.1:5552"}, logs)
recorder = start("recorder", "facecap record", {"out": out}, logs)
try:
    wait_for_log(solver, " ready ", 60)
    wait_until(lambda: established_to(recorder.process.pid, 5560), 30, what="recorder connected")
    wait_until(lambda: len(listening_addresses(capture.process.pid)) >= 3, 30, what="capture sockets")
    print(json.dumps({n.name: listening_addresses(n.process.pid) for n in (solver, capture, recorder)}))
finally:
    stop(capture, recorder, solver)
"""


def test_defaults_bind_to_loopback_only(long_video, model_path, tmp_path):
    probe = subprocess.run(
        [
            "unshare",
            "--net",
            sys.executable,
            "-c",
            PROBE,
            str(model_path),
            str(long_video),
            str(tmp_path / "logs"),
            str(tmp_path / "rec"),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=REPO,
    )
    if probe.returncode != 0 and "unshare" in probe.stderr and "Operation not permitted" in probe.stderr:
        pytest.skip("no private network namespace here (unshare --net needs root)")
    assert probe.returncode == 0, probe.stderr[-3000:]
    bound = json.loads(probe.stdout.strip().splitlines()[-1])
    print(f"\ndefault listening sockets: {bound}")
    assert sorted(port for _, port in bound["solver"]) == [5560, 5561]
    assert sorted(port for _, port in bound["capture"]) == [5550, 5551, 5552]
    assert bound["recorder"] == []  # clients never listen
    assert {address for node in bound.values() for address, _ in node} == {"127.0.0.1"}


# --- the control socket cannot write files or run code ------------------------------------------------


def raw_request(topic: str, body: dict) -> bytes:
    """A request-shaped message with any topic and body (what a hostile client could send)."""
    message = msgpack.unpackb(encode(Request(Header(5, 1, time.monotonic_ns()), "ping")), raw=False)
    message["topic"], message["body"] = topic, body
    return msgpack.packb(message, use_bin_type=True)


def tree_state(*roots: Path) -> dict:
    state = {}
    for root in roots:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                state[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
            else:
                state[str(path)] = "dir"
    return state


def test_control_socket_has_no_request_that_writes_or_runs(model_path, tmp_path):
    import zmq

    workdir, logs = tmp_path / "work", tmp_path / "logs"
    workdir.mkdir()
    logs.mkdir()
    victim = tmp_path / "pwned"
    control_port = free_port()
    before = tree_state(workdir, model_path.parent)
    from facecap.processes import node_argv
    from tests.e2e.chain import solver_options

    argv = node_argv(
        "solver-node online", solver_options(model_path, tcp(free_port()), "tcp://127.0.0.1:*", tcp(control_port))
    )
    log = open(logs / "solver.log", "wb")
    process = subprocess.Popen(argv, cwd=workdir, stdout=log, stderr=subprocess.STDOUT)
    hostile = {
        "path": str(victim),
        "file": str(victim),
        "out": str(victim),
        "model": str(victim),
        "code": f"open({str(victim)!r}, 'w').write('x')",
        "cmd": f"touch {victim}",
        "argv": ["touch", str(victim)],
        "config": f"{victim}.toml",
    }
    kinds = [
        "describe",
        "stats",
        "ping",
        "shutdown",
        "stop",
        "quit",
        "exec",
        "eval",
        "run",
        "shell",
        "write",
        "save",
        "record",
        "load",
        "reload",
        "config",
        "set",
        "export",
        "calibrate",
        "../../../tmp/pwned",
        "describe;touch /tmp/pwned",
        "ping\x00exec",
        "$(touch /tmp/pwned)",
        "",
    ]
    replies = {}
    try:
        context = zmq.Context.instance()
        wait_until(
            lambda: process.poll() is not None or b" ready " in (logs / "solver.log").read_bytes(),
            60,
            what="the solver to start",
        )
        assert process.poll() is None, (logs / "solver.log").read_text()[-3000:]
        req = context.socket(zmq.REQ)
        req.linger = 0
        req.connect(tcp(control_port))
        try:
            for kind in kinds:
                for topic in (f"req.{kind}", kind):
                    for body in ({}, {"kind": kind}, hostile):
                        req.send(raw_request(topic, body))
                        assert req.poll(5000), f"no reply to {topic!r}"
                        reply = decode(req.recv())
                        replies.setdefault(topic, set()).add(type(reply).__name__)
        finally:
            req.close(0)
        assert process.poll() is None, "a control request stopped the solver"
    finally:
        process.terminate()
        process.wait(10)
        log.close()
    answered = {
        "req.describe": {DescribeReply.__name__},
        "req.stats": {StatsReply.__name__},
        "req.ping": {Pong.__name__},
    }
    for topic, types in replies.items():
        # Known requests are answered (extra body fields are ignored, as PROTOCOL.md asks of readers), the
        # rest refused: nothing else exists to be reached.
        assert types == answered.get(topic, {ErrorReply.__name__}), (topic, types)
    assert not victim.exists() and not Path("/tmp/pwned").exists()
    assert tree_state(workdir, model_path.parent) == before  # nothing written beside the model or in the cwd
    assert process.returncode in (0, -15)
    print(
        f"\ncontrol: {len(kinds) * 6} requests of {len(replies)} topics; {sorted(answered)} answered, "
        f"ErrorReply for every other; no file written"
    )
