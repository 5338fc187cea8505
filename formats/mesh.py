"""The fixed-topology template mesh (mesh.obj + optional mesh.toml sidecar) and OBJ sequences.

OBJ carries what every DCC tool round-trips: positions, UVs, faces. The animated-vertex mask and
the named face regions (mouth, eyes, brows, rest) live in a sidecar `<stem>.toml` as vertex index
lists, because Maya/Blender/Houdini drop OBJ comments on re-export and turn OBJ groups into
separate objects or per-face sets, while vertex indices are the contract the point caches already
rely on. Must never reorder vertices: index i in the template is index i in every frame.
"""

from __future__ import annotations

import os
import shutil
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from common.atomic import atomic_write, commit, partial_path
from common.errors import FacecapError, OutputExists
from formats.toml import read_toml, write_toml
from protocol import topology_hash

REGION_NAMES = ("mouth", "eyes", "brows", "rest")
SIDECAR_FORMAT = 1
_FLOAT = "%.9g"  # 9 significant digits reproduce every float32 exactly


class MeshError(FacecapError, ValueError):
    """A malformed OBJ or sidecar; the message names the file, line and what was expected."""


@dataclass
class Mesh:
    """Template mesh: vertices (V,3) f32 cm, triangles (F,3) i32, mask (V,) bool = animated vertices,
    regions {name: vertex indices}, uv (V,2) per vertex, or (U,2) with uv_triangles (F,3)."""

    vertices: np.ndarray
    triangles: np.ndarray
    mask: np.ndarray | None = None
    regions: dict[str, np.ndarray] = field(default_factory=dict)
    uv: np.ndarray | None = None
    uv_triangles: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise MeshError(f"vertices must be (V, 3), got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise MeshError(f"triangles must be (F, 3), got {self.triangles.shape}")
        count = len(self.vertices)
        if len(self.triangles) and (self.triangles.min() < 0 or self.triangles.max() >= count):
            raise MeshError(f"triangle indices must lie in 0..{count - 1}")
        if self.mask is None:
            self.mask = np.ones(count, dtype=bool)
        self.mask = np.asarray(self.mask, dtype=bool)
        if self.mask.shape != (count,):
            raise MeshError(f"mask must be ({count},) bool, got {self.mask.shape}")
        regions = {}
        for name, indices in dict(self.regions).items():
            indices = np.asarray(indices, dtype=np.int32).reshape(-1)
            if len(indices) and (indices.min() < 0 or indices.max() >= count):
                raise MeshError(f"region {name!r} has vertex indices outside 0..{count - 1}")
            regions[str(name)] = indices
        self.regions = regions
        if self.uv is not None:
            self.uv = np.ascontiguousarray(self.uv, dtype=np.float32)
            if self.uv.ndim != 2 or self.uv.shape[1] != 2:
                raise MeshError(f"uv must be (N, 2), got {self.uv.shape}")
            if self.uv_triangles is None and len(self.uv) != count:
                raise MeshError(f"per-vertex uv must be ({count}, 2), got {self.uv.shape}")
        if self.uv_triangles is not None:
            self.uv_triangles = np.ascontiguousarray(self.uv_triangles, dtype=np.int32)
            if self.uv is None or self.uv_triangles.shape != self.triangles.shape:
                raise MeshError("uv_triangles needs uv and must match triangles' shape")

    @property
    def vertex_count(self) -> int:
        return len(self.vertices)

    def with_vertices(self, vertices) -> Mesh:
        """The same topology, regions and UVs with other positions (one frame of a shot)."""
        return Mesh(vertices, self.triangles, self.mask, self.regions, self.uv, self.uv_triangles)

    def topology_hash(self) -> str:
        return topology_hash(self.vertex_count, self.triangles)


def sidecar_path(obj_path) -> Path:
    return Path(obj_path).with_suffix(".toml")


def _obj_text(vertices: np.ndarray, mesh: Mesh, header: str) -> str:
    parts = [f"# {line}\n" for line in header.splitlines()]
    parts.append("".join(f"v {_FLOAT % x} {_FLOAT % y} {_FLOAT % z}\n" for x, y, z in vertices.tolist()))
    if mesh.uv is not None:
        parts.append("".join(f"vt {_FLOAT % u} {_FLOAT % v}\n" for u, v in mesh.uv.tolist()))
    tri = (mesh.triangles + 1).tolist()
    if mesh.uv is None:
        parts.append("".join(f"f {a} {b} {c}\n" for a, b, c in tri))
    else:
        uvt = tri if mesh.uv_triangles is None else (mesh.uv_triangles + 1).tolist()
        parts.append("".join(f"f {a}/{p} {b}/{q} {c}/{r}\n" for (a, b, c), (p, q, r) in zip(tri, uvt, strict=True)))
    return "".join(parts)


def write_obj(path, mesh: Mesh, header: str = "facecap template mesh (positions in cm)") -> None:
    """Write mesh.obj (atomically) and, if there is a mask or regions, the mesh.toml sidecar."""
    path = Path(path)
    with atomic_write(path, "w") as fh:
        fh.write(
            _obj_text(mesh.vertices, mesh, f"{header}\n{mesh.vertex_count} vertices, {len(mesh.triangles)} triangles")
        )
    sidecar = sidecar_path(path)
    mask = cast(np.ndarray, mesh.mask)  # Mesh.__post_init__ fills it
    if mesh.regions or not mask.all():
        data: dict[str, Any] = {"format": SIDECAR_FORMAT, "vertex_count": mesh.vertex_count}
        if not mask.all():
            data["animated"] = {"vertices": np.flatnonzero(mask).tolist()}
        if mesh.regions:
            data["regions"] = {name: idx.tolist() for name, idx in mesh.regions.items()}
        write_toml(sidecar, data, f"facecap sidecar for {path.name}: 0-based vertex indices (see trainer/ACTOR_DIR.md)")
    elif sidecar.exists():
        sidecar.unlink()


def _parse_obj(path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """-> positions (V,3) f32, triangles (F,3), uv (U,2) or None, uv triangles (F,3) or None."""
    positions, uvs, tris, uv_tris = [], [], [], []
    missing_uv = False
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise MeshError(f"{path}: cannot read: {exc.strerror}") from None
    for number, line in enumerate(lines, 1):
        if not line or line[0] == "#":
            continue
        fields = line.split()
        if not fields:
            continue
        tag = fields[0]
        try:
            if tag == "v":
                positions.append((float(fields[1]), float(fields[2]), float(fields[3])))
            elif tag == "vt":
                uvs.append((float(fields[1]), float(fields[2]) if len(fields) > 2 else 0.0))
            elif tag == "f":
                corners = [c.split("/") for c in fields[1:]]
                if len(corners) < 3:
                    raise ValueError("a face needs at least 3 corners")
                vi = [_index(c[0], len(positions)) for c in corners]
                ti = [_index(c[1], len(uvs)) if len(c) > 1 and c[1] else None for c in corners]
                for k in range(1, len(vi) - 1):  # fan triangulation keeps the corner order
                    tris.append((vi[0], vi[k], vi[k + 1]))
                    if None in (ti[0], ti[k], ti[k + 1]):
                        missing_uv = True
                    else:
                        uv_tris.append((ti[0], ti[k], ti[k + 1]))
        except (ValueError, IndexError) as exc:
            raise MeshError(f"{path}, line {number}: cannot parse {line.strip()[:60]!r} ({exc})") from None
    if not positions:
        raise MeshError(f"{path}: no vertices ('v x y z' lines)")
    vertices = np.asarray(positions, dtype=np.float32)
    triangles = np.asarray(tris, dtype=np.int32).reshape(-1, 3)
    if len(triangles) and triangles.max() >= len(vertices):
        raise MeshError(f"{path}: a face refers to vertex {triangles.max() + 1} but only {len(vertices)} exist")
    if not uvs or missing_uv or not uv_tris:
        return vertices, triangles, None, None
    return vertices, triangles, np.asarray(uvs, dtype=np.float32), np.asarray(uv_tris, dtype=np.int32)


def _index(text: str, count: int) -> int:
    value = int(text)
    if value < 0:  # OBJ relative index: -1 is the latest element
        value = count + value + 1
    if value < 1:
        raise ValueError(f"index {text} out of range")
    return value - 1


def read_obj(path, with_sidecar: bool = True) -> Mesh:
    """Read an OBJ (triangles, quads or n-gons, fan-triangulated) and its mesh.toml sidecar if present."""
    path = Path(path)
    vertices, triangles, uv, uv_triangles = _parse_obj(path)
    if uv is not None and uv_triangles is not None:  # _parse_obj gives both or neither
        # Collapse to per-vertex UVs when every vertex has exactly one UV (no seams): the common case.
        per_vertex = np.full(len(vertices), -1, dtype=np.int64)
        per_vertex[triangles.reshape(-1)] = uv_triangles.reshape(-1)
        consistent = np.array_equal(per_vertex[triangles.reshape(-1)], uv_triangles.reshape(-1))
        if consistent and (per_vertex >= 0).all():
            uv, uv_triangles = uv[per_vertex], None
    mask, regions = None, {}
    sidecar = sidecar_path(path)
    if with_sidecar and sidecar.exists():
        mask, regions = _read_sidecar(sidecar, len(vertices))
    return Mesh(vertices, triangles, mask, regions, uv, uv_triangles)


def _read_sidecar(sidecar: Path, vertex_count: int):
    try:
        data = read_toml(sidecar)
    except (tomllib.TOMLDecodeError, OSError) as exc:
        raise MeshError(f"{sidecar}: bad TOML: {exc}") from None
    declared = data.get("vertex_count", vertex_count)
    if isinstance(declared, bool) or not isinstance(declared, int):
        raise MeshError(f"{sidecar}, field vertex_count: expected an integer, got {declared!r}")
    if declared != vertex_count:
        raise MeshError(f"{sidecar}, field vertex_count: says {declared} but the OBJ has {vertex_count} vertices")
    for table in ("animated", "regions"):
        if not isinstance(data.get(table, {}), dict):
            raise MeshError(f"{sidecar}, field {table}: expected a table ([{table}]), got {data[table]!r}")
    mask = None
    animated = data.get("animated", {})
    if "vertices" in animated:
        idx = _indices(sidecar, "animated.vertices", animated["vertices"], vertex_count)
        mask = np.zeros(vertex_count, dtype=bool)
        mask[idx] = True
    regions = {}
    for name, values in data.get("regions", {}).items():
        regions[name] = _indices(sidecar, f"regions.{name}", values, vertex_count)
    return mask, regions


def _indices(sidecar, field_name, values, vertex_count) -> np.ndarray:
    if not isinstance(values, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise MeshError(f"{sidecar}, field {field_name}: expected a list of integer vertex indices")
    idx = np.asarray(values, dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= vertex_count):
        raise MeshError(f"{sidecar}, field {field_name}: indices must lie in 0..{vertex_count - 1}")
    return idx.astype(np.int32)


def read_obj_vertices(path, vertex_count: int | None = None) -> np.ndarray:
    """Positions only (V,3) f32 from one OBJ of a sequence; faces are ignored (the template has them)."""
    vertices = _parse_obj(path)[0]
    if vertex_count is not None and len(vertices) != vertex_count:
        raise MeshError(f"{path}: {len(vertices)} vertices, expected {vertex_count} (the template's)")
    return vertices


def obj_sequence_paths(directory) -> list[Path]:
    directory = Path(directory)
    return sorted((p for p in directory.iterdir() if p.suffix.lower() == ".obj"), key=lambda p: (len(p.stem), p.stem))


def read_obj_sequence(directory) -> np.ndarray:
    """meshes/NNNNNN.obj -> (T,V,3) f32 in file-number order (loads the whole sequence)."""
    paths = obj_sequence_paths(directory)
    if not paths:
        raise MeshError(f"{directory}: no .obj files")
    first = read_obj_vertices(paths[0])
    out = np.empty((len(paths), len(first), 3), dtype=np.float32)
    out[0] = first
    for t, p in enumerate(paths[1:], 1):
        out[t] = read_obj_vertices(p, len(first))
    return out


def write_obj_sequence(directory, vertices, mesh: Mesh, start: int = 0, overwrite: bool = False) -> None:
    """(T,V,3) -> directory/NNNNNN.obj (6-digit frame numbers from `start`), complete or not at all."""
    directory = Path(directory)
    vertices = np.asarray(vertices, dtype=np.float32)
    if vertices.ndim != 3 or vertices.shape[1:] != (mesh.vertex_count, 3):
        raise MeshError(f"vertices must be (T, {mesh.vertex_count}, 3), got {vertices.shape}")
    if directory.exists() and any(directory.iterdir()) and not overwrite:
        raise OutputExists(f"{directory} exists and is not empty (pass overwrite=True to replace it)")
    tmp = partial_path(directory)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for t, frame in enumerate(vertices):
        with open(tmp / f"{start + t:06d}.obj", "w") as fh:
            fh.write(_obj_text(frame, mesh, f"facecap frame {start + t}"))
    if directory.exists():
        old = directory.with_name(directory.name + ".old")
        os.replace(directory, old)
        commit(tmp, directory)
        shutil.rmtree(old)
    else:
        commit(tmp, directory)
