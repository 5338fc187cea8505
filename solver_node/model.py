"""Load and check a model.onnx, run it on a backend (solver_node.backends), and solve images.

Online and batch mode both solve through `SolverModel`; the inference library behind it is a backend.
It must never import torch (the node runs on machines without it) and never alter the model file.
"""

import logging
import time
from pathlib import Path

import numpy as np

from common.ownership import sha256_file
from formats.model_file import card_from_metadata, read_card
from protocol import topology_hash
from protocol.model_card import PREFIX, ModelCard, ModelCardError
from solver_node.backends import LoadOptions, TensorInfo, open_backend
from solver_node.backends.base import INPUT_NAME, OUTPUT_COEFFS, OUTPUT_VERTICES, ModelError
from solver_node.backends.ort import (
    PROVIDER_NAMES,
    PROVIDER_ORDER,
    OrtBackend,
    SessionTuning,
    physical_core_count,
    provider_entries,
    resolve_providers,
)

log = logging.getLogger("solver_node.model")

# The backends own the session; these names stay importable from here for the code and tests that use them.
__all__ = [
    "INPUT_NAME",
    "OUTPUT_COEFFS",
    "OUTPUT_VERTICES",
    "PROVIDER_NAMES",
    "PROVIDER_ORDER",
    "ModelError",
    "SessionTuning",
    "SolverModel",
    "physical_core_count",
    "provider_entries",
    "resolve_providers",
]


