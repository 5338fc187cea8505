"""Everything drawn on top of or beside the rendered mesh: HUD text, error heat-map colours and scale,
and the capture preview panel. Works on plain numpy RGB pictures, so a window and a headless run
show exactly the same pixels.

It must never render 3D or touch sockets: it only paints 2D pictures that others produced.
"""

from dataclasses import dataclass, field

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_RGB = (235, 235, 235)
WARN_RGB = (255, 170, 40)
BAD_RGB = (255, 80, 70)
GOOD_RGB = (120, 230, 120)
STATUS_RGB = {"connected": GOOD_RGB, "stale": WARN_RGB, "restarted": BAD_RGB, "waiting": WARN_RGB}
# Turbo runs blue -> red; its darkest ends (purple, dark red) are cut off because the shading darkens
# colours further and they would vanish against the background.
HEAT_COLORMAP = cv2.COLORMAP_TURBO
HEAT_RANGE = (0.08, 0.92)
PANEL_RGB = (24, 25, 28)


@dataclass
class HudInfo:
    """What the HUD shows; None means unknown and is printed as such, never as zero."""

    status: str = "waiting"
    model_id: str = ""
    fps: float | None = None
    latency_ms: float | None = None
    solve_ms: float | None = None
    dropped: int = 0
    skipped: int = 0
    bad_messages: int = 0
    restarts: int = 0
    confidence: float | None = None
    confidence_warn: float | None = None
    extra: list[str] = field(default_factory=list)


def _fmt(value: float | None, unit: str, digits: int = 1) -> str:
    return "--" if value is None else f"{value:.{digits}f}{unit}"


def _scale_for(picture: np.ndarray) -> float:
    return max(0.35, min(0.6, picture.shape[0] / 900))


