"""Runs one real viewer window in its own process for test_window_display: a GL driver keeps
per-process state (an EGL context from earlier headless tests makes Mesa's GLX refuse MakeCurrent, and
Xlib then exits the process), and the viewer always runs alone in its process anyway.

    python -m tests.viewer.window_child BACKEND VERTS_ENDPOINT CONTROL_ENDPOINT OUT.npz
"""

import sys

import numpy as np

from viewer.client import StreamClient
from viewer.window import run_window


def main(backend: str, verts_endpoint: str, control_endpoint: str, out_path: str) -> None:
    client = StreamClient(verts_endpoint, control_endpoint)
    try:
        live = run_window(client, backend=backend, size=(200, 150), max_frames=8, timeout_s=15)
    finally:
        client.close()
    np.savez(out_path, frames_shown=live.frames_shown, shown=live.window_picture, rendered=live.last_picture)


if __name__ == "__main__":
    main(*sys.argv[1:])
