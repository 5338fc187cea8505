"""The on-screen viewer in a real window: glfw and pyglet windows on an X display (Xvfb, Mesa's GLX),
the path an operator's screen takes, which the headless EGL tests do not exercise."""

import os
import select
import shutil
import subprocess

import numpy as np
import pytest

from tests.viewer.meshes import describe_reply, face_mesh, mesh_pixels
from tests.viewer.solver_double import Publishing, SolverDouble
from viewer.client import StreamClient
from viewer.window import run_window


@pytest.fixture
def x_display(monkeypatch):
    xvfb = shutil.which("Xvfb")
    assert xvfb, "Xvfb is missing: `make setup` installs it (Debian package xvfb)"
    read_fd, write_fd = os.pipe()
    # -displayfd: the server picks a free display number and writes it here once it accepts clients.
    server = subprocess.Popen([xvfb, "-displayfd", str(write_fd), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                              pass_fds=[write_fd], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_fd)
    try:
        ready, _, _ = select.select([read_fd], [], [], 20)
        number = os.read(read_fd, 64).decode().strip() if ready else ""
        assert number.isdigit(), f"Xvfb did not start (exit code {server.poll()})"
        monkeypatch.setenv("DISPLAY", f":{number}")
        monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
        yield f":{number}"
    finally:
        os.close(read_fd)
        server.terminate()
        server.wait(timeout=10)


@pytest.mark.parametrize("backend", ["glfw", "pyglet"])
def test_a_real_window_shows_the_live_mesh(x_display, backend):
    rest, triangles = face_mesh()
    solver = SolverDouble(describe_reply(rest, triangles))
    client = StreamClient(solver.pub_endpoint, solver.control_endpoint)
    try:
        with Publishing(solver, rest):
            live = run_window(client, backend=backend, size=(200, 150), max_frames=8, timeout_s=15)
    finally:
        client.close()
        solver.close()
    assert live.frames_shown >= 8, f"{backend} window on {x_display}: {live.frames_shown} frames shown"
    shown = live.window_picture
    assert shown is not None and shown.shape == (150, 200, 3)
    # What reached the window's framebuffer is LiveView's picture of the mesh, not a blank or stale one.
    assert np.abs(shown.astype(int) - live.last_picture.astype(int)).mean() < 8
    assert mesh_pixels(shown).mean() > 0.1
