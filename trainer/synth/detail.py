"""The face's non-linear detail: correctives, lip contact and roll, expression wrinkles.

Real tracked faces are not a sum of 20 blendshapes: combinations deform differently from their
parts (a smile with the jaw open pulls the corners back), pressed lips flatten against each other,
pouting lips roll outwards, and skin folds into lines (forehead lines with raised brows, crow's feet
with a smile or squint, nasolabial folds, the frown's vertical furrows) whose spacing and position
shift with the expression. Every term here is an automatic function of the 20 controls, never a
control of its own, and every term is zero at the neutral pose (the template stays the rest face).
The wrinkles are fine (grooves a few mm apart, up to ~1 mm deep) and move as they deepen, so no
fixed linear basis of 160 shapes holds them exactly: they give the PCA output layer a floor above 0.

Must never import torch or GL, and must stay deterministic (no random numbers at all).
"""

from __future__ import annotations

import numpy as np

# Correctives: extra displacement (cm) at full strength of a product of two controls.
SMILE_OPEN_BACK_CM = 0.3  # jaw open x lip corner pull: corners pulled back and up along the teeth
PUCKER_OPEN_NARROW = 0.25  # jaw open x pucker: the open pout narrows (fraction of x)
WORRIED_BROW_CM = 0.25  # brow raise x brow lower: the inner brow rises while the brows knit
BLINK_SQUINT_CHEEK_CM = 0.12  # blink x squint: the lower lid bunches the cheek further
# Lip contact and roll.
LIP_PRESS_BACK_CM = 0.12  # pressed lips: the contact line moves in, the vermilion bulges around it
LIP_PRESS_SQUASH = 0.35  # pressed lips: vertical squash of the vermilion (fraction of its height)
LIP_CONTACT_PRESS = 0.3  # press at which the lips touch along the whole slit
LIP_ROLL_DEG = 24.0  # a full funnel everts the lips this much; a pucker about half of it
LIP_PIVOT_CM = (0.55, 0.35)  # lip root above/below the contact line, and behind the surface
# Wrinkles: depth (cm) at full strength, and spacing.
FOREHEAD_DEPTH_CM = 0.12
FOREHEAD_SPACING_CM = (1.1,)  # unsqueezed; lines crowd together where the skin is squeezed
CROWS_FEET_DEPTH_CM = 0.08
CROWS_FEET_LINES = 9.0  # lines per radian of the fan
NASOLABIAL_DEPTH_CM = 0.2
NASOLABIAL_SHIFT_CM = 0.3  # the fold moves out as the cheek bunches over it
FROWN_DEPTH_CM = 0.06
CREASE_DEPTH_CM = 0.08
SQUEEZE_GAIN = 2.0  # performances rarely go past half an expression; wrinkles show well before
CREASE_WAVES = 6
CREASE_WAVELENGTH_CM = (0.6, 1.4)


# Micro-motion: local skin motion beyond the controls (see MicroMotion).
MICRO_SHAPES = 240
MICRO_RADIUS_CM = (0.5, 1.3)
MICRO_AMPLITUDE_CM = 0.025  # standard deviation of each shape's activation in a performance (peak cm)


def _gauss(x, y, x0, y0, sx, sy):
    return np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2))


def _smooth_positive(a, knee=0.15):
    """0 for a <= 0, rising smoothly (C1) into ~a: contact starts softly."""
    a = np.maximum(a, 0.0)
    return a * a / (a + knee)


