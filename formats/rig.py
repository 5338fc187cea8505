"""An actor's blend-shape rig: `rig/` beside mesh.obj in an actor_dir (trainer/ACTOR_DIR.md, "rig/").

    rig/rig.toml       name, then one [[target]] per blend shape: name, range, arkit, region, pair,
                       and where its shape is (a key of targets.npz, or an OBJ of its own)
    rig/targets.npz    one (V, 3) float32 array of deltas (target minus rest, cm) per target name
    rig/<any>.obj      or: a target as a whole mesh on the template's topology

`read_rig` reports every problem through the actor_dir's `report(file, message, code, field_name=...)`
callback (formats.actordir), so `trainer check` lists rig problems beside the rest; `load_rig` raises
RigError with all of them. `write_rig` writes the directory through common.atomic. The wire form of the
rig (names, ranges, ARKit names, pairs, regions) is protocol.rig.Rig, which this module builds and never
redefines. Must never solve weights (formats.rigsolve does) and never modify an actor_dir it reads.
"""

from __future__ import annotations

import io
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from common.atomic import atomic_write
from common.errors import FacecapError
from formats.actordir import problem_collector
from formats.mesh import MeshError, read_obj
from formats.toml import read_toml, write_toml
from protocol import topology_hash
from protocol.rig import ARKIT_NAMES, MAX_NAME_BYTES, MAX_TARGETS, Rig, RigTarget

RIG_DIR = "rig"
RIG_TOML = "rig.toml"
TARGETS_NPZ = "targets.npz"
FORMAT_VERSION = 1
_ARKIT = frozenset(ARKIT_NAMES)
# A target whose largest vertex move is below this cannot be told apart from rest in any solve.
MIN_TARGET_MOVE_CM = 1e-4


class RigError(FacecapError, ValueError):
    """A rig/ directory (or a rig in a model) that cannot be used; the message names file and field."""

    def __init__(self, path, problems):
        self.path = Path(path)
        self.problems = list(problems)
        lines = "; ".join(str(p) for p in self.problems)
        super().__init__(f"{self.path}: {len(self.problems)} rig problem(s): {lines}")