class SolverModel:
    """A checked model.onnx and the backend that runs it (provider "cpu"/"cuda"/"tensorrt"/"auto": onnxruntime,
    "openvino": OpenVINO; precision None = what the file is, fp32 or int8 with int8_path).

    `solve(images)` takes (N, H, W) or (N, 1, H, W) uint8 images already preprocessed to card.input_hw and
    returns (vertices (N, V, 3) f32 cm, coeffs (N, K) f32).
    """

    def __init__(
        self,
        path,
        *,
        provider: str = "auto",
        expected_topology: str | None = None,
        expected_vertex_count: int | None = None,
        tuning: SessionTuning | None = None,
        int8_path=None,
        precision: str | None = None,
    ):
        self.path = Path(path)
        run_path = self.path if int8_path is None else Path(int8_path)
        self.tuning = tuning or SessionTuning()
        if not run_path.is_file():
            raise ModelError(f"{run_path}: no such model file")
        if precision is None:
            precision = "fp32" if int8_path is None else "int8"
        options = LoadOptions(threads=self.tuning.intra_op_threads, spin=self.tuning.spin)
        self.backend = open_backend(provider, precision, run_path, options, tuning=self.tuning)
        try:
            meta = self.backend.metadata() if isinstance(self.backend, OrtBackend) else None
            run_card = read_card(run_path) if meta is None else card_from_metadata(meta, run_path)
            self.card = run_card if int8_path is None else read_card(self.path)
        except ModelCardError as error:  # the file's own message: what is missing or wrong, and where
            raise ModelError(str(error)) from None
        check_card(self.card, self.path, expected_topology, expected_vertex_count)
        if int8_path is not None:
            check_int8_identity(run_card, self.card, run_path, self.path)
        self.run_path = run_path
        self.quantization = run_card.quantization
        self.provider = self.backend.provider
        self.precision = self.backend.precision
        check_graph(*self.backend.signature(), self.card, run_path)
        self.input_hw = tuple(self.card.input_hw)
        self.coeff_count = int(self.card.basis.shape[0])
        self.warmed_batches: set[int] = set()
        self.choice = None  # solver_node.autoselect.Choice when the backend was chosen by measurement

    def solve(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        batch = self._as_input(images)
        return self.backend.run(batch)

    def _as_input(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.dtype != np.uint8:
            raise ModelError(f"{self.path}: input images must be uint8, got {images.dtype}")
        if images.ndim == 3:
            images = images[:, None]
        h, w = self.input_hw
        if images.ndim != 4 or images.shape[1:] != (1, h, w):
            raise ModelError(
                f"{self.path}: input images must be (N, {h}, {w}) or (N, 1, {h}, {w}) "
                f"(facecap.input_hw), got {images.shape}"
            )
        return np.ascontiguousarray(images)

    def warm_up(self, batch_sizes=(1,), repeats: int = 2) -> None:
        """Run each batch size before timing or serving: the first run at a size pays for memory-arena growth
        and page faults (measured: half the throughput at large batches), which must not hit a live frame."""
        h, w = self.input_hw
        for n in sorted(set(int(b) for b in batch_sizes)):
            images = np.full((n, 1, h, w), 128, np.uint8)
            for _ in range(repeats):
                self.solve(images)
            self.warmed_batches.add(n)

    def frames_per_second(self, batch: int, seconds: float = 0.5, min_runs: int = 2) -> float:
        """Throughput of the bare session at one batch size (warms that size up first)."""
        if batch not in self.warmed_batches:
            self.warm_up([batch])
        h, w = self.input_hw
        images = np.random.default_rng(0).integers(0, 256, (batch, 1, h, w), dtype=np.uint8)
        runs, start = 0, time.perf_counter()
        while runs < min_runs or time.perf_counter() - start < seconds:
            self.solve(images)
            runs += 1
        return runs * batch / (time.perf_counter() - start)

    def choose_batch_size(self, candidates=(1, 4, 8, 16, 32), seconds: float = 0.3) -> int:
        """The candidate with the best measured frames/s; a smaller one wins unless a larger is 3% faster."""
        best, best_fps = None, 0.0
        for n in sorted(candidates):
            fps = self.frames_per_second(n, seconds)
            log.info("batch %d: %.1f frames/s", n, fps)
            if best is None or fps > best_fps * 1.03:
                best, best_fps = n, fps
        return best

    def stats_fields(self) -> dict:
        """What runs the model, for the node's `stats`: backend, precision, and how they were chosen."""
        return {
            "backend": self.backend.name,
            "precision": self.precision,
            "backend_choice": self.choice.summary() if self.choice is not None else "forced",
        }

    def describe(self) -> str:
        return (
            f"{self.run_path.name} ({self.quantization}, {self.backend.label()}) on {self.provider}, "
            f"input {self.input_hw[0]}x{self.input_hw[1]}, {self.card.vertex_count} vertices, "
            f"topology {self.card.topology_hash}"
        )


def int8_sibling(model_path: Path) -> Path:
    """Where `trainer calibrate` puts the int8 model of a run: model.onnx -> model_int8.onnx."""
    return model_path.with_name(f"{model_path.stem}_int8{model_path.suffix}")


def choose_int8_model(model_path: Path, int8_path: Path | None, precision: str, provider: str) -> Path | None:
    """The int8 model to run, or None for fp32. precision "auto" takes a calibrated sibling only where the CPU
    provider runs it (static QDQ int8 is the CPU's fast path; GPU providers get their speed from fp32/fp16)."""
    if precision in ("fp32", "fp16", "bf16"):
        if int8_path is not None:
            raise ModelError(f"{int8_path}: an int8 model was given but --precision is {precision}")
        return None
    if int8_path is not None:
        return int8_path
    sibling = int8_sibling(model_path)
    if precision == "int8":
        if not sibling.is_file():
            raise ModelError(
                f"{model_path}: --precision int8 but no int8 model given and {sibling.name} does not "
                f"exist beside it (make one with `trainer calibrate RUN_DIR`)"
            )
        return sibling
    on_cpu = provider == "openvino" or resolve_providers(provider)[0] == PROVIDER_NAMES["cpu"]
    return sibling if sibling.is_file() and on_cpu else None


def check_int8_identity(int8_card: ModelCard, card: ModelCard, int8_path: Path, float_path: Path) -> None:
    """The int8 model must be calibrated from this very float model, not merely one of the same shape: another
    actor's or another seed's network has the same topology and sizes but other weights."""
    if (int8_card.topology_hash, int8_card.vertex_count, tuple(int8_card.input_hw)) != (
        card.topology_hash,
        card.vertex_count,
        tuple(card.input_hw),
    ):
        raise ModelError(
            f"{int8_path}: int8 model does not match {float_path} (topology "
            f"{int8_card.topology_hash} vs {card.topology_hash}, vertices "
            f"{int8_card.vertex_count} vs {card.vertex_count}, input "
            f"{int8_card.input_hw} vs {card.input_hw}); calibrate it from the same run"
        )
    recorded_sha = int8_card.extra.get("float_model_sha256")
    recorded_id = int8_card.extra.get("float_model_id")
    if recorded_sha is not None:
        actual = sha256_file(float_path)
        if recorded_sha != actual:
            raise ModelError(
                f"{int8_path}: calibrated from a float model with sha256 {recorded_sha[:12]} "
                f"({recorded_id or 'unnamed'}, actor {int8_card.actor!r}), but {float_path} has sha256 {actual[:12]} "
                f"({card.model_id}, actor {card.actor!r}); run `trainer calibrate` on this model's run"
            )
        return
    same_head = np.array_equal(int8_card.basis, card.basis) and np.array_equal(int8_card.mean, card.mean)
    if recorded_id != card.model_id or int8_card.actor != card.actor or not same_head:
        raise ModelError(
            f"{int8_path}: calibrated from {recorded_id or 'an unrecorded model'} (actor {int8_card.actor!r}), "
            f"not from {float_path} ({card.model_id}, actor {card.actor!r}); run `trainer calibrate` on its run"
        )


def check_card(card: ModelCard, path: Path, expected_topology: str | None, expected_vertex_count: int | None):
    computed = topology_hash(card.vertex_count, card.triangles)
    if computed != card.topology_hash:
        raise ModelError(
            f"{path}: metadata {PREFIX}topology_hash is {card.topology_hash} but the triangles in "
            f"{PREFIX}triangles hash to {computed}; the model file is inconsistent, re-export it"
        )
    if expected_topology is not None and expected_topology != card.topology_hash:
        raise ModelError(
            f"{path}: topology hash {card.topology_hash} ({PREFIX}topology_hash) does not match the "
            f"expected {expected_topology}; this model is for a different mesh"
        )
    if expected_vertex_count is not None and expected_vertex_count != card.vertex_count:
        raise ModelError(
            f"{path}: {card.vertex_count} vertices ({PREFIX}vertex_count), expected {expected_vertex_count}"
        )
    if len(card.input_hw) != 2 or min(card.input_hw) < 8:
        raise ModelError(f"{path}: metadata {PREFIX}input_hw {card.input_hw} is not a usable rows,columns size")


def check_graph(inputs: list[TensorInfo], outputs: list[TensorInfo], card: ModelCard, path: Path) -> None:
    """The graph's tensors must agree with the card: input image (N,1,H,W) uint8, vertices (N,V,3), coeffs (N,K)."""
    inputs = {i.name: i for i in inputs}
    outputs = {o.name: o for o in outputs}
    if INPUT_NAME not in inputs or len(inputs) != 1:
        raise ModelError(f"{path}: expected exactly one input named {INPUT_NAME!r}, found {sorted(inputs)}")
    image = inputs[INPUT_NAME]
    if image.type != "tensor(uint8)":
        raise ModelError(f"{path}: input {INPUT_NAME!r} has type {image.type}, expected tensor(uint8)")
    h, w = card.input_hw
    _check_dims(path, f"input {INPUT_NAME!r}", image.shape, [None, 1, h, w], f"(N, 1, {h}, {w}) from {PREFIX}input_hw")
    for name in (OUTPUT_VERTICES, OUTPUT_COEFFS):
        if name not in outputs:
            raise ModelError(f"{path}: output {name!r} missing; outputs are {sorted(outputs)}")
    _check_dims(
        path,
        f"output {OUTPUT_VERTICES!r}",
        outputs[OUTPUT_VERTICES].shape,
        [None, card.vertex_count, 3],
        f"(N, {card.vertex_count}, 3) from {PREFIX}vertex_count",
    )
    k = card.basis.shape[0]
    _check_dims(
        path,
        f"output {OUTPUT_COEFFS!r}",
        outputs[OUTPUT_COEFFS].shape,
        [None, k],
        f"(N, {k}) from the rows of {PREFIX}basis",
    )


def _check_dims(path, what, actual, expected, explain):
    if len(actual) != len(expected):
        raise ModelError(f"{path}: {what} has shape {actual}, expected {explain}")
    for got, want in zip(actual, expected, strict=True):
        # Symbolic (str) or unknown (None) dims are checked at run time instead.
        if want is not None and isinstance(got, int) and got != want:
            raise ModelError(f"{path}: {what} has shape {actual}, expected {explain}")
