"""The live view: one `tick` polls the stream client, renders the newest mesh and paints HUD and preview,
returning the whole picture. The window and the headless screenshot run exactly this code.

It must never own a window or an event loop, and never block longer than the tick's timeout.
"""

import collections
import dataclasses
import time

import moderngl
import numpy as np

from protocol import Timecode, VertexFrame
from viewer.client import SolvedFrame, StreamClient
from viewer.hud import (
    HudInfo,
    draw_color_scale,
    draw_hud,
    heat_colors,
    preview_panel,
    side_by_side,
    strongest_weights,
    vertex_error_mm,
)
from viewer.rec import RecPanel, draw_rec_panel
from viewer.render import MeshRenderer, OrbitView

FPS_WINDOW_S = 1.0


@dataclasses.dataclass
class Reference:
    """A tracked point cache to compare the stream against.

    Which cache frame belongs to a stream frame: by default the capture's sequence number (source_seq,
    0 for a take's first frame) + offset. With `start_timecode` (the take's first timecode), the frame's
    timecode minus it + offset instead, which stays right when the capture skipped source frames.
    """

    vertices: np.ndarray  # (T, V, 3) cm, may be a memmap
    offset: int = 0
    start_timecode: str | None = None  # "HH:MM:SS:FF"; parsed at each frame's own rate

    def index_for(self, frame: VertexFrame) -> int | None:
        if self.start_timecode is None:
            return frame.source_seq + self.offset
        tc = frame.header.timecode
        if tc is None:
            return None
        try:
            start = Timecode.parse(self.start_timecode, tc.rate_num, tc.rate_den)
        except ValueError:  # e.g. a frame field beyond this rate: no frame matches
            return None
        return tc.to_frame_count() - start.to_frame_count() + self.offset

    def frame_for(self, frame: VertexFrame) -> tuple[int | None, np.ndarray | None]:
        index = self.index_for(frame)
        if index is not None and 0 <= index < len(self.vertices):
            return index, np.asarray(self.vertices[index], dtype=np.float32)
        return index, None


@dataclasses.dataclass
class ViewToggles:
    wireframe: bool = False
    # With a reference: the heat map by default; the translucent ground truth mixed with it muddies both.
    overlay: bool = False
    heat: bool = True


