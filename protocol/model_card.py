"""The model artifact's metadata contract: what `trainer export` writes into model.onnx metadata_props
and what `solver-node` reads back (via onnxruntime's custom_metadata_map; no onnx package needed).

Kept in `protocol` because it is a format shared across processes, like the wire protocol: the trainer
writes it, the solver reads it, neither imports the other. Arrays are stored as JSON
{"dtype", "shape", "b64"} using the wire dtype names of protocol.arrays.
"""

import base64
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.errors import FacecapError
from protocol.arrays import WIRE_DTYPES, wire_dtype_name
from protocol.errors import ProtocolError
from protocol.rig import Rig, rig_from_wire, rig_to_wire

FORMAT_VERSION = 1
PREFIX = "facecap."


class ModelCardError(FacecapError, ValueError):
    """model.onnx metadata missing or malformed; the message names the file and the key."""


@dataclass
class ModelCard:
    actor: str
    model_id: str
    crop: tuple[int, int, int, int]  # x, y, w, h in source pixels
    source_size: tuple[int, int]  # w, h
    input_hw: tuple[int, int]  # rows, columns the network takes
    vertex_count: int
    topology_hash: str
    units: str
    triangles: np.ndarray  # F x 3 u32
    rest: np.ndarray  # V x 3 f32
    mask: np.ndarray  # V u8 (1 = animated)
    basis: np.ndarray  # K x 3V f32, the output layer's weights
    mean: np.ndarray  # 3V f32, the output layer's bias
    coeff_mean: np.ndarray  # K f32, mean of training-frame coefficients
    coeff_cov: np.ndarray  # K x K f32, their covariance (for the out-of-distribution confidence)
    confidence_threshold: float  # calibrated on validation shots; above = warn
    regions: dict[str, np.ndarray] = field(default_factory=dict)  # name -> u32 vertex indices
    train_rmse_mm: float = float("nan")
    val_rmse_mm: float = float("nan")
    whitening_mean: float = 0.0  # informational: already baked into the graph
    whitening_std: float = 1.0
    quantization: str = "fp32"  # "fp32" | "int8-qdq"
    format_version: int = FORMAT_VERSION
    extra: dict[str, str] = field(default_factory=dict)
    # The blend-shape rig (optional; absent in models of actors without rig/): the targets as deltas from
    # rest, and how the solver fits their weights (formats.rigsolve.SolveSettings as a dict).
    rig: Rig | None = None
    rig_deltas: np.ndarray | None = None  # N x V x 3 f32 cm, target minus rest, in rig order
    rig_solve: dict = field(default_factory=dict)

    _ARRAYS = ("triangles", "rest", "mask", "basis", "mean", "coeff_mean", "coeff_cov")
    _FLOATS = ("confidence_threshold", "train_rmse_mm", "val_rmse_mm", "whitening_mean", "whitening_std")

    def to_metadata(self) -> dict[str, str]:
        meta = {
            PREFIX + "format_version": str(self.format_version),
            PREFIX + "actor": self.actor,
            PREFIX + "model_id": self.model_id,
            PREFIX + "crop": ",".join(map(str, self.crop)),
            PREFIX + "source_size": ",".join(map(str, self.source_size)),
            PREFIX + "input_hw": ",".join(map(str, self.input_hw)),
            PREFIX + "vertex_count": str(self.vertex_count),
            PREFIX + "topology_hash": self.topology_hash,
            PREFIX + "units": self.units,
            PREFIX + "quantization": self.quantization,
            PREFIX + "regions": json.dumps({k: _array_to_json(np.asarray(v, "<u4")) for k, v in self.regions.items()}),
        }
        for name in self._FLOATS:
            meta[PREFIX + name] = repr(float(getattr(self, name)))
        for name in self._ARRAYS:
            meta[PREFIX + name] = json.dumps(_array_to_json(getattr(self, name)))
        for key, value in self.extra.items():
            meta[PREFIX + "extra." + key] = value
        if self.rig is not None:
            meta[PREFIX + "rig"] = json.dumps({**rig_to_wire(self.rig), "solve": self.rig_solve})
            meta[PREFIX + "rig_deltas"] = json.dumps(_array_to_json(np.asarray(self.rig_deltas, np.float32)))
        return meta

    @classmethod
    def from_metadata(cls, meta: dict[str, str], source: str = "model.onnx") -> "ModelCard":
        def need(key):
            if PREFIX + key not in meta:
                raise ModelCardError(
                    f"{source}: metadata key {PREFIX + key!r} missing; was this model made by `trainer export`?"
                )
            return meta[PREFIX + key]

        def ints(key, n):
            try:
                values = tuple(int(v) for v in need(key).split(","))
            except ValueError:
                values = ()
            if len(values) != n:
                raise ModelCardError(
                    f"{source}: metadata {PREFIX + key!r} must be {n} comma-separated integers, "
                    f"got {meta[PREFIX + key]!r}"
                )
            return values

        version = ints("format_version", 1)[0]
        if version != FORMAT_VERSION:
            raise ModelCardError(
                f"{source}: model format version {version}; this solver reads version "
                f"{FORMAT_VERSION} (re-export the run with this release's `trainer export`)"
            )
        arrays: dict[str, Any] = {name: _array_from_json(need(name), source, PREFIX + name) for name in cls._ARRAYS}
        floats: dict[str, Any] = {}
        for name in cls._FLOATS:
            try:
                floats[name] = float(need(name))
            except ValueError:
                raise ModelCardError(f"{source}: metadata {PREFIX + name!r} must be a number") from None
        try:
            regions = {
                k: _array_from_json(v, source, f"{PREFIX}regions.{k}")
                for k, v in json.loads(meta.get(PREFIX + "regions", "{}")).items()
            }
        except (json.JSONDecodeError, AttributeError):
            raise ModelCardError(f"{source}: metadata {PREFIX}regions is not a JSON map") from None
        card = cls(
            actor=need("actor"),
            model_id=need("model_id"),
            crop=ints("crop", 4),
            source_size=ints("source_size", 2),
            input_hw=ints("input_hw", 2),
            vertex_count=ints("vertex_count", 1)[0],
            topology_hash=need("topology_hash"),
            units=need("units"),
            regions=regions,
            quantization=meta.get(PREFIX + "quantization", "fp32"),
            format_version=version,
            extra={k[len(PREFIX + "extra.") :]: v for k, v in meta.items() if k.startswith(PREFIX + "extra.")},
            **_rig_from_metadata(meta, source),
            **arrays,
            **floats,
        )
        card.validate(source)
        return card

    def validate(self, source: str = "model.onnx") -> None:
        v, k = self.vertex_count, self.basis.shape[0] if self.basis.ndim == 2 else -1
        checks = [
            ("rest", self.rest.shape == (v, 3), f"({v}, 3)"),
            ("mask", self.mask.shape == (v,), f"({v},)"),
            ("triangles", self.triangles.ndim == 2 and self.triangles.shape[1] == 3, "(F, 3)"),
            ("basis", self.basis.ndim == 2 and self.basis.shape[1] == 3 * v, f"(K, {3 * v})"),
            ("mean", self.mean.shape == (3 * v,), f"({3 * v},)"),
            ("coeff_mean", self.coeff_mean.shape == (k,), f"({k},)"),
            ("coeff_cov", self.coeff_cov.shape == (k, k), f"({k}, {k})"),
        ]
        for name, ok, expected in checks:
            if not ok:
                raise ModelCardError(
                    f"{source}: metadata {PREFIX + name} has shape {getattr(self, name).shape}, expected {expected}"
                )
        if self.rig is not None:
            n = len(self.rig.targets)
            deltas = self.rig_deltas
            if deltas is None or deltas.shape != (n, v, 3):
                shape = None if deltas is None else deltas.shape
                raise ModelCardError(
                    f"{source}: metadata {PREFIX}rig_deltas has shape {shape}, expected ({n}, {v}, 3): one delta per "
                    f"vertex for each of the {n} targets of {PREFIX}rig"
                )
            if not np.all(np.isfinite(deltas)):
                target = self.rig.targets[int(np.flatnonzero(~np.isfinite(deltas).reshape(n, -1).all(axis=1))[0])]
                raise ModelCardError(f"{source}: metadata {PREFIX}rig_deltas of target {target.name!r} is not finite")
        if self.triangles.size and int(self.triangles.max()) >= v:
            raise ModelCardError(
                f"{source}: metadata {PREFIX}triangles indexes vertex {int(self.triangles.max())} "
                f"but vertex_count is {v}"
            )


