"""The on-screen viewer: a moderngl-window window (glfw, pyglet, ... or "headless") around a LiveView.

Deliberately thin: the window only maps input onto LiveView controls and shows LiveView's picture as
one textured quad, so the "headless" moderngl-window backend runs the identical loop in tests.
It must never decode, render meshes or draw HUD text itself.

Keys: W wireframe, G ground-truth overlay, H heat map, R reset view, Q / Esc quit.
Mouse: drag to orbit, scroll to zoom.
"""

import logging
import time

import moderngl
import moderngl_window
import numpy as np

from common.errors import FacecapError
from viewer.client import StreamClient
from viewer.live import LiveView, Reference, ViewToggles

log = logging.getLogger(__name__)
ORBIT_DEG_PER_PX = 0.4
ZOOM_PER_SCROLL = 1.1

_QUAD_VS = """
#version 330
in vec2 in_pos;
out vec2 uv;
uniform vec2 scale;
void main() { uv = vec2(in_pos.x * 0.5 + 0.5, 0.5 - in_pos.y * 0.5); gl_Position = vec4(in_pos * scale, 0.0, 1.0); }
"""
_QUAD_FS = """
#version 330
uniform sampler2D picture;
in vec2 uv;
out vec4 f_color;
void main() { f_color = vec4(texture(picture, uv).rgb, 1.0); }
"""


class PictureBlitter:
    """Shows an (H, W, 3) RGB numpy picture letterboxed in the current framebuffer."""

    def __init__(self, ctx: moderngl.Context):
        self.ctx = ctx
        self.program = ctx.program(vertex_shader=_QUAD_VS, fragment_shader=_QUAD_FS)
        quad = ctx.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype="f4").tobytes())
        self.vao = ctx.vertex_array(self.program, [(quad, "2f", "in_pos")])
        self.texture: moderngl.Texture | None = None

    def show(self, picture: np.ndarray, target: moderngl.Framebuffer) -> None:
        h, w = picture.shape[:2]
        if self.texture is None or self.texture.size != (w, h):
            if self.texture is not None:
                self.texture.release()
            self.texture = self.ctx.texture((w, h), 3)
            self.texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.texture.write(np.ascontiguousarray(picture).tobytes(), alignment=1)
        target.use()
        tw, th = target.size
        fit = min(tw / w, th / h)
        self.program["scale"].value = (w * fit / tw, h * fit / th)
        self.ctx.disable(moderngl.DEPTH_TEST)
        target.clear(0.0, 0.0, 0.0, 1.0)
        self.texture.use(0)
        self.vao.render(moderngl.TRIANGLE_STRIP)


class WindowUnavailable(FacecapError, RuntimeError):
    """No window could be opened (no display, no GL driver for it, backend not installed)."""


def open_window(backend: str, size: tuple[int, int], title: str = "facecap viewer"):
    """A moderngl-window window; "headless" gives the same object on an EGL context with no display."""
    kwargs = {"backend": "egl"} if backend == "headless" else {}
    try:
        window_cls = moderngl_window.get_local_window_cls(backend)
        window = window_cls(title=title, size=size, gl_version=(3, 3), vsync=False, resizable=True, **kwargs)
    except Exception as error:  # glfw/pyglet raise assorted types (ValueError, ImportError, ...) here
        raise WindowUnavailable(
            f"cannot open a {backend} window ({type(error).__name__}: {error}); "
            "without a display use --screenshot out.png"
        ) from error
    moderngl_window.activate_context(window=window)
    return window


def bind_controls(window, live: LiveView, keys=None) -> None:
    """Map keys and mouse onto LiveView controls; `keys` defaults to the window library's key constants."""
    keys = keys or window.keys
    actions = {
        keys.W: lambda: setattr(live.toggles, "wireframe", not live.toggles.wireframe),
        keys.G: lambda: setattr(live.toggles, "overlay", not live.toggles.overlay),
        keys.H: lambda: setattr(live.toggles, "heat", not live.toggles.heat),
        keys.R: live.reset_view,
        keys.Q: window.close,
        keys.ESCAPE: window.close,
    }
    if live.rec is not None:  # the operator's record keys (viewer.rec)
        actions[keys.T] = live.rec.toggle
        actions[keys.C] = live.rec.circle_last

    def on_key(key, action, modifiers):
        if action == keys.ACTION_PRESS and key in actions:
            actions[key]()

    window.key_event_func = on_key
    window.mouse_drag_event_func = lambda x, y, dx, dy: live.orbit(-dx * ORBIT_DEG_PER_PX, dy * ORBIT_DEG_PER_PX)
    window.mouse_scroll_event_func = lambda x_offset, y_offset: live.zoom(ZOOM_PER_SCROLL**y_offset)


def run_window(
    client: StreamClient,
    *,
    backend: str = "glfw",
    size: tuple[int, int] = (640, 480),
    reference: Reference | None = None,
    heat_max_mm: float = 3.0,
    confidence_warn: float = 1.0,
    toggles: ViewToggles | None = None,
    yaw_deg: float = 0.0,
    pitch_deg: float = 0.0,
    samples: int | None = None,
    max_frames: int | None = None,
    timeout_s: float | None = None,
    rec=None,
) -> LiveView:
    """Run until the window closes, or max_frames mesh frames were shown / timeout_s passed (then the last
    picture as shown in the window is kept in live.window_picture)."""
    mesh_w, mesh_h = size
    # Room for a 4:3 preview at full height; other shapes are letterboxed by the blitter.
    window_w = mesh_w + (mesh_h * 4 // 3 + 2 if client.preview_endpoint else 0)
    window = open_window(backend, (window_w, mesh_h))
    live = LiveView(
        client,
        mesh_w,
        mesh_h,
        ctx=window.ctx,
        reference=reference,
        heat_max_mm=heat_max_mm,
        confidence_warn=confidence_warn,
        yaw_deg=yaw_deg,
        pitch_deg=pitch_deg,
        samples=samples,
    )
    live.toggles = toggles or ViewToggles()
    live.rec = rec
    blitter = PictureBlitter(window.ctx)
    bind_controls(window, live)
    started = time.monotonic()
    try:
        while not window.is_closing:
            picture = live.tick(timeout_ms=5)
            blitter.show(picture, window.fbo)
            done = (max_frames is not None and live.frames_shown >= max_frames) or (
                timeout_s is not None and time.monotonic() - started > timeout_s
            )
            if done:  # read before the swap: a window's back buffer is undefined after it
                live.window_picture = _read_fbo(window.fbo)
            window.swap_buffers()
            if done:
                break
    finally:
        window.destroy()
    return live


def _read_fbo(fbo: moderngl.Framebuffer) -> np.ndarray:
    w, h = fbo.size
    return np.frombuffer(fbo.read(components=3, alignment=1), np.uint8).reshape(h, w, 3)[::-1].copy()
