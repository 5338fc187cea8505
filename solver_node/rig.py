"""The solver's rig output: the weights of the model's blend-shape rig per solved frame, filtered.

    rig = RigOutput.from_card(card, weight_filter=FilterSettings.parse("default", WEIGHT_DEFAULTS))
    weights = rig.weights(vertices, t_s)      # (V, 3) -> (N,) float32, each inside its target's range

Online and batch both go through this class, so a take solved offline gets the weights a live session
would have sent for the same frames. The solve is formats.rigsolve with the settings the card carries;
the One Euro filter (solver_node.filtering) runs per target with its region's group, and its output is
clipped back into the ranges. Must never import torch.
"""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np

from formats.rigsolve import RigSolve, SolveSettings, vertex_weights
from protocol.header import Header
from protocol.model_card import ModelCard
from protocol.rig import Rig
from protocol.timecode import Timecode
from solver_node.filtering import (
    VERTEX_DEFAULTS,
    WEIGHT_DEFAULTS,
    FilterSettings,
    OneEuro,
    region_group,
    vertex_groups,
)

DEFAULT_WEIGHT_FILTER = FilterSettings(dict(WEIGHT_DEFAULTS))
NO_FILTER = FilterSettings(None)


class RigOutput:
    def __init__(self, rig: Rig, solve: RigSolve, settings: SolveSettings, weight_filter: FilterSettings = NO_FILTER):
        self.rig = rig
        self.solve = solve
        self.settings = settings
        self.weight_filter = weight_filter
        self._filter = (
            OneEuro.for_channels(weight_filter, [region_group(t.region) for t in rig.targets])
            if weight_filter.enabled
            else None
        )

    @classmethod
    def from_card(cls, card: ModelCard, weight_filter: FilterSettings = NO_FILTER) -> RigOutput | None:
        """None when the model has no rig."""
        if card.rig is None:
            return None
        settings = SolveSettings.from_dict(card.rig_solve)
        ranges = np.array([t.range for t in card.rig.targets], dtype=np.float64)
        weights = vertex_weights(card.vertex_count, card.mask, card.regions, settings.region_weights)
        solve = RigSolve(card.rig_deltas, ranges, card.rest, weights, settings.regularization)
        return cls(card.rig, solve, settings, weight_filter)

    def raw(self, vertices: np.ndarray) -> np.ndarray:
        return self.solve.solve(vertices)

    def weights(self, vertices: np.ndarray, t_s: float) -> np.ndarray:
        weights = self.solve.solve(vertices)
        if self._filter is None:
            return weights
        return np.clip(self._filter(weights, t_s), self.solve.low, self.solve.high).astype(np.float32)

    def weights_many(self, vertices: np.ndarray, times_s: np.ndarray) -> np.ndarray:
        """(T, V, 3) frames at times_s -> (T, N): the same as weights() called in order from a fresh start."""
        return self.filter_many(self.solve.solve_many(vertices), times_s)

    def filter_many(self, weights: np.ndarray, times_s: np.ndarray) -> np.ndarray:
        """Raw (T, N) weights through a fresh copy of the filter (the online one keeps its state)."""
        if self._filter is None:
            return weights
        filtered = OneEuro(self._filter.min_cutoff_hz, self._filter.beta).run(weights, times_s)
        return np.clip(filtered, self.solve.low, self.solve.high).astype(np.float32)

    def reset(self) -> None:
        if self._filter is not None:
            self._filter.reset()

    def describe_meta(self) -> dict[str, str]:
        """What describe's meta reports about the rig output (strings, as meta holds)."""
        return {"rig_filter": self.weight_filter.text(), "rig_solve": json.dumps(self.settings.to_dict())}


def vertex_filter(card: ModelCard, settings: FilterSettings) -> OneEuro | None:
    """A One Euro filter over the model's vertices by region group, or None when off (the default)."""
    if not settings.enabled:
        return None
    return OneEuro.for_channels(settings, vertex_groups(card.vertex_count, card.regions))


def parse_weight_filter(text: str) -> FilterSettings:
    return FilterSettings.parse(text, WEIGHT_DEFAULTS, "--rig-filter")


def parse_vertex_filter(text: str) -> FilterSettings:
    return FilterSettings.parse(text, VERTEX_DEFAULTS, "--vertex-filter")


def frame_time_s(header: Header) -> float:
    """A frame's time for the filters: its timecode at its rate where it has one (exact, and the same
    in a take played back later), else its capture clock."""
    tc = header.timecode
    if tc is not None:
        return float(tc.to_frame_count() * tc.rate_den / tc.rate_num)
    return header.t_capture_ns / 1e9


def rate_of(fps: float) -> tuple[int, int]:
    """(numerator, denominator) of a footage rate: the NTSC rates as n*1000/1001, others as a short fraction."""
    for nominal in (24, 30, 48, 60, 120):
        if abs(fps - nominal * 1000 / 1001) < 5e-3:
            return nominal * 1000, 1001
    rate = Fraction(fps).limit_denominator(1000)
    return rate.numerator, rate.denominator


def timecodes(count: int, fps: float, start: Timecode | None = None) -> list[Timecode]:
    """One timecode per frame from `start` (00:00:00:00 at the footage's rate when the input has none)."""
    if start is None:
        num, den = rate_of(fps)
        return [Timecode.from_frame_count(i, num, den) for i in range(count)]
    first = start.to_frame_count()
    return [
        Timecode.from_frame_count(first + i, start.rate_num, start.rate_den, start.drop_frame) for i in range(count)
    ]
