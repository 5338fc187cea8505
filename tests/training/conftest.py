"""Small in-memory face data for the training tests: a curved grid "face" with regions and a mask."""

import types

import numpy as np
import pytest


def grid_face(rows: int = 20, cols: int = 25):
    u, v = np.meshgrid(np.linspace(-1, 1, cols), np.linspace(-1, 1, rows))
    vertices = np.stack([u.ravel() * 6, v.ravel() * 8, 3 * np.cos(u.ravel() * 1.2)], 1).astype(np.float32)
    idx = np.arange(rows * cols).reshape(rows, cols)
    triangles = np.concatenate([
        np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()], 1),
        np.stack([idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)]).astype(np.int32)
    y = vertices[:, 1]
    regions = {"mouth": np.flatnonzero(y < -4), "eyes": np.flatnonzero((y > 1) & (y < 4)),
               "brows": np.flatnonzero(y >= 4)}
    regions["rest"] = np.setdiff1d(np.arange(len(vertices)), np.concatenate(list(regions.values())))
    mask = np.ones(len(vertices), bool)
    mask[:cols] = False  # the top row is the (static) scalp edge
    return types.SimpleNamespace(vertices=vertices, triangles=triangles, mask=mask, regions=regions)


@pytest.fixture
def face():
    return grid_face()