def put_lines(picture: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]], origin=(8, 8)) -> np.ndarray:
    """Text lines on a darkened box, top-left at origin; edits and returns the RGB picture."""
    scale = _scale_for(picture)
    thickness = 1
    sizes = [cv2.getTextSize(text, FONT, scale, thickness) for text, _ in lines]
    line_h = max((s[0][1] + s[1] for s in sizes), default=0) + 4
    box_w = max((s[0][0] for s in sizes), default=0) + 10
    x0, y0 = origin
    x1, y1 = min(picture.shape[1], x0 + box_w), min(picture.shape[0], y0 + line_h * len(lines) + 6)
    if x1 > x0 and y1 > y0:
        region = picture[y0:y1, x0:x1]
        region[:] = (region.astype(np.uint16) * 2 // 5).astype(np.uint8)  # a translucent dark box
    for i, (text, rgb) in enumerate(lines):
        baseline_y = y0 + 4 + line_h * (i + 1) - 4
        cv2.putText(picture, text, (x0 + 5, baseline_y), FONT, scale, rgb, thickness, cv2.LINE_AA)
    return picture


def draw_hud(picture: np.ndarray, info: HudInfo) -> np.ndarray:
    """Stream state over the mesh view (RGB, edited in place and returned)."""
    lines = [
        (f"status: {info.status}", STATUS_RGB.get(info.status, TEXT_RGB)),
        (f"model: {info.model_id or '--'}", TEXT_RGB),
        (
            f"fps {_fmt(info.fps, '')}  latency {_fmt(info.latency_ms, ' ms')}  solve {_fmt(info.solve_ms, ' ms', 2)}",
            TEXT_RGB,
        ),
        (
            f"dropped {info.dropped}  skipped {info.skipped}  bad {info.bad_messages}  restarts {info.restarts}",
            WARN_RGB if info.dropped or info.bad_messages else TEXT_RGB,
        ),
    ]
    if info.confidence is not None:
        low = info.confidence_warn is not None and info.confidence > info.confidence_warn
        lines.append(
            (f"{'LOW CONFIDENCE ' if low else ''}ood distance {info.confidence:.2f}", BAD_RGB if low else TEXT_RGB)
        )
    lines += [(text, TEXT_RGB) for text in info.extra]
    return put_lines(picture, lines)


def strongest_weights(rig, weights, count: int = 3) -> str:
    """One HUD line of the rig's strongest weights (largest magnitude first): "rig jawOpen 0.62  ..."."""
    values = np.asarray(weights, dtype=np.float64)
    order = np.argsort(-np.abs(values), kind="stable")[:count]
    return "rig " + "  ".join(f"{rig.targets[i].name} {values[i]:.2f}" for i in order)


def heat_colors(error_mm: np.ndarray, max_mm: float) -> np.ndarray:
    """Per-vertex RGB in [0, 1] (V, 3) f32: 0 mm blue, >= max_mm red."""
    if max_mm <= 0:
        raise ValueError(f"heat-map scale: expected a positive maximum in mm, got {max_mm}")
    level = np.clip(np.asarray(error_mm, dtype=np.float64) / max_mm, 0.0, 1.0)
    level = HEAT_RANGE[0] + level * (HEAT_RANGE[1] - HEAT_RANGE[0])
    bgr = cv2.applyColorMap(np.round(level * 255).astype(np.uint8).reshape(-1, 1), HEAT_COLORMAP)
    return bgr.reshape(-1, 3)[:, ::-1].astype(np.float32) / 255.0


def vertex_error_mm(vertices_cm: np.ndarray, reference_cm: np.ndarray) -> np.ndarray:
    """Per-vertex Euclidean distance in mm (the paper's error measure; inputs in cm)."""
    return np.linalg.norm(np.asarray(vertices_cm, np.float32) - np.asarray(reference_cm, np.float32), axis=-1) * 10.0


def draw_color_scale(picture: np.ndarray, max_mm: float, label: str = "error mm") -> np.ndarray:
    """A vertical colour bar with ticks at the right edge (RGB, in place)."""
    h, w = picture.shape[:2]
    scale = _scale_for(picture)
    bar_h, bar_w = int(h * 0.5), max(8, w // 45)
    x1 = w - 10 - int(cv2.getTextSize(f"{max_mm:.1f}", FONT, scale, 1)[0][0]) - 6
    x0, y0 = x1 - bar_w, (h - bar_h) // 2
    levels = np.linspace(1.0, 0.0, bar_h)
    bar = heat_colors(levels * max_mm, max_mm)
    picture[y0 : y0 + bar_h, x0:x1] = (bar[:, None, :] * 255).astype(np.uint8)
    for frac in (0.0, 0.5, 1.0):
        y = int(y0 + (1 - frac) * (bar_h - 1))
        cv2.putText(picture, f"{frac * max_mm:.1f}", (x1 + 4, y + 4), FONT, scale * 0.8, TEXT_RGB, 1, cv2.LINE_AA)
    cv2.putText(picture, label, (x0 - 10, y0 - 8), FONT, scale * 0.8, TEXT_RGB, 1, cv2.LINE_AA)
    return picture


CROP_RGB = (255, 210, 60)


def preview_panel(
    image: np.ndarray | None,
    height: int,
    width: int | None = None,
    note: str = "",
    crop: tuple[int, int, int, int] | None = None,
    source_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """The capture picture (gray or BGR, as protocol.Preview carries it) as an RGB panel of this height.

    The preview is the whole source frame downscaled, so `crop` (x, y, w, h in source pixels, what the
    network sees) is drawn on it scaled by panel size / `source_size`.
    """
    if image is None:
        panel = np.full((height, width or height * 4 // 3, 3), PANEL_RGB, np.uint8)
        return put_lines(panel, [(note or "no preview yet", WARN_RGB)])
    img = np.asarray(image)
    rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 or img.shape[2] == 1 else img[:, :, ::-1]
    panel_w = width or max(1, round(rgb.shape[1] * height / rgb.shape[0]))
    panel = cv2.resize(np.ascontiguousarray(rgb), (panel_w, height), interpolation=cv2.INTER_AREA)
    if crop is not None and source_size is not None and source_size[0] > 0 and source_size[1] > 0:
        x, y, w, h = crop
        if (x, y, w, h) != (0, 0, *source_size):
            sx, sy = panel_w / source_size[0], height / source_size[1]
            cv2.rectangle(
                panel,
                (round(x * sx), round(y * sy)),
                (round((x + w) * sx) - 1, round((y + h) * sy) - 1),
                CROP_RGB,
                1,
                cv2.LINE_AA,
            )
    if note:
        put_lines(panel, [(note, TEXT_RGB)])
    return panel


def side_by_side(*pictures: np.ndarray, gap_px: int = 2) -> np.ndarray:
    """Pictures of one height joined left to right with a thin dark gap."""
    heights = {p.shape[0] for p in pictures}
    if len(heights) != 1:
        raise ValueError(f"side_by_side: pictures must share one height, got {sorted(heights)}")
    gap = np.zeros((pictures[0].shape[0], gap_px, 3), np.uint8)
    parts = []
    for i, p in enumerate(pictures):
        if i:
            parts.append(gap)
        parts.append(p)
    return np.concatenate(parts, axis=1)