def _rig_from_metadata(meta: dict[str, str], source: str) -> dict:
    """The card's rig fields from metadata: none at all, or a rig that the wire rules accept."""
    if PREFIX + "rig" not in meta:
        return {}
    key = PREFIX + "rig"
    try:
        obj = json.loads(meta[key])
    except json.JSONDecodeError:
        raise ModelCardError(f"{source}: metadata {key} is not JSON") from None
    try:
        rig = rig_from_wire(obj, "rig")
    except ProtocolError as error:  # names the field: rig.targets.name for clashing names, and so on
        raise ModelCardError(f"{source}: metadata {key}: {error}") from None
    if PREFIX + "rig_deltas" not in meta:
        raise ModelCardError(f"{source}: metadata {key} is present but {PREFIX}rig_deltas (the targets) is missing")
    deltas = _array_from_json(meta[PREFIX + "rig_deltas"], source, PREFIX + "rig_deltas")
    solve = obj.get("solve", {}) if isinstance(obj, dict) else {}
    return {"rig": rig, "rig_deltas": deltas, "rig_solve": solve if isinstance(solve, dict) else {}}


def _array_to_json(array) -> dict:
    array = np.asarray(array)
    name = wire_dtype_name(array.dtype)
    data = np.ascontiguousarray(array, dtype=WIRE_DTYPES[name]).tobytes()
    return {"dtype": name, "shape": list(array.shape), "b64": base64.b64encode(data).decode("ascii")}


def _array_from_json(text_or_obj, source: str, key: str) -> np.ndarray:
    try:
        obj = json.loads(text_or_obj) if isinstance(text_or_obj, str) else text_or_obj
        dtype = WIRE_DTYPES[obj["dtype"]]
        shape = [int(d) for d in obj["shape"]]
        data = base64.b64decode(obj["b64"], validate=True)
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    except Exception as error:
        raise ModelCardError(
            f"{source}: metadata {key!r} is not a valid array ({type(error).__name__}: {error})"
        ) from None
