"""The one interface every inference library sits behind: load a model file, run a batch, say what ran it.

A backend runs one ONNX file (fp32 model.onnx or the QDQ int8 model_int8.onnx) at one precision and reports
the provider that actually executes it, read back from the library after loading (not the one asked for).
It must never check the model card (SolverModel does that once for every backend) or alter the file.
"""

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import FacecapError

INPUT_NAME = "image"
OUTPUT_VERTICES = "vertices"
OUTPUT_COEFFS = "coeffs"
PRECISIONS = ("fp32", "fp16", "bf16", "int8")


class ModelError(FacecapError, ValueError):
    """The model file cannot be used (here, or at all); the message names the file, the key or tensor, and what
    was expected."""


@dataclass(frozen=True)
class TensorInfo:
    """Name, onnxruntime-style type string ("tensor(uint8)") and shape (int, or None/str where dynamic)."""

    name: str
    type: str
    shape: list


@dataclass
class LoadOptions:
    """What every backend is asked for. threads 0 = the physical core count (solver_node.model decides)."""

    threads: int = 0
    spin: bool = False
    max_batch: int = 256  # the largest batch a static-shape engine (TensorRT) must cover


class Backend(ABC):
    """Loaded by the constructor; `run` takes a contiguous (N, 1, H, W) uint8 batch."""

    name: str = ""  # "onnxruntime" | "openvino"

    def __init__(self, path: Path, precision: str, options: LoadOptions):
        self.path = Path(path)
        self.precision = precision
        self.options = options

    @property
    @abstractmethod
    def provider(self) -> str:
        """The device/provider that executes the graph, as the library reports it after loading."""

    @abstractmethod
    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (N, V, 3) float32 cm, coeffs (N, K) float32)."""

    @abstractmethod
    def signature(self) -> tuple[list[TensorInfo], list[TensorInfo]]:
        """(inputs, outputs) of the graph as loaded, for SolverModel's check against the card."""

    def label(self) -> str:
        return f"{self.name}/{self.precision}"