class ExpressionDetail:
    """Built once per FaceModel from its rest pose; `apply(pos, w)` adds the detail for weights w."""

    def __init__(self, face, rest, front, lip_side, outside_lids):
        ident = face.identity
        self._index = {n: i for i, n in enumerate(face.control_names)}
        x, y = rest[:, 0], rest[:, 1]
        count = len(rest)
        self._linear_index = face._linear_index
        self.compression = _compression_fields(face, count)  # (L, V): skin squeezed by each linear control
        self.front = front.astype(np.float64)
        normal = np.zeros((count, 3))
        normal[: face.grid_vertex_count] = face.base_normal[face.grid_source]
        self.normal = normal * self.front[:, None]
        corner = ident.mouth_half_width_cm
        mouth_y = ident.mouth_y_cm
        eye_y = ident.eye_y_cm
        brow_y = eye_y + ident.brow_gap_cm
        tip_y = eye_y - ident.nose_tip_drop_cm
        self.side_left = 0.5 * (1.0 + np.tanh(x / 1.2))  # how much a vertex follows the _L controls
        # Correctives.
        corners = [_gauss(x, y, s * corner, mouth_y + 0.1, 1.1, 0.9) for s in (1.0, -1.0)]
        self.smile_open = [
            np.stack([s * 0.3 * g, 0.5 * g, -g], axis=-1) * SMILE_OPEN_BACK_CM
            for s, g in zip((1.0, -1.0), corners, strict=True)
        ]
        lips = _gauss(x, y, 0.0, mouth_y, 2.0, 0.9)
        self.pucker_open = np.stack([-PUCKER_OPEN_NARROW * x * lips, 0 * x, 0.1 * lips], axis=-1)
        inner_brows = [_gauss(x, y, s * 1.3, brow_y, 1.0, 0.8) * outside_lids for s in (1.0, -1.0)]
        self.worried = [np.stack([0 * x, WORRIED_BROW_CM * g, 0 * x], axis=-1) for g in inner_brows]
        under_eye = [_gauss(x, y, c[0], eye_y - 1.5, 1.3, 0.7) * outside_lids for c in face.eye_centres]
        self.blink_squint = [np.stack([0 * x, g, 0.4 * g], -1) * BLINK_SQUINT_CHEEK_CM for g in under_eye]
        # Lips: distance from the contact line (per grid column), and which lip.
        slit_y = np.full(count, mouth_y)
        grid_n = face.grid_vertex_count
        col = face.grid_source % len(face.thetas)
        slit_y[:grid_n] = face.grid_rest[face.mouth_row * len(face.thetas) + col, 1]
        self.lip_dy = y - slit_y
        self.lip_sign = np.sign(lip_side)
        lip_window = smoothstep_abs(x, 0.85 * corner, 1.1 * corner) * self.front
        # Contact: the two copies of each mouth-slit vertex, and the lips above/below by column.
        self._columns = len(face.thetas)
        lower_copies = np.arange(grid_n - len(face.duplicated_from), grid_n)
        on_mouth = face.grid_source[lower_copies] // self._columns == face.mouth_row
        self._slit_upper = face.duplicated_from[on_mouth]
        self._slit_lower = lower_copies[on_mouth]
        self._slit_column = face.grid_source[self._slit_lower] % self._columns
        falloff = np.zeros(count)
        falloff[:grid_n] = np.exp(-0.5 * (self.lip_dy[:grid_n] / 0.35) ** 2)
        falloff *= self.front
        falloff[:grid_n] *= np.isin(col, self._slit_column)
        self._contact_vertices = np.flatnonzero(falloff > 1e-4)
        self._contact_column = col[self._contact_vertices]
        # Upper lip moves down to meet the lower (+gap/2), the lower lip up (-gap/2).
        upper_lip = self.lip_sign[self._contact_vertices] >= 0
        self._contact_weight = falloff[self._contact_vertices] * np.where(upper_lip, 1.0, -1.0)
        self.press_band = lip_window * np.exp(-0.5 * (self.lip_dy / 0.55) ** 2)
        self.roll_band = lip_window * np.exp(-0.5 * (self.lip_dy / 0.6) ** 2)
        # Forehead lines: arched like the brows, fading at the temples and towards the hairline.
        self.forehead = _gauss(x, y, 0.0, brow_y + 2.4, 3.6, 1.5) * smoothstep_abs(y - brow_y, 2.9, 4.4)
        self.forehead *= np.clip((y - brow_y - 0.4) / 0.6, 0.0, 1.0) * outside_lids * self.front
        self.forehead_y = y + 0.035 * x**2
        self.forehead_y0 = brow_y + 1.0
        # Crow's feet: a fan of lines from each outer eye corner.
        self.crow_envelope, self.crow_angle = [], []
        for c, s in zip(face.eye_centres, (1.0, -1.0), strict=True):
            cx, cy = c[0] + s * (ident.eye_half_width_cm + 0.2), eye_y - 0.05
            dx, dy = s * (x - cx), y - cy
            r = np.hypot(dx, dy)
            angle = np.arctan2(dy, np.maximum(dx, 1e-6))
            env = (
                smoothstep_abs(r - 1.05, 0.0, 0.75)  # a band 0.3..1.8 cm from the corner
                * np.clip(np.cos(1.1 * angle), 0.0, None) ** 2
                * (dx > 0)
                * outside_lids
                * self.front
            )
            self.crow_envelope.append(env)
            self.crow_angle.append(angle)
        # Nasolabial folds: from beside the alae down past the mouth corners, bowed outwards.
        self.fold_distance, self.fold_envelope = [], []
        y_top, y_end = tip_y - 0.3, mouth_y - 1.1
        t = (y_top - y) / (y_top - y_end)
        for s in (1.0, -1.0):
            x_curve = 1.45 + (corner + 0.55 - 1.45) * t + 0.45 * np.sin(np.pi * np.clip(t, 0.0, 1.0))
            self.fold_distance.append(s * x - x_curve)  # > 0 on the cheek's side of the fold
            env = np.clip(t / 0.15, 0.0, 1.0) * np.clip((1.15 - t) / 0.3, 0.0, 1.0) * (s * x > 0.8) * self.front
            self.fold_envelope.append(env)
        # Fine creases everywhere else the skin can be squeezed (cheeks bunching in a smile, the chin's
        # dimpling, lines round a pout, the nose's bunny lines): a fixed field of crossing fine waves.
        waves = np.random.default_rng([face.seed, 0xC4EA5E]).uniform(size=(CREASE_WAVES, 3))
        k = 2.0 * np.pi / (CREASE_WAVELENGTH_CM[0] + np.ptp(CREASE_WAVELENGTH_CM) * waves[:, 0])
        direction = np.stack([np.cos(np.pi * waves[:, 1]), np.sin(np.pi * waves[:, 1])], axis=-1)
        self.crease_phase = (rest[:, :2] @ (direction * k[:, None]).T) + 2.0 * np.pi * waves[:, 2]  # (V, W)
        self.crease_envelope = outside_lids * self.front * (1.0 - 0.8 * np.clip(self.forehead, 0, 1))
        on_lips = smoothstep_abs(x, 1.0 * corner, 1.2 * corner) * smoothstep_abs(self.lip_dy, 0.5, 0.9)
        self.crease_envelope *= (1.0 - on_lips) * smoothstep_abs(x, 5.5, 6.8)  # round the lips, not on them
        # Frown: two vertical furrows between the brows.
        self.frown = [_gauss(x, y, s * 0.55, brow_y - 0.1, 0.14, 0.55) * self.front for s in (1.0, -1.0)]
        # The squeeze at which each region's wrinkles are full depth: the most its typical expression
        # squeezes it (a full brow raise for the forehead, a smile with a squint for the eye corners),
        # so every identity wrinkles alike whatever its proportions.
        self.squeeze_ref = np.full(count, 1.0)
        reference = {
            "forehead": ({"brow_raise_L": 1.0, "brow_raise_R": 1.0}, self.forehead),
            "crow": ({"lip_corner_pull_L": 1.0, "lip_corner_pull_R": 1.0, "squint": 1.0}, sum(self.crow_envelope)),
            "rest": ({"lip_corner_pull_L": 1.0, "lip_corner_pull_R": 1.0, "brow_lower_L": 1.0}, None),
        }
        claimed = np.zeros(count, dtype=bool)
        for values, envelope in reference.values():
            w = np.zeros(len(face.control_names))
            for name, value in values.items():
                w[self._index[name]] = value
            squeeze = np.tensordot(w[self._linear_index], self.compression, axes=1)
            where = (envelope > 0.05) if envelope is not None else ~claimed
            self.squeeze_ref[where & ~claimed] = max(float(np.percentile(squeeze[where], 98)), 0.05)
            claimed |= where

    def _w(self, w, name):
        return float(w[self._index[name]])

    def _press(self, w) -> float:
        """0..1: how hard the lips press together (a raised lower lip or a pout with the jaw closed)."""
        jaw = float(np.clip(self._w(w, "jaw_open"), 0.0, 1.5))
        push = (
            0.9 * self._w(w, "lower_lip_raise")
            + 0.3 * self._w(w, "pucker")
            - 1.6 * jaw
            - 0.8 * self._w(w, "upper_lip_raise")
            - 0.15
        )
        return float(np.tanh(1.5 * _smooth_positive(push)))

    def contact(self, pos: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Pressed lips meet: each column's upper and lower lip edge move to where they touch (the
        lips' own fields and the jaw would leave them apart), the lip above and below following."""
        touch = min(1.0, self._press(w) / LIP_CONTACT_PRESS)
        if touch <= 0:
            return pos
        gap = np.zeros((self._columns, 3))
        gap[self._slit_column] = pos[self._slit_lower] - pos[self._slit_upper]
        out = pos.copy()
        sel = self._contact_vertices
        out[sel] += (0.5 * touch) * (self._contact_weight[:, None] * gap[self._contact_column])
        return out

    def apply(self, pos: np.ndarray, w: np.ndarray) -> np.ndarray:
        """pos (V, 3) after the linear controls -> with correctives, lip contact/roll and wrinkles."""
        jaw = float(np.clip(self._w(w, "jaw_open"), 0.0, 1.5))
        pos = pos.copy()
        # How squeezed the skin is at each vertex (all linear controls together): wrinkles fold there.
        squeeze = np.tensordot(w[self._linear_index], self.compression, axes=1)
        fold_drive = _smooth_positive(np.clip(SQUEEZE_GAIN * squeeze / self.squeeze_ref, -3.0, 3.0) - 0.1) ** 1.3
        depth = np.zeros(len(pos))
        for k, side in enumerate(("L", "R")):
            pull = self._w(w, f"lip_corner_pull_{side}")
            squint = self._w(w, "squint")
            blink = float(np.clip(self._w(w, f"blink_{side}"), 0.0, 1.0))
            raise_ = self._w(w, f"brow_raise_{side}")
            lower = self._w(w, f"brow_lower_{side}")
            pos += jaw * pull * self.smile_open[k] + raise_ * lower * self.worried[k]
            pos += blink * squint * self.blink_squint[k]
            # Crow's feet: where the raised cheek and the squint squeeze the eye's corner; the fan turns
            # and its lines multiply as they deepen.
            env = self.crow_envelope[k]
            sel = env > 0
            smile_squint = _smooth_positive(0.7 * pull + squint - 0.1) ** 1.3
            drive = 0.5 * fold_drive[sel] + 0.5 * smile_squint
            phase = CROWS_FEET_LINES * (1.0 + 0.3 * drive) * self.crow_angle[k][sel] + 2.0 * drive
            depth[sel] -= CROWS_FEET_DEPTH_CM * drive * env[sel] * (0.5 + 0.5 * np.cos(phase)) ** 2
            fold = _smooth_positive(pull + 0.5 * self._w(w, "sneer") + 0.3 * squint - 0.05) ** 1.2
            if fold > 0:
                d = self.fold_distance[k] - NASOLABIAL_SHIFT_CM * fold
                groove = np.exp(-0.5 * (d / 0.16) ** 2) - 0.7 * np.exp(-0.5 * ((d - 0.5) / 0.3) ** 2)
                depth -= NASOLABIAL_DEPTH_CM * fold * (0.5 + fold_drive) * self.fold_envelope[k] * groove
            frown = _smooth_positive(lower - 0.1) ** 1.5
            if frown > 0:
                depth -= FROWN_DEPTH_CM * frown * (0.5 + fold_drive) * self.frown[k]
        pos += jaw * self._w(w, "pucker") * self.pucker_open
        # Forehead lines: as deep as the forehead is squeezed, closer together where it is squeezed more.
        raise_local = self.side_left * self._w(w, "brow_raise_L") + (1 - self.side_left) * self._w(w, "brow_raise_R")
        sel = self.forehead > 0
        drive = 0.5 * fold_drive[sel] + 0.5 * _smooth_positive(raise_local[sel] - 0.1) ** 1.5
        phase = 2.0 * np.pi * (self.forehead_y[sel] - self.forehead_y0) / FOREHEAD_SPACING_CM[0] * (1.0 + 0.4 * drive)
        depth[sel] -= FOREHEAD_DEPTH_CM * drive * self.forehead[sel] * (0.5 + 0.5 * np.cos(phase)) ** 2
        sel = (self.crease_envelope > 0) & (fold_drive > 0)
        drive = fold_drive[sel, None]
        crease = np.mean((0.5 + 0.5 * np.cos(self.crease_phase[sel] + 2.0 * np.pi * drive)) ** 3, axis=1)
        depth[sel] -= CREASE_DEPTH_CM * np.minimum(drive[:, 0], 2.0) * self.crease_envelope[sel] * crease
        pos += depth[:, None] * self.normal
        press = self._press(w)
        if press > 0:
            band = self.press_band * press
            pos[:, 1] -= LIP_PRESS_SQUASH * self.lip_dy * band
            bulge = np.exp(-0.5 * ((np.abs(self.lip_dy) - 0.45) / 0.25) ** 2) - np.exp(-0.5 * (self.lip_dy / 0.18) ** 2)
            pos[:, 2] += LIP_PRESS_BACK_CM * bulge * band
        # Lip roll: a funnel or pout everts both lips about their roots (a rotation, not a shift).
        roll = np.radians(LIP_ROLL_DEG) * (
            np.clip(self._w(w, "funnel"), 0.0, 1.5) ** 1.3 + 0.5 * np.clip(self._w(w, "pucker"), 0.0, 1.5) ** 2
        )
        if roll != 0:
            angle = -self.lip_sign * roll * self.roll_band
            moving = angle != 0
            ry = self.lip_dy[moving] - self.lip_sign[moving] * LIP_PIVOT_CM[0]
            rz = np.full(len(ry), LIP_PIVOT_CM[1])
            c, s = np.cos(angle[moving]), np.sin(angle[moving])
            pos[moving, 1] += ry * c - rz * s - ry
            pos[moving, 2] += ry * s + rz * c - rz
        return pos


def _compression_fields(face, count):
    """Per linear control, how much it squeezes the skin at each grid vertex (minus the in-plane
    divergence of its displacement, per unit of the control): where skin is squeezed it folds, so
    wrinkle depth follows this local measure of every active control, not one control's value."""
    rows, cols = len(face.phis), len(face.thetas)
    cells = rows * cols
    closed = face._grid_rest_closed[:cells].reshape(rows, cols, 3)  # smooth across the slits
    fields = face.linear_fields[:, :cells].reshape(-1, rows, cols, 3)
    dpos_r, dpos_c = np.gradient(closed[..., :2], axis=(0, 1))
    jac = np.stack([dpos_r, dpos_c], axis=-1)  # (rows, cols, 2 [x, y], 2 [r, c])
    det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
    det = np.where(np.abs(det) < 1e-9, 1e-9, det)
    # d(r, c)/d(x, y) = inverse of d(x, y)/d(r, c).
    inv = (
        np.stack([np.stack([jac[..., 1, 1], -jac[..., 0, 1]], -1), np.stack([-jac[..., 1, 0], jac[..., 0, 0]], -1)], -2)
        / det[..., None, None]
    )
    out = np.zeros((len(fields), count))
    for i, f in enumerate(fields):
        df_r, df_c = np.gradient(f[..., :2], axis=(0, 1))
        # d f_x / d x and d f_y / d y through the chain rule.
        dfx_dx = df_r[..., 0] * inv[..., 0, 0] + df_c[..., 0] * inv[..., 1, 0]
        dfy_dy = df_r[..., 1] * inv[..., 0, 1] + df_c[..., 1] * inv[..., 1, 1]
        grid = -(dfx_dx + dfy_dy).reshape(-1)
        out[i, : face.grid_vertex_count] = grid[face.grid_source]
    return out


def smoothstep_abs(value, inner, outer):
    """1 where |value| <= inner, falling smoothly to 0 at |value| >= outer."""
    t = np.clip((np.abs(value) - inner) / (outer - inner), 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


class MicroMotion:
    """The face's degrees of freedom that no rig has: many small, local skin motions (muscle tone,
    tissue sliding over bone, a lip tightening a little) driven by the performance beside the
    controls. Real tracked meshes have them, which is why 160 PCA components keep ~99.9% of the
    variance rather than all of it; here they give the output basis an honest floor.

    `shapes` (M, V, 3) cm per unit activation: Gaussian bumps on the animated front of the face,
    mostly along the surface normal with some sliding along it, placed by the identity's seed.
    """

    def __init__(self, face, rest, front, animated, count: int = 0):
        count = count or MICRO_SHAPES
        rng = np.random.default_rng([face.seed, 0x3AC0])
        normal = np.zeros_like(rest, dtype=np.float64)
        normal[: face.grid_vertex_count] = face.base_normal[face.grid_source]
        candidates = np.flatnonzero(front & animated)
        centres = rest[rng.choice(candidates, size=count, replace=len(candidates) < count)]
        radius = rng.uniform(*MICRO_RADIUS_CM, size=count)
        normal_part = rng.choice([-1.0, 1.0], size=count) * rng.uniform(0.6, 1.0, size=count)
        slide = rng.normal(size=(count, 3)) * 0.4
        weight = front & animated
        vertex, shape, value = [], [], []
        for m in range(count):
            d2 = np.sum((rest[:, :2] - centres[m, :2]) ** 2, axis=1) + (0.5 * (rest[:, 2] - centres[m, 2])) ** 2
            g = np.exp(-0.5 * d2 / radius[m] ** 2) * weight
            near = np.flatnonzero(g > 1e-3)  # kept sparse: a dense (M, V, 3) product costs ~20 ms a frame
            tangent = slide[m] - np.sum(slide[m] * normal[near], axis=1, keepdims=True) * normal[near]
            vertex.append(near)
            shape.append(np.full(len(near), m))
            value.append(g[near, None] * (normal_part[m] * normal[near] + tangent))
        self.count = count
        self.vertex_count = len(rest)
        self._vertex = np.concatenate(vertex)
        self._shape = np.concatenate(shape)
        self._value = np.concatenate(value)

    def displacement(self, activations) -> np.ndarray:
        """(V, 3) cm displacement for (count,) activations."""
        a = np.asarray(activations, dtype=np.float64).reshape(-1)
        if a.shape != (self.count,):
            raise ValueError(f"micro-motion activations must have {self.count} values, got {a.shape}")
        scaled = self._value * a[self._shape, None]
        return np.stack(
            [np.bincount(self._vertex, weights=scaled[:, k], minlength=self.vertex_count) for k in range(3)], axis=1
        )
