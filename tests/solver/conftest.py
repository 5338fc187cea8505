"""Fixtures for the solver tests: a real small model.onnx exported by the trainer, once per session."""

from types import SimpleNamespace

import numpy as np
import pytest

INPUT_HW = (60, 80)


def grid_mesh(columns: int = 24, rows: int = 18) -> SimpleNamespace:
    """A small fixed-topology face-like sheet (a bulged grid, cm) with regions, for make_test_model."""
    xs, ys = np.meshgrid(np.linspace(-7, 7, columns), np.linspace(-9, 9, rows))
    zs = 4.0 * np.exp(-(xs**2 + ys**2) / 60.0)
    vertices = np.stack([xs, ys, zs], axis=-1).reshape(-1, 3).astype(np.float32)
    index = np.arange(rows * columns).reshape(rows, columns)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    triangles = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]).astype(
        np.int32
    )
    mask = np.ones(len(vertices), bool)
    mouth = np.flatnonzero((np.abs(vertices[:, 0]) < 3) & (vertices[:, 1] < -3)).astype(np.uint32)
    eyes = np.flatnonzero((np.abs(vertices[:, 0]) > 2) & (np.abs(vertices[:, 1] - 3) < 1.5)).astype(np.uint32)
    return SimpleNamespace(vertices=vertices, triangles=triangles, mask=mask, regions={"mouth": mouth, "eyes": eyes})


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """(path, card) of an untrained small network of the real architecture, exported to ONNX."""
    from trainer.training.export import make_test_model

    path = tmp_path_factory.mktemp("model") / "model.onnx"
    card = make_test_model(path, grid_mesh(), input_hw=INPUT_HW, seed=0)
    return path, card


@pytest.fixture(scope="session")
def model_dir(tiny_model, tmp_path_factory):
    """A run folder as `trainer export` + `trainer calibrate` leave it: model.onnx, model_int8.onnx (QDQ, calibrated
    on face-like frames) and model_frames.npy (held-out frames for the solver's precision check)."""
    import shutil

    from formats.model_file import write_check_frames
    from formats.preprocess import preprocess
    from tests.solver.helpers import face_like_frames
    from trainer.training.quantize import quantize_model

    path, card = tiny_model
    directory = tmp_path_factory.mktemp("run")
    shutil.copy(path, directory / "model.onnx")
    frames = face_like_frames(24, card.source_size)
    images = np.stack([preprocess(f, card.crop, card.input_hw) for f in frames])
    quantize_model(directory / "model.onnx", directory / "model_int8.onnx", images[:16])
    write_check_frames(directory / "model.onnx", images[16:])
    return directory
