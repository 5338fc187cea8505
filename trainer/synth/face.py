"""The synthetic actor's face: a parametric fixed-topology mesh with blendshape-like controls.

A finely tessellated head front (an ellipsoid grid, densest over the features) carries analytic
features (nose, brow ridge, cheekbones, lips, chin) as displacements along the surface normal. The
mouth and the two eyes are slits in that grid (duplicated vertices), so the lips part and the lids
open; separate shells add the eyeballs (gaze-rotatable), teeth and a mouth cavity. Expressions are
smooth, localised displacement fields plus rotations (jaw about its hinge, lids and eyeballs about
the eye centres), and on top of them the non-linear detail of trainer.synth.detail (correctives for
combinations, lip contact and roll, expression wrinkles), all automatic functions of the controls,
plus optional micro-motion (the skin's small motions beyond any rig). Coordinates are head-stabilised
centimetres: +X the actor's left, +Y up, +Z out of the face, origin near the head's centre. Control
names ending in _L act on the actor's left (+X).

Must never import torch or GL, and must stay deterministic for a seed (the tests and every accuracy
figure depend on regenerating the same actor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formats.mesh import Mesh
from trainer.synth.detail import ExpressionDetail, MicroMotion

CONTROL_NAMES = (
    "jaw_open",
    "jaw_side",  # signed: + moves the chin to the actor's left (+X)
    "jaw_forward",
    "lip_corner_pull_L",
    "lip_corner_pull_R",
    "pucker",
    "funnel",
    "upper_lip_raise",
    "lower_lip_raise",
    "blink_L",
    "blink_R",
    "brow_raise_L",
    "brow_raise_R",
    "brow_lower_L",
    "brow_lower_R",
    "cheek_puff",
    "squint",
    "sneer",
    "gaze_x",  # signed: + looks towards the actor's left (+X)
    "gaze_y",  # signed: + looks up
)
SIGNED_CONTROLS = frozenset({"jaw_side", "gaze_x", "gaze_y"})

# Where each control is meant to act (tests check each control stays mostly there).
CONTROL_REGIONS = {
    "jaw_open": "mouth",
    "jaw_side": "mouth",
    "jaw_forward": "mouth",
    "lip_corner_pull_L": "mouth",
    "lip_corner_pull_R": "mouth",
    "pucker": "mouth",
    "funnel": "mouth",
    "upper_lip_raise": "mouth",
    "lower_lip_raise": "mouth",
    "blink_L": "eyes",
    "blink_R": "eyes",
    "squint": "eyes",
    "gaze_x": "eyes",
    "gaze_y": "eyes",
    "brow_raise_L": "brows",
    "brow_raise_R": "brows",
    "brow_lower_L": "brows",
    "brow_lower_R": "brows",
    "cheek_puff": "rest",
    "sneer": "rest",
}

# Texture atlas layout (u right, v = texel row / atlas rows): the albedo module paints these boxes.
ATLAS_FACE = (0.0, 0.0, 1.0, 0.8)  # u0, v0, u1, v1
ATLAS_EYE = (0.0, 0.8, 0.25, 1.0)
ATLAS_TEETH = (0.25, 0.8, 0.625, 1.0)
ATLAS_MOUTH = (0.625, 0.8, 1.0, 1.0)

GRID_COLUMNS = 80
GRID_ROWS = 76
THETA_RANGE_RAD = (-2.0, 2.0)  # longitude: a little behind the ears
PHI_RANGE_RAD = (-1.26, 1.40)  # latitude: under the chin to the crown

JAW_OPEN_DEG = 18.0
JAW_SIDE_DEG = 5.0
JAW_SIDE_SHIFT_CM = 0.4
JAW_FORWARD_CM = 0.6
GAZE_X_DEG = 25.0
GAZE_Y_DEG = 20.0
UPPER_LID_OPEN_DEG = 26.0
LOWER_LID_OPEN_DEG = 18.0
SQUINT_LOWER_LID = 0.8  # fraction of the lower lid's opening a full squint closes
SQUINT_UPPER_LID_DEG = 5.0
LID_THICKNESS_CM = 0.1


@dataclass(frozen=True)
class Identity:
    """Head proportions (cm) that vary slightly with the seed."""

    half_width_cm: float = 7.5
    depth_cm: float = 9.5
    crown_cm: float = 12.6
    chin_drop_cm: float = 13.4
    jaw_taper: float = 0.2
    eye_y_cm: float = 1.8
    eye_half_spacing_cm: float = 3.15
    eye_half_width_cm: float = 1.25
    eyeball_radius_cm: float = 1.22
    brow_gap_cm: float = 1.75
    nose_tip_drop_cm: float = 4.7
    nose_height_cm: float = 2.5
    mouth_y_cm: float = -6.4
    mouth_half_width_cm: float = 2.45
    lip_fullness: float = 1.0
    chin_height_cm: float = 0.9

    @classmethod
    def sample(cls, seed: int) -> Identity:
        if seed == 0:
            return cls()
        rng = np.random.default_rng([seed, 0x1D])
        base = cls()

        def vary(value, relative):
            return float(value * (1.0 + rng.uniform(-relative, relative)))

        return cls(
            half_width_cm=vary(base.half_width_cm, 0.04),
            depth_cm=vary(base.depth_cm, 0.03),
            crown_cm=vary(base.crown_cm, 0.03),
            chin_drop_cm=vary(base.chin_drop_cm, 0.03),
            jaw_taper=vary(base.jaw_taper, 0.15),
            eye_y_cm=vary(base.eye_y_cm, 0.1),
            eye_half_spacing_cm=vary(base.eye_half_spacing_cm, 0.04),
            eye_half_width_cm=vary(base.eye_half_width_cm, 0.04),
            eyeball_radius_cm=base.eyeball_radius_cm,
            brow_gap_cm=vary(base.brow_gap_cm, 0.08),
            nose_tip_drop_cm=vary(base.nose_tip_drop_cm, 0.06),
            nose_height_cm=vary(base.nose_height_cm, 0.12),
            mouth_y_cm=vary(base.mouth_y_cm, 0.04),
            mouth_half_width_cm=vary(base.mouth_half_width_cm, 0.06),
            lip_fullness=vary(base.lip_fullness, 0.2),
            chin_height_cm=vary(base.chin_height_cm, 0.2),
        )


@dataclass(frozen=True)
class Layout:
    """Where the features ended up (cm, rest pose): what the albedo painter and the camera need."""

    eye_centres: np.ndarray  # (2, 3): [actor's left (+X), actor's right (-X)]
    eyeball_radius_cm: float
    eye_half_width_cm: float
    eye_y_cm: float
    brow_y_cm: float
    nose_tip_y_cm: float
    mouth_y_cm: float
    mouth_half_width_cm: float
    chin_y_cm: float
    hairline_y_cm: float
    face_front_z_cm: float


def smoothstep(edge0, edge1, x):
    """Hermite step from 0 at edge0 to 1 at edge1 (edge0 > edge1 gives a falling step)."""
    t = np.clip((np.asarray(x, dtype=np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _gauss(x, y, x0, y0, sx, sy):
    return np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2))


def _density_samples(lo, hi, count, centre, width, peak):
    """`count` samples in [lo, hi], denser (up to 1 + peak times) around `centre`."""
    grid = np.linspace(lo, hi, 4097)
    density = 1.0 + peak * np.exp(-(((grid - centre) / width) ** 2))
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(grid))])
    return np.interp(np.linspace(0.0, 1.0, count), cdf / cdf[-1], grid)


def base_surface(theta, phi, ident: Identity):
    """The smooth head before features: longitude theta, latitude phi (radians) -> x, y, z (cm)."""
    sin_phi, cos_phi = np.sin(phi), np.cos(phi)
    lower = phi < 0.0
    y = np.where(lower, ident.chin_drop_cm, ident.crown_cm) * sin_phi
    taper = np.where(lower, 1.0 - ident.jaw_taper * sin_phi**2, 1.0 - 0.05 * sin_phi**2)
    # Boxier than an ellipsoid: a wide cranium, a jaw that stays wide, a chin forward under the lips.
    width_profile = np.abs(cos_phi) ** np.where(lower, 0.55, 0.55)
    x = ident.half_width_cm * taper * np.sin(theta) * width_profile
    depth_profile = np.abs(cos_phi) ** np.where(lower, 0.35, 0.8)
    z = ident.depth_cm * np.cos(theta) * depth_profile
    return np.stack([x, y, z], axis=-1)


def _base_normals(theta, phi, ident: Identity):
    eps = 1e-4
    d_theta = base_surface(theta + eps, phi, ident) - base_surface(theta - eps, phi, ident)
    d_phi = base_surface(theta, phi + eps, ident) - base_surface(theta, phi - eps, ident)
    normal = np.cross(d_theta, d_phi)
    return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


def _slit_rows_phi(ident: Identity):
    return np.arcsin(ident.eye_y_cm / ident.crown_cm), np.arcsin(ident.mouth_y_cm / ident.chin_drop_cm)


def _corner_theta(ident: Identity, phi, corner_x):
    """Longitude at which the base surface reaches x = corner_x on latitude phi."""
    unit = base_surface(np.array(np.pi / 2), np.array(phi), ident)[0]  # x at theta = 90 degrees
    return float(np.arcsin(np.clip(corner_x / unit, -1.0, 1.0)))


def _slit_spans(ident: Identity):
    """(row selector, centre x, half width) of the mouth and the two eye slits."""
    eye_phi, mouth_phi = _slit_rows_phi(ident)
    spans = [(mouth_phi, 0.0, ident.mouth_half_width_cm)]
    spans += [(eye_phi, ex, ident.eye_half_width_cm) for ex in _eye_x(ident)]
    return spans


def _grid_layout(ident: Identity):
    """Grid longitudes/latitudes, slit rows and slit columns. The topology (rows, columns, which
    vertices are split) is that of the default identity for every seed; the grid is only warped,
    piecewise linearly, so the slits' rows and corners land on this identity's eyes and mouth."""
    default = Identity()
    thetas = _density_samples(*THETA_RANGE_RAD, GRID_COLUMNS, 0.0, 0.6, 3.0)
    phis = _density_samples(*PHI_RANGE_RAD, GRID_ROWS, -0.22, 0.55, 4.0)
    eye_phi0, mouth_phi0 = _slit_rows_phi(default)
    eye_row = int(np.argmin(np.abs(phis - eye_phi0)))
    mouth_row = int(np.argmin(np.abs(phis - mouth_phi0)))
    phis[eye_row], phis[mouth_row] = eye_phi0, mouth_phi0
    slits, knots0, knots1 = [], [], []
    for (phi0, centre0, half0), (phi1, centre1, half1) in zip(_slit_spans(default), _slit_spans(ident), strict=True):
        row = eye_row if phi0 == eye_phi0 else mouth_row
        x = base_surface(thetas, np.full_like(thetas, phi0), default)[:, 0]
        front = np.abs(thetas) < np.pi / 2
        inside = np.nonzero(front & (np.abs(x - centre0) < half0))[0]
        slits.append((row, inside[1:-1]))  # the corner vertices stay shared by both lips / lids
        for edge, outside, sign in ((inside[0], inside[0] - 1, -1.0), (inside[-1], inside[-1] + 1, 1.0)):
            knots0.append(0.5 * (thetas[edge] + thetas[outside]))
            knots1.append(
                _corner_theta(ident, phi1, centre1 + sign * half1)
                + (knots0[-1] - _corner_theta(default, phi0, centre0 + sign * half0))
            )
    order = np.argsort(knots0)
    k0 = np.concatenate([[THETA_RANGE_RAD[0]], np.array(knots0)[order], [THETA_RANGE_RAD[1]]])
    k1 = np.concatenate([[THETA_RANGE_RAD[0]], np.array(knots1)[order], [THETA_RANGE_RAD[1]]])
    if np.any(np.diff(k1) <= 0):
        raise ValueError("identity too far from the default: the slit corners would cross")
    thetas = np.interp(thetas, k0, k1)
    eye_phi1, mouth_phi1 = _slit_rows_phi(ident)
    p0 = [PHI_RANGE_RAD[0], mouth_phi0, eye_phi0, PHI_RANGE_RAD[1]]
    p1 = [PHI_RANGE_RAD[0], mouth_phi1, eye_phi1, PHI_RANGE_RAD[1]]
    phis = np.interp(phis, p0, p1)
    return thetas, phis, eye_row, mouth_row, slits


def _eye_x(ident: Identity):
    return np.array([ident.eye_half_spacing_cm, -ident.eye_half_spacing_cm])


def feature_height(x, y, z, ident: Identity):
    """Displacement (cm, along the base normal) that sculpts nose, brows, cheeks, lips and chin."""
    eye_y = ident.eye_y_cm
    brow_y = eye_y + ident.brow_gap_cm
    tip_y = eye_y - ident.nose_tip_drop_cm
    mouth_y = ident.mouth_y_cm
    lip = ident.lip_fullness
    h = np.zeros_like(x)
    # Nose: a ridge from the nasion growing towards the tip, a tip bulb, and the alae.
    nasion_y = eye_y + 0.6
    t = np.clip((nasion_y - y) / (nasion_y - tip_y), 0.0, 1.0)
    ridge = (0.35 + (ident.nose_height_cm - 0.35) * t**1.4) * np.exp(-0.5 * (x / (0.42 + 0.5 * t)) ** 2)
    below_tip = np.exp(-0.5 * (np.minimum(y - tip_y, 0.0) / 0.5) ** 2)
    above_nasion = np.exp(-0.5 * (np.maximum(y - nasion_y, 0.0) / 0.8) ** 2)
    h += ridge * below_tip * above_nasion
    h += 0.45 * _gauss(x, y, 0.0, tip_y + 0.15, 0.7, 0.55)
    for side in (1.0, -1.0):
        h += 1.0 * _gauss(x, y, side * 1.2, tip_y - 0.45, 0.55, 0.5)
        # Cheekbones and a slight temple hollow.
        h += 0.55 * _gauss(x, y, side * (ident.eye_half_spacing_cm + 1.0), eye_y - 2.0, 1.6, 1.1)
        h -= 0.3 * _gauss(x, y, side * 6.0, eye_y + 2.2, 1.2, 1.8)
    # Brow ridge (arched) and forehead.
    lateral = 1.0 / (1.0 + (x / 5.2) ** 8)
    h += 0.6 * lateral * np.exp(-0.5 * ((y - (brow_y + 0.2 - 0.04 * x**2)) / 0.75) ** 2)
    h += 0.35 * _gauss(x, y, 0.0, brow_y + 4.0, 4.0, 3.0)
    # Mouth: the dental arch pushes the lips forward; vermilion bulges; sulcus; chin.
    h += 0.95 * _gauss(x, y, 0.0, mouth_y + 0.3, 2.6, 2.1)
    h += 0.32 * lip * _gauss(x, y, 0.0, mouth_y + 0.33, 1.75, 0.33)
    h += 0.42 * lip * _gauss(x, y, 0.0, mouth_y - 0.45, 1.55, 0.42)
    h -= 0.07 * _gauss(x, y, 0.0, mouth_y + 1.05, 0.22, 0.45)
    h -= 0.25 * _gauss(x, y, 0.0, mouth_y - 1.6, 1.5, 0.45)
    h += ident.chin_height_cm * _gauss(x, y, 0.0, mouth_y - 3.7, 1.6, 1.3)
    return h * smoothstep(0.0, 3.0, z)


class FaceModel:
    """Synthetic face: `.template` (Mesh), `.control_names`, `.evaluate(weights) -> (V, 3) f32 cm`."""

    def __init__(self, seed: int = 0, detail: bool = True):
        """detail=False leaves out the non-linear detail (correctives, lip contact and roll, wrinkles):
        the plain blendshape-and-rotation face, for comparisons and for tests of linear machinery."""
        self.seed = int(seed)
        self.with_detail = bool(detail)
        self.identity = Identity.sample(self.seed)
        self.control_names = CONTROL_NAMES
        self._build_grid()
        self._build_shells()
        self._build_controls()
        rest = self.rest_vertices
        self.template = Mesh(
            vertices=rest,
            triangles=self.triangles,
            mask=self._animated_mask(),
            regions=self._regions(),
            uv=self.uv,
        )
        self.micro = MicroMotion(self, rest, rest[:, 2] > 0, self.template.mask)
        self.micro_count = self.micro.count

    # ----------------------------------------------------------------- geometry
    def _build_grid(self):
        ident = self.identity
        thetas, phis, self.eye_row, self.mouth_row, slits = _grid_layout(ident)
        self.thetas, self.phis = thetas, phis
        theta, phi = np.meshgrid(thetas, phis)  # (rows, cols)
        base = base_surface(theta, phi, ident)
        normal = _base_normals(theta, phi, ident)
        height = feature_height(base[..., 0], base[..., 1], base[..., 2], ident)
        pos = base + normal * height[..., None]
        rows, cols = GRID_ROWS, GRID_COLUMNS
        self.base_normal = normal.reshape(-1, 3)
        pos = pos.reshape(-1, 3)
        self.eye_centres = np.zeros((2, 3))
        lid_weight = np.zeros(len(pos))
        radius_lid = ident.eyeball_radius_cm + LID_THICKNESS_CM
        for e, ex in enumerate(_eye_x(ident)):
            front_half = base[self.eye_row, :, 2] > 0
            front_z = float(np.interp(ex, base[self.eye_row, front_half, 0], base[self.eye_row, front_half, 2]))
            # Deep-set eyes: the cornea sits behind the base surface.
            centre = np.array([ex, ident.eye_y_cm, front_z - 0.45 - ident.eyeball_radius_cm])
            self.eye_centres[e] = centre
            dx, dy = pos[:, 0] - centre[0], pos[:, 1] - centre[1]
            rho = np.sqrt(dx**2 + dy**2) / radius_lid
            lid_z = centre[2] + radius_lid * np.sqrt(np.clip(1.0 - rho**2, 0.0, None))
            weight = smoothstep(1.15, 0.7, rho) * (pos[:, 2] > 0)
            pos[:, 2] = pos[:, 2] * (1.0 - weight) + lid_z * weight
            # The lids must never dip into the eyeball, whatever the blend did.
            inside = rho * radius_lid < ident.eyeball_radius_cm
            shell = centre[2] + np.sqrt(np.clip(radius_lid**2 - dx**2 - dy**2, 0.0, None))
            pos[:, 2] = np.where(inside & (pos[:, 2] > 0), np.maximum(pos[:, 2], shell), pos[:, 2])
            lid_weight = np.maximum(lid_weight, weight)
        grid_count = rows * cols
        index = np.arange(grid_count).reshape(rows, cols)
        lower_index = index.copy()  # what quads below a slit row use
        slit_columns = []
        duplicated = []
        for row, cols_in in slits:
            slit_columns.append((row, cols_in))
            for c in cols_in:
                lower_index[row, c] = grid_count + len(duplicated)
                duplicated.append(index[row, c])
        self.duplicated_from = np.array(duplicated, dtype=np.int64)
        self.is_lower_copy = np.zeros(grid_count + len(duplicated), dtype=bool)
        self.is_lower_copy[grid_count:] = True
        tris = []
        for r in range(rows - 1):
            # Quads between row r and r+1: row r is their bottom edge (use its upper copies),
            # row r+1 their top edge (use its lower copies).
            bottom = index[r]
            top = lower_index[r + 1]
            a, b = bottom[:-1], bottom[1:]
            c, d = top[1:], top[:-1]
            tris.append(np.stack([a, b, c], axis=1))
            tris.append(np.stack([a, c, d], axis=1))
        self.grid_triangles = np.concatenate(tris).astype(np.int32)
        all_pos = np.concatenate([pos, pos[self.duplicated_from]])
        self.grid_vertex_count = len(all_pos)
        self.grid_source = np.concatenate([np.arange(grid_count), self.duplicated_from])  # grid cell of each
        self.lid_weight = lid_weight[self.grid_source]
        self.slit_columns = slit_columns
        u = np.tile(np.linspace(0.0, 1.0, cols), rows)
        v = np.repeat(np.linspace(0.0, 1.0, rows), cols)
        uv = np.stack([u, v], axis=1)[self.grid_source]
        self.grid_uv = _atlas(uv, ATLAS_FACE)
        self._grid_rest_closed = all_pos  # before the lids open
        self._open_lids()

    def _lid_fields(self):
        """Per grid vertex: which eye (-1 none), almond profile across the eye, and the upper/lower
        lid falloff; these drive both the rest-pose opening and blinks."""
        ident = self.identity
        pos = self._grid_rest_closed
        count = len(pos)
        eye = np.full(count, -1)
        profile = np.zeros(count)
        upper = np.zeros(count)
        lower = np.zeros(count)
        row = self.grid_source // GRID_COLUMNS
        for e, centre in enumerate(self.eye_centres):
            dx = pos[:, 0] - centre[0]
            dy = pos[:, 1] - centre[1]
            near = (np.abs(dx) < 2.2) & (np.abs(dy) < 2.4) & (pos[:, 2] > 0)
            eye[near] = e
            t = np.clip(dx / ident.eye_half_width_cm, -1.0, 1.0)
            prof = np.cos(0.5 * np.pi * t) ** 1.2
            # Below the slit: rows under it, or the lower copies on it.
            is_lower = (row < self.eye_row) | ((row == self.eye_row) & self.is_lower_copy)
            is_upper = (row > self.eye_row) | ((row == self.eye_row) & ~self.is_lower_copy)
            up = np.cos(0.5 * np.pi * np.clip(dy / 1.9, 0.0, 1.0)) ** 2
            lo = np.cos(0.5 * np.pi * np.clip(-dy / 1.3, 0.0, 1.0)) ** 2
            profile[near] = prof[near]
            upper[near] = (up * is_upper)[near]
            lower[near] = (lo * is_lower)[near]
        return eye, profile, upper, lower

    def _open_lids(self):
        self.lid_eye, self.lid_profile, self.lid_upper, self.lid_lower = self._lid_fields()
        angles = np.radians(
            self.lid_profile * (UPPER_LID_OPEN_DEG * self.lid_upper - LOWER_LID_OPEN_DEG * self.lid_lower)
        )
        self.grid_rest = self._rotate_lids(self._grid_rest_closed, angles, self.lid_eye)

    def _rotate_lids(self, pos, angles_rad, eye_index):
        """Rotate lid vertices about the horizontal axis through their eye's centre (+ = upwards)."""
        out = pos.copy()
        for e, centre in enumerate(self.eye_centres):
            sel = (eye_index == e) & (angles_rad != 0.0)
            if not np.any(sel):
                continue
            y = pos[sel, 1] - centre[1]
            z = pos[sel, 2] - centre[2]
            c, s = np.cos(angles_rad[sel]), np.sin(angles_rad[sel])
            out[sel, 1] = centre[1] + y * c + z * s
            out[sel, 2] = centre[2] - y * s + z * c
        return out

    def _build_shells(self):
        """Eyeballs, teeth and mouth cavity: separate shells appended after the grid vertices."""
        ident = self.identity
        parts_pos, parts_tri, parts_uv, parts_kind = [], [], [], []
        offset = self.grid_vertex_count

        def add(pos, tri, uv, kind):
            nonlocal offset
            parts_pos.append(pos)
            parts_tri.append(tri + offset)
            parts_uv.append(uv)
            parts_kind.append(np.full(len(pos), kind))
            offset += len(pos)

        # Eyeballs: UV spheres whose pole looks down +Z; planar UVs put the iris at the disc centre.
        ring_deg = np.array([5, 11, 17, 23, 27, 31, 38, 50, 65, 85, 110, 140, 165], dtype=float)
        lon = np.linspace(0.0, 2.0 * np.pi, 18, endpoint=False)
        self.eyeball_ranges = []
        for e, centre in enumerate(self.eye_centres):
            a = np.radians(ring_deg)[:, None]
            direction = np.stack(
                [np.sin(a) * np.cos(lon), np.sin(a) * np.sin(lon), np.cos(a) * np.ones_like(lon)], axis=-1
            ).reshape(-1, 3)
            direction = np.concatenate([[[0.0, 0.0, 1.0]], direction, [[0.0, 0.0, -1.0]]])
            pos = centre + ident.eyeball_radius_cm * direction
            uv = _atlas(0.5 + 0.5 * direction[:, :2], ATLAS_EYE)
            n_lon = len(lon)
            tri = []
            for j in range(n_lon):
                tri.append([0, 1 + j, 1 + (j + 1) % n_lon])
            for r in range(len(ring_deg) - 1):
                for j in range(n_lon):
                    a0 = 1 + r * n_lon + j
                    a1 = 1 + r * n_lon + (j + 1) % n_lon
                    b0, b1 = a0 + n_lon, a1 + n_lon
                    tri += [[a0, b0, b1], [a0, b1, a1]]
            last = len(pos) - 1
            base = 1 + (len(ring_deg) - 1) * n_lon
            for j in range(n_lon):
                tri.append([base + j, last, base + (j + 1) % n_lon])
            self.eyeball_ranges.append((offset, offset + len(pos)))
            add(pos, np.array(tri), uv, 1 + e)
        # Mouth cavity: the back of an ellipsoid behind the lips, open towards them.
        mouth_front = self._surface_z(0.0, ident.mouth_y_cm)
        cavity_centre = np.array([0.0, ident.mouth_y_cm, mouth_front - 2.8])
        radii = np.array([2.9, 2.3, 2.6])
        polar = np.radians(np.linspace(62.0, 160.0, 8))  # from the +Z axis; skip the front cap
        azim = np.linspace(0.0, 2.0 * np.pi, 20, endpoint=False)
        pa, aa = np.meshgrid(polar, azim, indexing="ij")
        direction = np.stack([np.sin(pa) * np.cos(aa), np.sin(pa) * np.sin(aa), np.cos(pa)], axis=-1).reshape(-1, 3)
        direction = np.concatenate([direction, [[0.0, 0.0, -1.0]]])  # the back pole closes the cup
        pos = cavity_centre + radii * direction
        uv = _atlas(np.stack([0.5 + 0.5 * direction[:, 0], 0.5 + 0.5 * direction[:, 1]], axis=1), ATLAS_MOUTH)
        tri = []
        n_az = len(azim)
        for r in range(len(polar) - 1):
            for j in range(n_az):
                a0 = r * n_az + j
                a1 = r * n_az + (j + 1) % n_az
                b0, b1 = a0 + n_az, a1 + n_az
                tri += [[a0, a1, b1], [a0, b1, b0]]
        pole, last_ring = len(pos) - 1, (len(polar) - 1) * n_az
        tri += [[last_ring + j, last_ring + (j + 1) % n_az, pole] for j in range(n_az)]
        self.cavity_range = (offset, offset + len(pos))
        add(pos, np.array(tri), uv, 3)
        # Teeth: two curved strips along the dental arch, behind the lips.
        arch_front = mouth_front - 0.85
        arch_radius = 2.5
        psi = np.radians(np.linspace(-72.0, 72.0, 25))
        self.teeth_ranges = []
        for jaw, (top, bottom, back) in enumerate([(0.95, -0.08, 0.0), (-0.14, -1.05, 0.18)]):
            heights = np.linspace(top, bottom, 4)
            ps, hs = np.meshgrid(psi, heights)
            x = arch_radius * np.sin(ps)
            z = arch_front - back - arch_radius * (1.0 - np.cos(ps))
            pos = np.stack([x, ident.mouth_y_cm + hs, z], axis=-1).reshape(-1, 3)
            u = (ps.reshape(-1) - psi[0]) / (psi[-1] - psi[0])
            v = 0.5 * jaw + 0.5 * (np.arange(4).repeat(len(psi)) / 3.0)
            uv = _atlas(np.stack([u, v], axis=1), ATLAS_TEETH)
            n = len(psi)
            tri = []
            for r in range(3):
                for j in range(n - 1):
                    a0 = r * n + j
                    # Rows run top to bottom, so this winding faces +Z (towards the lips).
                    tri += [[a0, a0 + n + 1, a0 + 1], [a0, a0 + n, a0 + n + 1]]
            self.teeth_ranges.append((offset, offset + len(pos)))
            add(pos, np.array(tri), uv, 4 + jaw)
        self.shell_rest = np.concatenate(parts_pos)
        self.shell_kind = np.concatenate(parts_kind)  # 1,2 eyeballs, 3 cavity, 4 upper teeth, 5 lower teeth
        # Teeth and cavity must sit behind the lips and cheeks whatever the identity's proportions.
        inner = self.shell_kind >= 3
        self.shell_rest[inner] = self._behind_face(self.shell_rest[inner], margin_cm=0.4)
        self.rest_vertices = np.concatenate([self.grid_rest, self.shell_rest]).astype(np.float32)
        self.triangles = np.concatenate([self.grid_triangles] + parts_tri).astype(np.int32)
        self.uv = np.concatenate([self.grid_uv] + parts_uv).astype(np.float32)
        self.layout = Layout(
            eye_centres=self.eye_centres.copy(),
            eyeball_radius_cm=ident.eyeball_radius_cm,
            eye_half_width_cm=ident.eye_half_width_cm,
            eye_y_cm=ident.eye_y_cm,
            brow_y_cm=ident.eye_y_cm + ident.brow_gap_cm,
            nose_tip_y_cm=ident.eye_y_cm - ident.nose_tip_drop_cm,
            mouth_y_cm=ident.mouth_y_cm,
            mouth_half_width_cm=ident.mouth_half_width_cm,
            chin_y_cm=float(self.grid_rest[:, 1][self.grid_rest[:, 2] > 4.0].min()),
            hairline_y_cm=ident.eye_y_cm + ident.brow_gap_cm + 5.8,
            face_front_z_cm=float(self.grid_rest[:, 2].max()),
        )

    def _behind_face(self, points, margin_cm):
        """Points moved back (-Z) where needed so they lie margin_cm behind the rest face surface."""
        grid = self.grid_rest
        near = (grid[:, 2] > 0) & (np.abs(grid[:, 1] - self.identity.mouth_y_cm) < 4.0) & (np.abs(grid[:, 0]) < 5.0)
        grid = grid[near]
        d = (points[:, None, 0] - grid[None, :, 0]) ** 2 + (points[:, None, 1] - grid[None, :, 1]) ** 2
        surface_z = grid[np.argmin(d, axis=1), 2]
        out = points.copy()
        out[:, 2] = np.minimum(points[:, 2], surface_z - margin_cm)
        return out

    def _surface_z(self, x, y):
        """z of the rest grid near (x, y) on the face front (nearest grid vertex)."""
        pos = self.grid_rest
        front = pos[:, 2] > 0
        d = (pos[:, 0] - x) ** 2 + (pos[:, 1] - y) ** 2
        d[~front] = np.inf
        return float(pos[int(np.argmin(d)), 2])

    # ----------------------------------------------------------------- controls
    def _build_controls(self):
        ident = self.identity
        grid_n = self.grid_vertex_count
        total = grid_n + len(self.shell_rest)
        rest = np.concatenate([self.grid_rest, self.shell_rest])
        x, y = rest[:, 0], rest[:, 1]
        is_grid = np.arange(total) < grid_n
        front = is_grid & (rest[:, 2] > 0)
        mouth_y = ident.mouth_y_cm
        corner = ident.mouth_half_width_cm
        row = np.full(total, -1)
        row[:grid_n] = self.grid_source // GRID_COLUMNS
        lower_copy = np.zeros(total, dtype=bool)
        lower_copy[:grid_n] = self.is_lower_copy
        # lip_side: +1 on the upper lip, -1 on the lower lip, smooth away from the slit. Which side a
        # vertex is on comes from the topology (its row against the slit row), never from its
        # height alone: lip bulges can lift a row below the slit above the identity's mouth line.
        lip_side = np.tanh((y - mouth_y) / 0.3)
        grid_row = self.grid_source // GRID_COLUMNS
        grid_col = self.grid_source % GRID_COLUMNS
        slit_y = self.grid_rest[self.mouth_row * GRID_COLUMNS + grid_col, 1]
        magnitude = np.abs(np.tanh((self.grid_rest[:, 1] - slit_y) / 0.3))
        sign = np.sign(grid_row - self.mouth_row)
        lip_side[:grid_n] = np.where(sign != 0, sign * magnitude, lip_side[:grid_n])
        on_slit = row == self.mouth_row
        slit_cols = set(self.slit_columns[0][1].tolist())
        col = np.full(total, -1)
        col[:grid_n] = self.grid_source % GRID_COLUMNS
        in_slit = on_slit & np.isin(col, list(slit_cols))
        lip_side[in_slit] = np.where(lower_copy[in_slit], -1.0, 1.0)
        self.lip_side = lip_side
        # Jaw weight: 1 on the lower lip and chin, 0 on the upper lip; across the mouth corners it
        # becomes a smooth band rising towards the hinge (the cheeks stretch).
        xa = np.abs(x)
        q = np.clip((xa - (corner - 1.0)) / 1.0, 0.0, 1.0)
        beyond = np.maximum(xa - corner, 0.0)
        d = y - (mouth_y + 0.8 * beyond)
        width = 0.3 + 0.6 * beyond
        outer = smoothstep(width, -width, d)
        inner = (lip_side < 0).astype(float)
        theta = np.zeros(total)
        theta[:grid_n] = self.thetas[self.grid_source % GRID_COLUMNS]
        jaw = (inner * (1 - q) + outer * q) * smoothstep(1.45, 1.0, np.abs(theta))
        jaw = np.where(is_grid, jaw, 0.0)
        kind = np.concatenate([np.zeros(grid_n, dtype=int), self.shell_kind])
        cav = kind == 3
        jaw[cav] = smoothstep(0.8, -0.8, y[cav] - mouth_y)
        jaw[kind == 5] = 1.0
        self.jaw_weight = jaw
        self.hinge = np.array([0.0, ident.eye_y_cm - 3.2, -1.5])
        self.kind = kind

        lid = np.zeros(total)
        lid[:grid_n] = self.lid_weight
        outside_lids = 1.0 - lid
        fields = {}
        zero = np.zeros((total, 3))

        def field(*components):
            return np.stack(np.broadcast_arrays(*components), axis=-1).astype(np.float64) * front[:, None]

        for name, side in (("L", 1.0), ("R", -1.0)):
            g = _gauss(x, y, side * corner, mouth_y, 1.4, 1.2)
            g2 = _gauss(x, y, side * (corner + 1.0), mouth_y + 1.6, 1.5, 1.4)
            fields[f"lip_corner_pull_{name}"] = field(
                side * (0.75 * g + 0.15 * g2), 0.55 * g + 0.35 * g2, -0.25 * g + 0.3 * g2
            )
            ex = side * ident.eye_half_spacing_cm
            brow_y = ident.eye_y_cm + ident.brow_gap_cm
            gb = _gauss(x, y, ex, brow_y, 2.0, 1.3) * outside_lids
            gf = _gauss(x, y, 0.7 * ex, brow_y + 2.5, 2.5, 2.0)
            fields[f"brow_raise_{name}"] = field(0.0, 0.7 * gb + 0.35 * gf, 0.05 * gb)
            gi = _gauss(x, y, ex - side * 0.8, brow_y, 1.7, 1.1) * outside_lids
            fields[f"brow_lower_{name}"] = field(-side * 0.3 * gi, -0.45 * gi, 0.15 * gi)
        lips = _gauss(x, y, 0.0, mouth_y, 2.0, 0.9)
        fields["pucker"] = field(-0.38 * x * lips, 0.0, 0.85 * lips)
        centre = np.exp(-0.5 * (x / 1.3) ** 2)
        fields["funnel"] = field(-0.2 * x * lips, 0.4 * lip_side * centre * lips, 0.55 * lips)
        upper_lip = _gauss(x, y, 0.0, mouth_y + 0.5, 1.9, 0.7) * np.clip(lip_side, 0.0, 1.0)
        fields["upper_lip_raise"] = field(0.0, 0.45 * upper_lip, 0.08 * upper_lip)
        lower_lip = _gauss(x, y, 0.0, mouth_y - 0.5, 1.9, 0.7) * np.clip(-lip_side, 0.0, 1.0)
        chin = _gauss(x, y, 0.0, mouth_y - 3.5, 2.0, 1.5)
        fields["lower_lip_raise"] = field(
            0.0, 0.3 * lower_lip + 0.3 * upper_lip + 0.35 * chin, 0.35 * lower_lip + 0.1 * upper_lip + 0.15 * chin
        )
        normal_xz = np.zeros((total, 3))
        normal_xz[:grid_n] = self.base_normal[self.grid_source] * [1.0, 0.0, 1.0]
        cheeks = sum(_gauss(x, y, s * 4.2, mouth_y + 0.8, 1.7, 1.9) for s in (1.0, -1.0))
        fields["cheek_puff"] = field(0.9 * cheeks, 0.9 * cheeks, 0.9 * cheeks) * normal_xz + field(0.0, 0.0, 0.2 * lips)
        cheek_raise = sum(_gauss(x, y, s * ident.eye_half_spacing_cm, ident.eye_y_cm - 1.9, 1.5, 1.0) for s in (1, -1))
        fields["squint"] = field(0.0, 0.25 * cheek_raise * outside_lids, 0.1 * cheek_raise * outside_lids)
        tip_y = ident.eye_y_cm - ident.nose_tip_drop_cm
        alae = sum(_gauss(x, y, s * 1.3, tip_y - 0.5, 0.8, 0.8) for s in (1, -1))
        lateral_lip = sum(_gauss(x, y, s * 1.3, mouth_y + 0.6, 0.9, 0.6) for s in (1, -1)) * np.clip(lip_side, 0, 1)
        bridge = _gauss(x, y, 0.0, ident.eye_y_cm - 0.2, 0.9, 0.7)
        inner_brows = sum(_gauss(x, y, s * 1.4, ident.eye_y_cm + ident.brow_gap_cm, 1.0, 0.8) for s in (1, -1))
        fields["sneer"] = field(
            0.0, 0.4 * alae + 0.3 * lateral_lip - 0.15 * bridge - 0.15 * inner_brows, 0.05 * alae + 0.05 * lateral_lip
        )
        fields["jaw_forward"] = np.stack([zero[:, 0], zero[:, 1], JAW_FORWARD_CM * jaw], axis=-1)
        self.linear_names = [n for n in CONTROL_NAMES if n in fields]
        self.linear_fields = np.stack([fields[n] for n in self.linear_names]).astype(np.float64)  # (L, V, 3)
        self._index = {n: i for i, n in enumerate(CONTROL_NAMES)}
        self._linear_index = np.array([self._index[n] for n in self.linear_names])
        lid_eye = np.full(total, -1)
        lid_eye[:grid_n] = self.lid_eye
        self._lid_eye_all = lid_eye
        self._lid_profile_all = np.concatenate([self.lid_profile, np.zeros(len(self.shell_rest))])
        self._lid_upper_all = np.concatenate([self.lid_upper, np.zeros(len(self.shell_rest))])
        self._lid_lower_all = np.concatenate([self.lid_lower, np.zeros(len(self.shell_rest))])
        self.detail = ExpressionDetail(self, rest, front, lip_side, outside_lids)

    def _lid_angles(self, w):
        """Extra lid rotation (radians, per vertex) relative to the open rest pose."""
        closed = -0.35 * LOWER_LID_OPEN_DEG  # where the lids meet, slightly below the eye's centre
        gaze_pitch = GAZE_Y_DEG * w[self._index["gaze_y"]]
        squint = w[self._index["squint"]]
        angles = np.zeros(len(self._lid_eye_all))
        for e, blink_name in enumerate(("blink_L", "blink_R")):
            blink = np.clip(w[self._index[blink_name]], 0.0, 1.0)
            upper = UPPER_LID_OPEN_DEG + (closed - UPPER_LID_OPEN_DEG) * blink
            upper += -SQUINT_UPPER_LID_DEG * squint + 0.5 * gaze_pitch
            lower = -LOWER_LID_OPEN_DEG + (closed + LOWER_LID_OPEN_DEG) * blink
            lower += SQUINT_LOWER_LID * LOWER_LID_OPEN_DEG * squint + 0.3 * gaze_pitch
            if lower > upper:  # lids meet, never cross
                upper = lower = 0.5 * (upper + lower)
            sel = self._lid_eye_all == e
            prof = self._lid_profile_all[sel]
            angles[sel] = prof * (
                (upper - UPPER_LID_OPEN_DEG) * self._lid_upper_all[sel]
                + (lower + LOWER_LID_OPEN_DEG) * self._lid_lower_all[sel]
            )
        return np.radians(angles)

    def evaluate(self, weights, micro=None) -> np.ndarray:
        """Control weights (C,) in CONTROL_NAMES order -> (V, 3) float32 head-stabilised cm.

        `micro`: optional (micro_count,) activations of the skin's small motions beyond the controls
        (MicroMotion); a performance has them, a rig's shapes (micro=None) do not."""
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(CONTROL_NAMES),):
            raise ValueError(
                f"weights must have {len(CONTROL_NAMES)} values ({', '.join(CONTROL_NAMES)}), got {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            raise ValueError("weights must be finite")
        pos = np.concatenate([self.grid_rest, self.shell_rest])
        pos = pos + np.tensordot(w[self._linear_index], self.linear_fields, axes=1)
        if self.with_detail:
            pos = self.detail.apply(pos, w)  # correctives, lip contact and roll, wrinkles
        if micro is not None:
            pos = pos + self.micro.displacement(micro)
        # Lids (rotations about each eye's centre keep them on the lid shell, off the eyeball).
        pos = self._rotate_lids(pos, self._lid_angles(w), self._lid_eye_all)
        # Eyeballs turn about their centres.
        yaw = np.radians(GAZE_X_DEG * w[self._index["gaze_x"]])
        pitch = np.radians(GAZE_Y_DEG * w[self._index["gaze_y"]])
        rot = _rot_y(yaw) @ _rot_x(-pitch)
        for (start, stop), centre in zip(self.eyeball_ranges, self.eye_centres, strict=True):
            pos[start:stop] = (pos[start:stop] - centre) @ rot.T + centre
        # Jaw: open about the hinge axis, then sideways about a vertical axis, per-vertex weighted.
        jaw = self.jaw_weight
        moving = jaw > 0
        p = pos[moving] - self.hinge
        m = jaw[moving]
        a = np.radians(JAW_OPEN_DEG * np.clip(w[self._index["jaw_open"]], 0.0, 1.5)) * m
        c, s = np.cos(a), np.sin(a)
        y_new = p[:, 1] * c - p[:, 2] * s
        z_new = p[:, 1] * s + p[:, 2] * c
        p[:, 1], p[:, 2] = y_new, z_new
        side = w[self._index["jaw_side"]]
        b = np.radians(JAW_SIDE_DEG * side) * m
        pivot_z = -2.5
        zr = p[:, 2] - pivot_z
        c, s = np.cos(b), np.sin(b)
        x_new = p[:, 0] * c + zr * s
        z_new = -p[:, 0] * s + zr * c + pivot_z
        p[:, 0] = x_new + JAW_SIDE_SHIFT_CM * side * m
        p[:, 2] = z_new
        pos[moving] = p + self.hinge
        if self.with_detail:
            pos = self.detail.contact(pos, w)  # pressed lips touch, whatever the fields and the jaw did
        return pos.astype(np.float32)

    def neutral_weights(self) -> np.ndarray:
        return np.zeros(len(CONTROL_NAMES), dtype=np.float32)

    def weights(self, **values) -> np.ndarray:
        """Weights vector from keyword values, e.g. face.weights(jaw_open=1.0, blink_L=1.0)."""
        w = self.neutral_weights()
        for name, value in values.items():
            if name not in self._index:
                raise KeyError(f"unknown control {name!r}; controls: {', '.join(CONTROL_NAMES)}")
            w[self._index[name]] = value
        return w

    # ----------------------------------------------------------------- mesh annotations
    def _animated_mask(self):
        rest = self.rest_vertices
        moved = np.zeros(len(rest))
        for name in CONTROL_NAMES:
            for value in (1.0, -1.0) if name in SIGNED_CONTROLS else (1.0,):
                moved = np.maximum(moved, np.linalg.norm(self.evaluate(self.weights(**{name: value})) - rest, axis=1))
        return moved > 0.02

    def _regions(self):
        ident = self.identity
        rest = self.rest_vertices
        x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
        front = z > 0
        kind = self.kind
        region = np.full(len(rest), 3)  # rest
        brow_y = ident.eye_y_cm + ident.brow_gap_cm
        mouth = front & ((x / 3.8) ** 2 + ((y - (ident.mouth_y_cm - 1.2)) / 3.4) ** 2 < 1.0)
        region[mouth | (kind >= 3)] = 0
        for centre in self.eye_centres:
            brows = front & (((x - centre[0]) / 2.7) ** 2 + ((y - brow_y - 0.3) / 1.3) ** 2 < 1.0)
            region[brows & (region == 3)] = 2
            reach_y = np.where(y > centre[1], 1.5, 2.4)  # the lower lid and the cheek it bunches
            eyes = front & (((x - centre[0]) / 2.1) ** 2 + ((y - centre[1]) / reach_y) ** 2 < 1.0)
            region[eyes] = 1
        region[(kind == 1) | (kind == 2)] = 1
        names = ("mouth", "eyes", "brows", "rest")
        return {name: np.nonzero(region == i)[0].astype(np.int32) for i, name in enumerate(names)}

    def uv_to_base(self, u, v):
        """Face-atlas UV (0..1 within ATLAS_FACE) -> base surface (x, y, z) cm, for texture painting."""
        theta = np.interp(np.asarray(u) * (GRID_COLUMNS - 1), np.arange(GRID_COLUMNS), self.thetas)
        phi = np.interp(np.asarray(v) * (GRID_ROWS - 1), np.arange(GRID_ROWS), self.phis)
        return base_surface(theta, phi, self.identity)


def _atlas(uv, box):
    u0, v0, u1, v1 = box
    return np.stack([u0 + (u1 - u0) * uv[:, 0], v0 + (v1 - v0) * uv[:, 1]], axis=1)


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
