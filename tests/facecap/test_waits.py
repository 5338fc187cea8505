"""Waits that end: the launcher with nothing to start and the recorder with no solver say why and exit.

Real processes under a timeout: before the fix both waited for ever without a word.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import zmq

REPO = Path(__file__).resolve().parents[2]
TIMEOUT_S = 60


def facecap(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "facecap.cli", *args]
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)


@pytest.mark.parametrize("text", ["", "[shoot]\nname = 'day1'\n"])
def test_run_with_no_node_section_says_what_is_missing(tmp_path, text):
    shoot = tmp_path / "shoot.toml"
    shoot.write_text(text)
    result = facecap("run", str(shoot), "--logs", str(tmp_path / "logs"))
    assert result.returncode == 2, result.stderr
    assert "shoot.toml: no node to start" in result.stderr and "'capture'" in result.stderr


def unused_endpoint() -> str:
    """A loopback endpoint nobody listens on (bound, read back, closed)."""
    context = zmq.Context.instance()
    socket = context.socket(zmq.REP)
    socket.bind("tcp://127.0.0.1:*")
    endpoint = socket.getsockopt_string(zmq.LAST_ENDPOINT)
    socket.close(linger=0)
    return endpoint


def test_record_with_no_solver_says_what_it_waits_for_and_times_out(tmp_path):
    control, connect = unused_endpoint(), unused_endpoint()
    out = tmp_path / "rec"
    result = facecap("record", "--control", control, "--connect", connect, "--out", str(out), "--timeout-s", "1.5")
    assert result.returncode == 5, result.stderr
    assert f"waiting for the solver's describe answer at {control} (up to 1.5 s)" in result.stderr
    assert f"Error: {control}: no describe answer within 1.5 s; is the solver running?" in result.stderr
    assert not out.exists() or not any(out.iterdir())  # nothing recorded, nothing left behind
