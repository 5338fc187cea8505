"""The model file: the ModelCard (protocol.model_card) that `trainer export` writes into model.onnx's
metadata, read back through onnxruntime (no onnx package needed, so the live nodes can read it).

    card = read_card("runs/00003-anna-quick/model.onnx")      # ModelFileError / ModelCardError
    images = read_check_frames("runs/00003-anna-quick/model.onnx", card.input_hw)   # or None

Check frames (`model_frames.npy` beside `model.onnx`): a few held-out preprocessed input images, uint8
(N, H, W), that `trainer export` writes so the solver can compare a faster precision against fp32 on real
pictures before it takes it (solver_node.autoselect).

Must never run the network: the session is built with every graph optimisation off, only to reach
the metadata.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from common.atomic import atomic_write
from formats.cvfiles import is_utf8
from protocol.model_card import FORMAT_VERSION, PREFIX, ModelCard, ModelCardError


class ModelFileError(ModelCardError):
    """The file is missing, not an ONNX model onnxruntime can load, or not a facecap model."""


def onnx_source(path) -> str | bytes:
    """What onnxruntime.InferenceSession is given for a model file: its path, or its bytes where the path is not
    UTF-8 (onnxruntime's binding refuses such a str with a TypeError; a model has no external data here)."""
    return str(path) if is_utf8(path) else Path(path).read_bytes()


def read_card(path) -> ModelCard:
    """The ModelCard in a model file's metadata; every error names the file and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    try:
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        options.log_severity_level = 3
        session = ort.InferenceSession(onnx_source(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own exception types for bad files
        raise ModelFileError(f"{path}: not a loadable ONNX model ({type(error).__name__}: {error})") from None
    return card_from_session(session, path)


def card_from_session(session: ort.InferenceSession, path) -> ModelCard:
    """The ModelCard of a session already built (the solver's), checked as read_card checks it."""
    return card_from_metadata(session.get_modelmeta().custom_metadata_map, path)


def card_from_metadata(meta: dict[str, str], path) -> ModelCard:
    if PREFIX + "format_version" not in meta:
        raise ModelFileError(
            f"{path}: metadata key {PREFIX}format_version missing; this is not a facecap model "
            f"(export it with `trainer export`, which writes format version {FORMAT_VERSION})"
        )
    return ModelCard.from_metadata(meta, str(path))


def check_frames_path(model_path) -> Path:
    """model.onnx -> model_frames.npy (the int8 sibling model_int8.onnx shares the fp32 model's frames)."""
    model_path = Path(model_path)
    return model_path.with_name(f"{model_path.stem}_frames.npy")


def write_check_frames(model_path, images: np.ndarray) -> Path:
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 3:
        raise ValueError(f"check frames must be uint8 (N, H, W), got {images.dtype} {images.shape}")
    path = check_frames_path(model_path)
    with atomic_write(path) as fh:
        np.save(fh, np.ascontiguousarray(images), allow_pickle=False)
    return path


def read_check_frames(model_path, input_hw) -> np.ndarray | None:
    """The model's check frames, or None where there are none; a file of the wrong shape is an error."""
    path = check_frames_path(model_path)
    if not path.is_file():
        return None
    try:
        images = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise ModelFileError(f"{path}: not a readable .npy of check frames ({error})") from None
    h, w = input_hw
    if images.dtype != np.uint8 or images.ndim != 3 or images.shape[1:] != (h, w) or len(images) == 0:
        raise ModelFileError(
            f"{path}: check frames are {images.dtype} {images.shape}, expected uint8 (N, {h}, {w}) "
            f"(the model's input_hw); re-export the model"
        )
    return images