class LiveView:
    """Glue between StreamClient, MeshRenderer and the HUD for one picture size."""

    def __init__(
        self,
        client: StreamClient,
        width: int = 640,
        height: int = 480,
        *,
        ctx: moderngl.Context | None = None,
        reference: Reference | None = None,
        heat_max_mm: float = 3.0,
        confidence_warn: float = 1.0,
        show_preview: bool | None = None,
        yaw_deg: float = 0.0,
        pitch_deg: float = 0.0,
        samples: int | None = None,
    ):
        self.client, self.width, self.height = client, width, height
        self.ctx = ctx if ctx is not None else moderngl.create_standalone_context(backend="egl")
        self._owns_ctx = ctx is None
        self.reference, self.heat_max_mm, self.confidence_warn = reference, heat_max_mm, confidence_warn
        self.show_preview = client.preview_endpoint is not None if show_preview is None else show_preview
        self.toggles = ViewToggles()
        self.start_yaw_deg, self.start_pitch_deg = yaw_deg, pitch_deg
        self.samples = samples
        self.view: OrbitView | None = None
        self.renderer: MeshRenderer | None = None
        self._generation = 0
        self.last_frame: SolvedFrame | None = None
        self._shown_ns = collections.deque()
        self.frames_shown = 0
        self.last_picture: np.ndarray | None = None
        self._mesh_cache: tuple | None = None  # (what was drawn, picture, HUD lines)
        self.mesh_error = ""
        self.window_picture: np.ndarray | None = None  # what a window showed last, when a frame or time limit ended it
        self.rec: RecPanel | None = None  # a capture node's record state and keys (viewer.rec)

    # --- camera controls (the window maps mouse and keys onto these) ---------------------------------

    def orbit(self, d_yaw_deg: float, d_pitch_deg: float) -> None:
        if self.view is not None:
            self.view = self.view.orbited(d_yaw_deg, d_pitch_deg)

    def zoom(self, factor: float) -> None:
        if self.view is not None:
            self.view = self.view.zoomed(factor)

    def reset_view(self) -> None:
        if self.renderer is not None:
            self.view = self.renderer.default_view

    # --- one frame -----------------------------------------------------------------------------------

    def _sync_renderer(self) -> None:
        describe = self.client.describe
        if describe is None or self._generation == self.client.describe_generation:
            return
        same_mesh = (
            self.renderer is not None
            and self.renderer.vertex_count == describe.rest.shape[0]
            and np.array_equal(self.renderer.triangles, describe.triangles)
        )
        self._generation = self.client.describe_generation
        if not same_mesh:
            if self.renderer is not None:
                self.renderer.release()
                self.renderer = None
            self.last_frame = None  # its vertex count belongs to the old topology
            try:
                self.renderer = MeshRenderer(
                    describe.triangles, self.width, self.height, ctx=self.ctx, samples=self.samples
                )
            except ValueError as error:  # e.g. a describe without triangles: show why, keep running
                self.mesh_error = f"model {describe.model_id} cannot be drawn: {error}"
                return
            self.mesh_error = ""
            self.view = self.renderer.fit(describe.rest, yaw_deg=self.start_yaw_deg, pitch_deg=self.start_pitch_deg)

    def tick(self, timeout_ms: int = 10) -> np.ndarray:
        """Poll, render, paint; returns the composite (H, W', 3) uint8 RGB picture."""
        frame = self.client.poll(timeout_ms)
        self._sync_renderer()
        now = time.monotonic_ns()
        if frame is not None and self.renderer is not None and frame.vertices.shape[0] == self.renderer.vertex_count:
            self.last_frame = frame
            self.frames_shown += 1
            self._shown_ns.append(now)
        while self._shown_ns and now - self._shown_ns[0] > FPS_WINDOW_S * 1e9:
            self._shown_ns.popleft()

        info = self._hud_info(now)
        if self.renderer is None or self.last_frame is None:
            mesh_rgb = preview_panel(None, self.height, self.width, note=self._waiting_note())
        else:
            # A window ticks faster than the stream: redraw the mesh only when frame, camera or toggles changed.
            key = (self.frames_shown, self._generation, self.view, dataclasses.astuple(self.toggles))
            if self._mesh_cache is None or self._mesh_cache[0] != key:
                self._mesh_cache = (key, *self._render_mesh(self.last_frame))
            _, cached, lines = self._mesh_cache
            mesh_rgb = cached.copy()
            info.extra = lines + info.extra
        draw_hud(mesh_rgb, info)
        if self.rec is not None:
            draw_rec_panel(mesh_rgb, self.rec.view())
        picture = mesh_rgb
        if self.show_preview:
            picture = side_by_side(mesh_rgb, self._preview_panel())
        self.last_picture = picture
        return picture

    def _preview_panel(self) -> np.ndarray:
        message = self.client.latest_preview_message
        if message is None:
            return preview_panel(
                None, self.height, self.height * 4 // 3, note=f"no preview from {self.client.preview_endpoint}"
            )
        label = " ".join(part for part in (message.take or "", str(message.header.timecode or "")) if part)
        return preview_panel(message.image, self.height, note=label, crop=message.crop, source_size=message.source_size)

    def _waiting_note(self) -> str:
        if self.mesh_error:
            return self.mesh_error
        if self.client.describe is None:
            return f"waiting for the solver at {self.client.control_endpoint}"
        return f"waiting for frames on {self.client.connect_endpoint}"

    def _render_mesh(self, frame: SolvedFrame) -> tuple[np.ndarray, list[str]]:
        """The mesh picture (with the colour scale when coloured) and its HUD lines about the reference."""
        lines = []
        index, truth = self.reference.frame_for(frame.message) if self.reference is not None else (None, None)
        if truth is not None and truth.shape != frame.vertices.shape:
            lines.append(f"reference has {truth.shape[0]} vertices, stream {frame.vertices.shape[0]}: ignored")
            truth = None
        colors = None
        if truth is not None:
            error_mm = vertex_error_mm(frame.vertices, truth)
            mask = self.client.describe.mask.astype(bool) if self.client.describe is not None else None
            animated = error_mm[mask] if mask is not None and mask.any() else error_mm
            lines.append(f"rmse vs reference {np.sqrt(np.mean(animated**2)):.2f} mm (reference frame {index})")
            if self.toggles.heat:
                colors = heat_colors(error_mm, self.heat_max_mm)
        elif self.reference is not None:
            lines.append(f"reference: no frame {index} (cache has {len(self.reference.vertices)})")
        picture = self.renderer.render(
            frame.vertices,
            colors=colors,
            wireframe=self.toggles.wireframe,
            view=self.view,
            overlay=truth if self.toggles.overlay else None,
        )
        if colors is not None:
            draw_color_scale(picture, self.heat_max_mm)
        return picture, lines

    def _hud_info(self, now_ns: int) -> HudInfo:
        counts = self.client.counts
        info = HudInfo(
            status=self.client.status(now_ns),
            model_id=self.client.model_id,
            dropped=counts.dropped,
            skipped=counts.skipped,
            bad_messages=counts.bad_messages,
            restarts=counts.restarts,
            confidence_warn=self.confidence_warn,
        )
        if len(self._shown_ns) >= 2:
            span_s = (self._shown_ns[-1] - self._shown_ns[0]) / 1e9
            info.fps = (len(self._shown_ns) - 1) / span_s if span_s > 0 else None
        if self.last_frame is not None:
            info.latency_ms = self.last_frame.latency_ms
            info.solve_ms = self.last_frame.message.solve_ns / 1e6
            info.confidence = self.last_frame.message.confidence
        weights, described = self.client.latest_weights, self.client.describe
        if weights is not None and described is not None and described.rig is not None:
            info.extra.append(strongest_weights(described.rig, weights.weights))
        if self.client.last_error and info.status != "connected":
            info.extra.append(self.client.last_error[:90])
        return info

    def release(self) -> None:
        if self.renderer is not None:
            self.renderer.release()
            self.renderer = None
        if self._owns_ctx:
            self.ctx.release()
