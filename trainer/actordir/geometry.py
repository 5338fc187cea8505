"""Plausibility of every shot's geometry against the template mesh: units, up axis, vertex order.

A shot exported in metres or millimetres, with Z up, or with its vertices in another order is a legal
array of the right shape, and trains (measured: validation 31-282 mm instead of 3.7 mm). Each is caught
by comparing sampled frames with mesh.obj:

- scale: the RMS distance of the vertices from their centroid, shot over template (a face's
  expressions change it by a few per cent; another unit by x10 or x100);
- correspondence: after the best rotation and translation (Kabsch, scale divided out), how far the
  vertices lie from the template's, relative to the template's size (a few per cent for expressions;
  about the whole size for vertices in another order);
- axes: the angle of that best rotation (Z-up against Y-up is 90 degrees about X).

These are problems (check fails, fit refuses), not notes. Must never modify data.
"""

from __future__ import annotations

import numpy as np

SAMPLED_FRAMES = 16
SCALE_RANGE = (0.5, 2.0)  # shot size / template size outside this: another unit
MISFIT_FRACTION = 0.3  # RMS residual after the rigid fit / template RMS radius above this: another vertex order
ROTATION_DEG = 25.0  # best-fit rotation beyond this: another up axis, or head motion not stabilised
UNITS = {"metres": 0.01, "millimetres": 10.0, "inches": 1 / 2.54, "decimetres": 0.1}  # shot/template if in cm


def _rms_radius(points: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.square(points - points.mean(axis=0)), axis=1))))


def _best_rotation(moving: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """The proper rotation R minimising |moving @ R.T - fixed| for centred point sets (Kabsch)."""
    u, _, vt = np.linalg.svd(moving.T @ fixed)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return (u @ np.diag([1.0, 1.0, d]) @ vt).T


def _rotation_axis_angle(rotation: np.ndarray) -> tuple[np.ndarray, float]:
    angle = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    norm = np.linalg.norm(axis)
    return (axis / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])), angle


def _unit_name(ratio: float) -> str:
    name, factor = min(UNITS.items(), key=lambda item: abs(np.log(ratio / item[1])))
    if abs(np.log(ratio / factor)) < np.log(1.5):
        return (
            f"looks like {name} (x{1 / ratio:.3g} smaller than mesh.obj)"
            if ratio < 1
            else (f"looks like {name} (x{ratio:.3g} larger than mesh.obj)")
        )
    return f"is x{ratio:.3g} the size of mesh.obj" if ratio > 1 else f"is x{1 / ratio:.3g} smaller than mesh.obj"


def shot_geometry(template: np.ndarray, vertices: np.ndarray) -> dict:
    """Scale ratio, relative misfit and rotation (degrees, axis) of sampled frames against the template."""
    template = np.asarray(template, np.float64)
    centred_template = template - template.mean(axis=0)
    template_radius = _rms_radius(template)
    picks = np.unique(np.linspace(0, len(vertices) - 1, min(len(vertices), SAMPLED_FRAMES)).round().astype(int))
    scales, misfits, rotations = [], [], []
    for index in picks:
        frame = np.asarray(vertices[index], np.float64)
        radius = _rms_radius(frame)
        scales.append(radius / template_radius)
        centred = (frame - frame.mean(axis=0)) * (template_radius / max(radius, 1e-12))
        rotation = _best_rotation(centred, centred_template)
        residual = centred @ rotation.T - centred_template
        misfits.append(float(np.sqrt(np.mean(np.sum(np.square(residual), axis=1)))) / template_radius)
        rotations.append(rotation)
    middle = int(np.argsort(misfits)[len(misfits) // 2])
    axis, angle = _rotation_axis_angle(rotations[middle])
    return {
        "scale": float(np.median(scales)),
        "misfit": float(np.median(misfits)),
        "angle_deg": angle,
        "axis": axis,
        "frame": int(picks[middle]),
    }


def _axis_text(axis: np.ndarray) -> str:
    names = "XYZ"
    main = int(np.argmax(np.abs(axis)))
    if abs(axis[main]) > 0.9:
        return f"{'-' if axis[main] < 0 else ''}{names[main]}"
    return "(" + ", ".join(f"{a:.2f}" for a in axis) + ")"


def check_geometry(root, template, shots, report, rel) -> None:
    """Report every shot whose units, axes or vertex order disagree with the template mesh."""
    for shot in shots:
        file = rel(root, shot.vertices_path)
        found = shot_geometry(template.vertices, shot.vertices())
        low, high = SCALE_RANGE
        if not low <= found["scale"] <= high:
            report(
                file,
                f"shot {shot.name} {_unit_name(found['scale'])}: positions must be in cm like the template's; "
                "re-export in cm or scale them",
                "bad_units",
                shot=shot.name,
            )
            continue
        if found["misfit"] > MISFIT_FRACTION:
            report(
                file,
                f"shot {shot.name}: vertices do not correspond to mesh.obj's (after the best rigid fit they lie "
                f"{found['misfit'] * 100:.0f}% of the face's size from the template's, expressions move a few %): "
                "vertices in another order, or another topology with the same count",
                "bad_correspondence",
                shot=shot.name,
                frame=found["frame"],
            )
            continue
        if found["angle_deg"] > ROTATION_DEG:
            report(
                file,
                f"shot {shot.name} is turned {found['angle_deg']:.0f} degrees about {_axis_text(found['axis'])} "
                "against mesh.obj: another up axis (Z-up instead of +Y up?) or head motion not stabilised; "
                "export head-stabilised, +Y up, +Z towards the camera",
                "bad_axes",
                shot=shot.name,
                frame=found["frame"],
            )