@dataclass(frozen=True)
class ActorRig:
    """A rig on one topology: the wire description and every target's deltas from rest."""

    name: str
    rig: Rig
    deltas: np.ndarray  # (N, V, 3) float32 cm, target minus rest, in rig.targets order

    def __post_init__(self):
        deltas = np.ascontiguousarray(self.deltas, dtype=np.float32)
        if deltas.ndim != 3 or deltas.shape[0] != len(self.rig.targets) or deltas.shape[2] != 3:
            raise ValueError(f"deltas must be ({len(self.rig.targets)}, V, 3), got {deltas.shape}")
        object.__setattr__(self, "deltas", deltas)

    @property
    def names(self) -> list[str]:
        return self.rig.names

    @property
    def vertex_count(self) -> int:
        return self.deltas.shape[1]

    @property
    def ranges(self) -> np.ndarray:
        """(N, 2) float64 [min, max] per target."""
        return np.array([t.range for t in self.rig.targets], dtype=np.float64)

    def evaluate(self, rest: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Rest plus the weighted targets: (V, 3) for weights (N,), (T, V, 3) for (T, N)."""
        weights = np.asarray(weights, dtype=np.float32)
        return rest + np.tensordot(weights, self.deltas, axes=1)


def rig_dir(actor_dir) -> Path:
    return Path(actor_dir) / RIG_DIR


def has_rig(actor_dir) -> bool:
    return (rig_dir(actor_dir) / RIG_TOML).is_file()


def _number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _optional_str(entry, key, where, name, report, file) -> str | None:
    value = entry.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        report(file, f"target {name!r}: {key} must be a non-empty string, got {value!r}", "rig_field", field_name=where)
        return None
    return value


def _read_target_entries(file: str, data: dict, report) -> list[tuple[RigTarget, dict]] | None:
    entries = data.get("target")
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        report(file, "expected one or more [[target]] tables", "rig_field", field_name="target")
        return None
    if len(entries) > MAX_TARGETS:
        report(file, f"at most {MAX_TARGETS} targets, got {len(entries)}", "rig_field", field_name="target")
        return None
    out: list = []
    seen: dict = {}
    curves: dict = {}
    for index, entry in enumerate(entries):
        field = f"target[{index}]"
        name = entry.get("name")
        if not isinstance(name, str) or not name or len(name.encode("utf-8")) > MAX_NAME_BYTES:
            report(file, f"expected a name of 1-{MAX_NAME_BYTES} bytes, got {name!r}", "rig_field", field_name=field)
            continue
        if name in seen:
            report(file, f"duplicate target name {name!r} (also target[{seen[name]}])", "rig_duplicate",
                   field_name=f"{field}.name")  # fmt: skip
            continue
        seen[name] = index
        span = entry.get("range", [0.0, 1.0])
        if not (
            isinstance(span, list)
            and len(span) == 2
            and all(_number(v) and math.isfinite(v) for v in span)
            and span[0] < span[1]
        ):
            report(file, f"target {name!r}: range must be [min, max], finite numbers, min < max; got {span!r}",
                   "rig_range", field_name=f"{field}.range")  # fmt: skip
            continue
        arkit = _optional_str(entry, "arkit", f"{field}.arkit", name, report, file)
        if arkit is not None and arkit not in _ARKIT:
            report(file, f"target {name!r}: {arkit!r} is not one of the 52 ARKit curve names (protocol.ARKIT_NAMES)",
                   "rig_arkit", field_name=f"{field}.arkit")  # fmt: skip
            continue
        if arkit is not None and arkit in curves:
            report(file, f"target {name!r}: ARKit curve {arkit!r} is already target {curves[arkit]!r}",
                   "rig_arkit", field_name=f"{field}.arkit")  # fmt: skip
            continue
        if arkit is not None:
            curves[arkit] = name
        region = _optional_str(entry, "region", f"{field}.region", name, report, file)
        pair = _optional_str(entry, "pair", f"{field}.pair", name, report, file)
        target = RigTarget(name, (float(span[0]), float(span[1])), arkit, region, pair)
        out.append((target, {"index": index, "obj": entry.get("obj")}))
    by_name = {t.name: t for t, _ in out}
    for target, info in out:
        if target.pair is not None:
            partner = by_name.get(target.pair)
            if partner is None or partner is target or partner.pair != target.name:
                report(file, f"target {target.name!r}: pair {target.pair!r} must name another target that pairs back",
                       "rig_pair", field_name=f"target[{info['index']}].pair")  # fmt: skip
                return None
    return out


def read_rig(actor_dir, rest: np.ndarray, triangles: np.ndarray | None, report) -> ActorRig | None:
    """The rig of an actor_dir, or None when it has none or a problem was reported.

    rest (V, 3) is the template's rest pose (an OBJ target's delta is taken from it); triangles, when
    given, are the template's and an OBJ target must have the same topology."""
    root = Path(actor_dir)
    directory = rig_dir(root)
    toml_path = directory / RIG_TOML
    file = f"{RIG_DIR}/{RIG_TOML}"
    if not directory.exists():
        return None
    if not toml_path.is_file():
        report(file, f"missing file: a {RIG_DIR}/ directory needs {RIG_TOML} (trainer/ACTOR_DIR.md)", "missing_file")
        return None
    try:
        data = read_toml(toml_path)
    except (OSError, tomllib.TOMLDecodeError) as error:
        report(file, f"unreadable TOML: {error}", "bad_toml")
        return None
    version = data.get("format", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        report(file, f"format {version!r}: this reader knows format {FORMAT_VERSION}", "rig_field", field_name="format")
        return None
    name = data.get("name", root.name)
    if not isinstance(name, str) or not name:
        report(file, f"name must be a non-empty string, got {name!r}", "rig_field", field_name="name")
        return None
    entries = _read_target_entries(file, data, report)
    if entries is None or len(entries) != len(data["target"]):
        return None
    rest = np.asarray(rest, dtype=np.float32)
    vertex_count = len(rest)
    npz = _open_npz(directory, data, report)
    deltas = []
    for target, info in entries:
        field = f"target[{info['index']}]"
        delta = _target_delta(directory, target, info["obj"], npz, rest, triangles, field, report)
        if delta is None:
            continue
        if delta.shape != (vertex_count, 3):
            report(
                _npz_name(data) if info["obj"] is None else f"{RIG_DIR}/{info['obj']}",
                f"target {target.name!r}: shape {list(delta.shape)}, expected [{vertex_count}, 3] "
                f"(one delta per vertex of mesh.obj)",
                "rig_vertex_count",
                field_name=target.name if info["obj"] is None else f"{field}.obj",
            )
            continue
        bad = np.flatnonzero(~np.isfinite(delta).all(axis=1))
        if bad.size:
            report(_npz_name(data) if info["obj"] is None else f"{RIG_DIR}/{info['obj']}",
                   f"target {target.name!r}: {bad.size} vertices are NaN or infinite (first: vertex {int(bad[0])})",
                   "rig_not_finite", field_name=target.name)  # fmt: skip
            continue
        if float(np.abs(delta).max(initial=0.0)) < MIN_TARGET_MOVE_CM:
            report(_npz_name(data) if info["obj"] is None else f"{RIG_DIR}/{info['obj']}",
                   f"target {target.name!r} moves no vertex (every delta below {MIN_TARGET_MOVE_CM} cm)",
                   "rig_empty_target", field_name=target.name)  # fmt: skip
            continue
        deltas.append(delta)
    if npz is not None:
        unused = sorted(set(npz.files) - {t.name for t, info in entries if info["obj"] is None})
        if unused:
            report(_npz_name(data), f"arrays {unused} name no [[target]] in {RIG_TOML}", "rig_unused_target")
    if len(deltas) != len(entries):
        return None
    return ActorRig(name, Rig(tuple(t for t, _ in entries)), np.stack(deltas))


def _npz_name(data: dict) -> str:
    return f"{RIG_DIR}/{data.get('targets', TARGETS_NPZ)}"


def _open_npz(directory: Path, data: dict, report):
    targets = data.get("targets", TARGETS_NPZ)
    if not isinstance(targets, str) or not targets.endswith(".npz"):
        report(f"{RIG_DIR}/{RIG_TOML}", f"targets must name an .npz file in {RIG_DIR}/, got {targets!r}",
               "rig_field", field_name="targets")  # fmt: skip
        return None
    path = directory / targets
    if not path.is_file():
        return None  # fine if every target has its own OBJ; reported per target otherwise
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        report(_npz_name(data), f"not a readable .npz of arrays: {error}", "rig_bad_file")
        return None


def _target_delta(directory, target, obj, npz, rest, triangles, field, report) -> np.ndarray | None:
    if obj is not None:
        if not isinstance(obj, str) or not obj.lower().endswith(".obj"):
            report(f"{RIG_DIR}/{RIG_TOML}", f"target {target.name!r}: obj must name an .obj file, got {obj!r}",
                   "rig_field", field_name=f"{field}.obj")  # fmt: skip
            return None
        path = directory / obj
        try:
            mesh = read_obj(path, with_sidecar=False)
        except (OSError, MeshError) as error:
            report(f"{RIG_DIR}/{obj}", f"target {target.name!r}: unreadable OBJ: {error}", "rig_bad_file",
                   field_name=f"{field}.obj")  # fmt: skip
            return None
        if mesh.vertex_count == len(rest) and triangles is not None and len(mesh.triangles):
            if topology_hash(mesh.vertex_count, mesh.triangles) != topology_hash(len(rest), triangles):
                report(f"{RIG_DIR}/{obj}", f"target {target.name!r}: faces differ from mesh.obj's; a target must be "
                       "the template with moved vertices", "rig_topology", field_name=f"{field}.obj")  # fmt: skip
                return None
        if mesh.vertex_count != len(rest):
            return mesh.vertices  # the caller reports the shape
        return mesh.vertices - rest
    if npz is None or target.name not in npz.files:
        report(f"{RIG_DIR}/{RIG_TOML}", f"target {target.name!r}: no array {target.name!r} in {TARGETS_NPZ} and no "
               "obj given", "rig_missing_target", field_name=field)  # fmt: skip
        return None
    delta = npz[target.name]
    if delta.dtype.kind != "f":
        return np.zeros((0, 3))  # reported as a shape problem by the caller
    return delta.astype(np.float32)


def load_rig(actor_dir, rest: np.ndarray, triangles: np.ndarray | None = None) -> ActorRig:
    """read_rig that raises RigError listing every problem (or when the actor_dir has no rig/)."""
    problems, report = problem_collector()
    rig = read_rig(actor_dir, rest, triangles, report)
    if rig is None and not problems:
        report(f"{RIG_DIR}/{RIG_TOML}", "missing file: this actor_dir has no rig", "missing_file")
    if problems:
        raise RigError(actor_dir, problems)
    return cast(ActorRig, rig)  # no rig is a problem, raised above


def rig_toml(actor_rig: ActorRig) -> dict:
    return {
        "format": FORMAT_VERSION,
        "name": actor_rig.name,
        "targets": TARGETS_NPZ,
        "target": [
            {"name": t.name, "range": list(t.range), "arkit": t.arkit, "region": t.region, "pair": t.pair}
            for t in actor_rig.rig.targets
        ],
    }


def write_rig(actor_dir, actor_rig: ActorRig, notes: str = "") -> Path:
    """Write rig/rig.toml and rig/targets.npz (each atomically); returns the rig directory."""
    directory = rig_dir(actor_dir)
    directory.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, **{name: actor_rig.deltas[i] for i, name in enumerate(actor_rig.names)})
    with atomic_write(directory / TARGETS_NPZ, "wb") as fh:
        fh.write(buffer.getvalue())
    header = "facecap rig (trainer/ACTOR_DIR.md, rig/): one [[target]] per blend shape; deltas in targets.npz (cm)"
    if notes:
        header += "\n" + notes
    write_toml(directory / RIG_TOML, rig_toml(actor_rig), header)
    return directory
