"""The One Euro filter (Casiez, Roussel and Vogel, CHI 2012) over many channels at once, with per-region settings.

    settings = FilterSettings.parse("eyes=4:0.8,mouth=2:0.4,rest=1:0.2")   # or "default", "off"
    smooth = OneEuro(settings.per_channel(groups))                          # groups: one name per channel
    y = smooth(x, t_s)                                                      # causal: x at time t_s only

Per channel, an exponential low-pass whose cut-off rises with the channel's (itself low-passed) speed:
cutoff = min_cutoff + beta * |dx/dt|. Slow motion is smoothed hard (jitter goes), fast motion passes
with little lag (a blink stays a blink). Three groups with their own settings, because eyelids and brows
move much faster than a jaw and are judged differently: "eyes" (eyes, brows), "mouth" (mouth, jaw) and
"rest". Vectorised numpy; never looks ahead, so online and batch give the same output for the same
input and times. Must never allocate per channel per frame in Python loops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.errors import FacecapError

GROUPS = ("eyes", "mouth", "rest")
REGION_GROUPS = {"eyes": "eyes", "brows": "eyes", "mouth": "mouth", "jaw": "mouth"}
D_CUTOFF_HZ = 1.0  # the speed estimate's own low-pass, as the filter's authors recommend
RESET_GAP_S = 1.0  # a gap longer than this (a restart, a paused take) starts the filter afresh


class FilterSettingsError(FacecapError, ValueError):
    """A filter setting that cannot be parsed; the message names the option and the expected form."""


@dataclass(frozen=True)
class GroupSettings:
    min_cutoff_hz: float
    beta: float  # cut-off added per unit of speed (units of the channel per second)

    def text(self) -> str:
        return f"{self.min_cutoff_hz:g}:{self.beta:g}"


# Weights: the eyes' group keeps a 0.1 s blink (measured by `python -m bench rig`: lag and jitter table).
WEIGHT_DEFAULTS = {
    "eyes": GroupSettings(4.0, 1.0),
    "mouth": GroupSettings(2.5, 0.6),
    "rest": GroupSettings(1.5, 0.3),
}
# Vertices (cm): off unless asked for; "default" gives these.
VERTEX_DEFAULTS = {
    "eyes": GroupSettings(4.0, 2.0),
    "mouth": GroupSettings(2.5, 1.0),
    "rest": GroupSettings(1.5, 0.5),
}


@dataclass(frozen=True)
class FilterSettings:
    """Settings per group, or none at all (off)."""

    groups: dict[str, GroupSettings] | None

    @property
    def enabled(self) -> bool:
        return self.groups is not None

    def text(self) -> str:
        """The form parse() reads back; what describe reports."""
        if self.groups is None:
            return "off"
        return ",".join(f"{name}={self.groups[name].text()}" for name in GROUPS)

    @classmethod
    def parse(cls, text: str, defaults: dict[str, GroupSettings], option: str = "--filter") -> FilterSettings:
        """ "off", "default", or GROUP=MIN_CUTOFF_HZ:BETA[,...] (groups not named keep their defaults)."""
        text = (text or "").strip()
        if text == "off":
            return cls(None)
        groups = dict(defaults)
        if text in ("", "default", "on"):
            return cls(groups)
        for item in text.split(","):
            name, _, value = item.partition("=")
            name = name.strip()
            parts = value.split(":")
            try:
                min_cutoff, beta = float(parts[0]), float(parts[1]) if len(parts) > 1 else groups[name].beta
            except (ValueError, KeyError, IndexError):
                min_cutoff = beta = float("nan")
            if name not in GROUPS or len(parts) > 2 or not (min_cutoff > 0 and math.isfinite(min_cutoff)):
                raise FilterSettingsError(
                    f"{option} {text!r}: expected off, default, or GROUP=MIN_CUTOFF_HZ:BETA with GROUP one of "
                    f"{', '.join(GROUPS)}, MIN_CUTOFF_HZ > 0 and BETA >= 0 (e.g. eyes=4:1,mouth=2.5:0.6)"
                )
            if not (beta >= 0 and math.isfinite(beta)):
                raise FilterSettingsError(f"{option} {text!r}: BETA of {name} must be finite and >= 0, got {beta}")
            groups[name] = GroupSettings(min_cutoff, beta)
        return cls(groups)

    def per_channel(self, channel_groups) -> tuple[np.ndarray, np.ndarray]:
        """(min_cutoff_hz, beta) arrays, one value per channel of the given group names."""
        if self.groups is None:
            raise ValueError("the filter is off")
        names = [name if name in self.groups else "rest" for name in channel_groups]
        return (
            np.array([self.groups[n].min_cutoff_hz for n in names], dtype=np.float64),
            np.array([self.groups[n].beta for n in names], dtype=np.float64),
        )


def region_group(region: str | None) -> str:
    return REGION_GROUPS.get(region or "", "rest")


def vertex_groups(vertex_count: int, regions: dict) -> list[str]:
    """A group per vertex from a mesh's regions (vertices in no region, or in other ones, are "rest")."""
    groups = np.full(vertex_count, "rest", dtype=object)
    for name, indices in regions.items():
        group = region_group(name)
        if group != "rest":
            groups[np.asarray(indices, dtype=np.int64)] = group
    return list(groups)


def _alpha(cutoff_hz, dt_s):
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau / dt_s)


class OneEuro:
    """A causal One Euro filter over arrays of a fixed shape; channels are along the first axis."""

    def __init__(self, min_cutoff_hz: np.ndarray, beta: np.ndarray, d_cutoff_hz: float = D_CUTOFF_HZ):
        self.min_cutoff_hz = np.asarray(min_cutoff_hz, dtype=np.float64)
        self.beta = np.asarray(beta, dtype=np.float64)
        self.d_cutoff_hz = float(d_cutoff_hz)
        self.reset()

    @classmethod
    def for_channels(cls, settings: FilterSettings, channel_groups) -> OneEuro:
        return cls(*settings.per_channel(channel_groups))

    def reset(self) -> None:
        self._x = self._dx = self._t = None

    def __call__(self, x: np.ndarray, t_s: float) -> np.ndarray:
        """The filtered value of x (float32, same shape) at time t_s (seconds, increasing)."""
        x = np.asarray(x, dtype=np.float64)
        if self._x is not None and not 0.0 < t_s - self._t <= RESET_GAP_S:
            self.reset()
        if self._x is None:
            self._x, self._dx, self._t = x.copy(), np.zeros_like(x), t_s
            return x.astype(np.float32)
        dt = t_s - self._t
        shape = (-1,) + (1,) * (x.ndim - 1)  # settings per channel, broadcast over the channel's coordinates
        speed = (x - self._x) / dt
        self._dx += _alpha(self.d_cutoff_hz, dt) * (speed - self._dx)
        cutoff = self.min_cutoff_hz.reshape(shape) + self.beta.reshape(shape) * np.abs(self._dx)
        self._x += _alpha(cutoff, dt) * (x - self._x)
        self._t = t_s
        return self._x.astype(np.float32)

    def run(self, frames: np.ndarray, times_s: np.ndarray) -> np.ndarray:
        """A whole sequence (T, ...) through the filter from a fresh start: what frame-by-frame calls give."""
        self.reset()
        return np.stack([self(frame, float(t)) for frame, t in zip(frames, times_s, strict=True)])
