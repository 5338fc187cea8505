"""Reading and validating an actor_dir (the format is trainer/ACTOR_DIR.md).

`check_actor` walks everything and returns every Problem found; `load_actor` runs the same checks
and returns an Actor, or raises ActorDirError listing them all. Frames and vertices stay on disk:
Shot.open_frames() streams, Shot.vertices() memory-maps. Must never modify an actor_dir.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.atomic import PARTIAL_SUFFIX
from formats.actordir import (
    CLEAN_VERTICES_NAME,
    FRAMES_DIR,
    MESHES_DIR,
    REQUIRED_UNITS,
    SHOT_KINDS,
    SPLITS,
    TEMPLATE_OBJ,
    VERTEX_NAMES,
    VIDEO_NAMES,
    frame_files,
    problem_collector,
    read_actor_toml,
    read_shot_toml,
    sha256_file,
    shot_dirs,
    vertex_files,
)
from formats.actordir import rel as _rel
from formats.media import IMAGE_SUFFIXES, FrameSource, MediaError, open_frames
from formats.mesh import (
    Mesh,
    MeshError,
    obj_sequence_paths,
    read_obj,
    read_obj_sequence,
    read_obj_vertices,
)
from formats.pointcache import PointCacheError, read_npy, read_pc2
from formats.preprocess import Crop
from formats.rig import ActorRig, read_rig
from trainer.actordir.errors import ActorDirError, Problem
from trainer.actordir.geometry import check_geometry

__all__ = ["SHOT_KINDS", "SPLITS", "REQUIRED_UNITS", "Actor", "Shot", "load_actor", "check_actor"]
HEAD_EXTENT_CM = (5.0, 100.0)  # a template outside this span was almost surely exported in mm or m
_FINITE_CHUNK_FRAMES = 256


@dataclass
class Shot:
    """One take of the actor: centre-camera frames plus the tracked vertices of every frame."""

    name: str
    kind: str
    split: str
    path: Path
    frames_path: Path
    vertices_path: Path
    frame_count: int
    fps: float
    notes: str = ""
    clean_vertices_path: Path | None = None  # vertices_clean.npy: the noise-free truth, where known

    def open_frames(self, backend: str = "auto") -> FrameSource:
        """A streaming reader of this shot's BGR frames (close it, or use it as a context manager)."""
        return open_frames(self.frames_path, fps=self.fps, backend=backend)

    def vertices_clean(self, mmap: bool = True) -> np.ndarray | None:
        """(T, V, 3) float32 cm noise-free truth beside the tracked vertices, or None (ACTOR_DIR.md)."""
        if self.clean_vertices_path is None:
            return None
        return _read_vertices(self.clean_vertices_path, mmap=mmap).astype(np.float32, copy=False)

    def vertices(self, mmap: bool = True) -> np.ndarray:
        """(T, V, 3) float32 cm; memory-mapped for .npy/.pc2, loaded for OBJ sequences."""
        data = _read_vertices(self.vertices_path, mmap=mmap)
        if data.dtype != np.float32:
            data = data.astype(np.float32)
        return data


@dataclass
class Actor:
    path: Path
    name: str
    fps: float
    units: str
    source_size: tuple[int, int]
    crop: Crop
    template: Mesh
    shots: list[Shot] = field(default_factory=list)
    notes: str = ""
    rig: ActorRig | None = None  # rig/ (formats.rig), when the actor_dir has one

    @property
    def train_shots(self) -> list[Shot]:
        return [s for s in self.shots if s.split == "train"]

    @property
    def val_shots(self) -> list[Shot]:
        return [s for s in self.shots if s.split == "val"]

    @property
    def frame_count(self) -> int:
        return sum(s.frame_count for s in self.shots)

    def shot(self, name: str) -> Shot:
        for s in self.shots:
            if s.name == name:
                return s
        raise KeyError(f"{self.path}: no shot named {name!r} (have: {', '.join(s.name for s in self.shots)})")


def load_actor(path, decode: str = "ends", progress: Callable[[int], None] | None = None) -> Actor:
    """Validate and open an actor_dir; raises ActorDirError with every problem (see check_actor)."""
    actor, problems = _inspect(Path(path), decode=decode, progress=progress)
    if problems:
        raise ActorDirError(path, problems)
    return actor


def check_actor(path, decode: str = "all", progress: Callable[[int], None] | None = None) -> list[Problem]:
    """Every problem of an actor_dir, in file order. decode: "all" frames (finds truncation anywhere),
    "ends" (first and last frame only: fast), "none". progress(n) is called per n decoded frames."""
    return _inspect(Path(path), decode=decode, progress=progress)[1]


def count_frames_to_decode(path, decode: str = "all") -> int:
    """Upper bound of frames check_actor will decode (for a progress bar's total)."""
    if decode != "all":
        return 0
    total = 0
    for shot_dir in shot_dirs(Path(path)):
        frames = frame_files(shot_dir)
        if len(frames) == 1:
            try:
                with open_frames(frames[0]) as src:
                    total += src.frame_count
            except MediaError:
                pass
    return total


# ---- the walk ------------------------------------------------------------------------------------


def _inspect(root: Path, decode: str, progress) -> tuple[Actor | None, list[Problem]]:
    if decode not in ("all", "ends", "none"):
        raise ValueError(f"decode must be all|ends|none, got {decode!r}")
    problems, report = problem_collector()

    if not root.is_dir():
        report(root, "actor_dir not found (expected a directory with actor.toml, mesh.obj, shots/)", "missing_file")
        return None, problems

    meta = read_actor_toml(root, report) or {"fps": None, "source_size": None}
    template = _check_template(root, report)
    vertex_count = template.vertex_count if template is not None else None
    rig = read_rig(root, template.vertices, template.triangles, report) if template is not None else None

    shots_root = root / "shots"
    if not shots_root.is_dir():
        report("shots/", "missing directory: expected shots/<name>/ per take", "missing_file")
    else:
        for leftover in sorted(p for p in shots_root.iterdir() if p.name.endswith(PARTIAL_SUFFIX)):
            report(
                f"shots/{leftover.name}",
                "incomplete shot left by an interrupted writer; re-export it or delete this directory",
                "incomplete_shot",
                shot=leftover.name[: -len(PARTIAL_SUFFIX)],
            )

    shots: list[Shot] = []
    seen: dict[str, str] = {}
    for shot_dir in shot_dirs(root):
        name, shot = _check_shot(root, shot_dir, meta, vertex_count, decode, progress, report)
        key = name.casefold()  # case-insensitive: the names become files on macOS/Windows too
        if key in seen:
            report(
                _rel(root, shot_dir / "shot.toml"),
                f"duplicate shot name {name!r} (also used by shots/{seen[key]}/)",
                "duplicate_shot",
                shot=name,
                field_name="name",
            )
            continue
        seen[key] = shot_dir.name
        if shot is not None:
            shots.append(shot)

    if template is not None and not problems:  # another unit, up axis or vertex order: legal arrays, wrong data
        check_geometry(root, template, shots, report, _rel)

    if shots_root.is_dir():
        if not shot_dirs(root):
            report("shots/", "no shots", "no_shots")
        else:
            splits = {s.split for s in shots}
            if "val" not in splits:
                report(
                    "shots/",
                    'no usable validation shot: mark at least one held-out shot split = "val"',
                    "no_val_shot",
                    field_name="split",
                )
            if "train" not in splits:
                report(
                    "shots/", 'no usable training shot: mark shots split = "train"', "no_train_shot", field_name="split"
                )

    if problems or template is None:
        return None, problems
    actor = Actor(
        path=root,
        name=meta["name"],
        fps=meta["fps"],
        units=meta["units"],
        source_size=meta["source_size"],
        crop=meta["crop"],
        template=template,
        shots=shots,
        notes=meta.get("notes", ""),
        rig=rig,
    )
    return actor, problems


def _check_template(root: Path, report) -> Mesh | None:
    path = root / TEMPLATE_OBJ
    if not path.exists():
        report("mesh.obj", "missing file: the fixed-topology template mesh (rest pose, triangles)", "missing_file")
        return None
    try:
        mesh = read_obj(path)
    except MeshError as exc:
        report(
            "mesh.obj" if "mesh.toml" not in str(exc) else "mesh.toml",
            str(exc).replace(str(root) + "/", ""),
            "bad_mesh",
        )
        return None
    if len(mesh.triangles) == 0:
        report("mesh.obj", "no faces; the template needs its triangles", "bad_mesh", field_name="f")
    if not np.isfinite(mesh.vertices).all():
        report("mesh.obj", "non-finite vertex positions", "non_finite", field_name="v")
    else:
        extent = float((mesh.vertices.max(0) - mesh.vertices.min(0)).max())
        low, high = HEAD_EXTENT_CM
        if not low <= extent <= high:
            report(
                "mesh.obj",
                f"template spans {extent:.3g} units; a head spans ~15-30 cm, "
                "so the positions look like they are not in cm",
                "bad_units",
                field_name="v",
            )
    seen = np.zeros(mesh.vertex_count, dtype=bool)
    for name, idx in mesh.regions.items():
        if seen[idx].any():
            report(
                "mesh.toml",
                f"region {name!r} overlaps an earlier region (regions must be disjoint)",
                "bad_mesh",
                field_name=f"regions.{name}",
            )
        seen[idx] = True
    return mesh


def _check_shot(root, shot_dir: Path, meta, vertex_count, decode, progress, report) -> tuple[str, Shot | None]:
    toml_rel = _rel(root, shot_dir / "shot.toml")
    toml = read_shot_toml(root, shot_dir, report)
    name, kind, split, notes, declared_count = toml.name, toml.kind, toml.split, toml.notes, toml.frame_count
    bad = not toml.ok

    frames_found = frame_files(shot_dir)
    vertex_found = vertex_files(shot_dir)
    frame_count = _check_frames(root, shot_dir, name, frames_found, meta, decode, progress, report)
    vert_count = _check_vertices(root, shot_dir, name, vertex_found, vertex_count, report)
    if frame_count is None or vert_count is None:
        bad = True
    elif frame_count != vert_count:
        report(
            _rel(root, vertex_found[0]),
            f"{vert_count} vertex frames but {frame_count} image frames in {_rel(root, frames_found[0])}; "
            "every frame needs its vertices",
            "frame_count_mismatch",
            shot=name,
            frame=min(frame_count, vert_count),
        )
        bad = True
    clean_path = shot_dir / CLEAN_VERTICES_NAME
    if clean_path.is_file():
        clean_count = _check_vertices(root, shot_dir, name, [clean_path], vertex_count, report)
        if clean_count is None:
            bad = True
        elif vert_count is not None and clean_count != vert_count:
            report(
                _rel(root, clean_path),
                f"{clean_count} frames of noise-free vertices but {vert_count} tracked frames; they must pair up",
                "frame_count_mismatch",
                shot=name,
            )
            bad = True
    if toml.sha256 is not None and decode == "all":
        _check_checksums(root, shot_dir, name, toml.sha256, report)
    if declared_count is not None and frame_count is not None and frame_count != declared_count:
        report(
            toml_rel,
            f"shot.toml says {declared_count} frames but {_rel(root, frames_found[0])} holds {frame_count}; "
            "the export is incomplete",
            "frame_count_mismatch",
            shot=name,
            field_name="frame_count",
        )
        bad = True
    if bad:
        return name, None
    return name, Shot(
        name,
        kind,
        split,
        shot_dir,
        frames_found[0],
        vertex_found[0],
        frame_count,
        meta.get("fps") or 0.0,
        notes,
        clean_path if clean_path.is_file() else None,
    )


def _check_checksums(root, shot_dir: Path, name, table, report) -> None:
    toml_rel = _rel(root, shot_dir / "shot.toml")
    if not isinstance(table, dict):
        report(toml_rel, "expected a table of file name = hex SHA-256", "bad_field", shot=name, field_name="sha256")
        return
    inside = shot_dir.resolve()
    for file_name, expected in table.items():
        path = (shot_dir / file_name).resolve()
        if inside not in path.parents or not isinstance(expected, str) or not re.fullmatch(r"[0-9a-f]{64}", expected):
            report(
                toml_rel,
                f"entry {file_name!r}: expected a file inside the shot and 64 hex digits",
                "bad_field",
                shot=name,
                field_name=f"sha256.{file_name}",
            )
            continue
        if not path.is_file():
            continue  # reported as a missing file by the frames/vertices checks if it matters
        if sha256_file(path) != expected:
            report(
                _rel(root, shot_dir / file_name),
                "SHA-256 differs from shot.toml: the file changed or was damaged "
                "after export (bit rot, a bad copy); re-copy it from the source",
                "checksum_mismatch",
                shot=name,
                field_name=f"sha256.{file_name}",
            )


def _check_frames(root, shot_dir, name, found, meta, decode, progress, report) -> int | None:
    if not found:
        report(
            _rel(root, shot_dir) + "/",
            f"missing centre-camera frames: expected one of {', '.join(VIDEO_NAMES)} "
            f"or {FRAMES_DIR}/NNNNNN.png|jpg|tif",
            "missing_file",
            shot=name,
        )
        return None
    if len(found) > 1:
        report(
            _rel(root, shot_dir) + "/",
            f"ambiguous frames: {', '.join(p.name for p in found)}; keep exactly one",
            "ambiguous",
            shot=name,
        )
        return None
    path = found[0]
    rel = _rel(root, path)
    if path.is_dir():
        bad_numbers = _check_numbering(path, IMAGE_SUFFIXES)
        if bad_numbers:
            report(rel + "/", bad_numbers, "frame_numbering", shot=name)
            return None
    try:
        source = open_frames(path, fps=meta.get("fps") if meta else None)
    except MediaError as exc:
        report(_rel(root, exc.path), f"unreadable: {exc.problem}", "unreadable_video", shot=name, frame=exc.frame)
        return None
    with source:
        count = source.frame_count
        source_size = meta.get("source_size") if meta else None
        if source_size is not None and tuple(source.size) != tuple(source_size):
            report(
                rel,
                f"frame size {source.size[0]}x{source.size[1]} differs from actor.toml source_size "
                f"{source_size[0]}x{source_size[1]}",
                "frame_size",
                shot=name,
                field_name="source_size",
            )
        if path.is_file() and meta and meta.get("fps") and source.fps and abs(source.fps - meta["fps"]) > 0.01:
            report(
                rel,
                f"video is {source.fps:g} fps but actor.toml says fps = {meta['fps']:g}",
                "fps_mismatch",
                shot=name,
                field_name="fps",
            )
        try:
            if decode == "all":
                source.verify(progress)
            elif decode == "ends":
                source.read(0)
                source.read(count - 1)
        except MediaError as exc:
            code = "truncated_video" if path.is_file() else "unreadable_frame"
            report(_rel(root, exc.path), exc.problem, code, shot=name, frame=exc.frame)
            return None
    return count


def _check_numbering(directory: Path, suffixes) -> str | None:
    numbers = []
    for p in directory.iterdir():
        if p.suffix.lower() in suffixes:
            if not p.stem.isdigit():
                return f"{p.name}: expected frame files named by number (NNNNNN{p.suffix})"
            numbers.append(int(p.stem))
    if not numbers:
        return None  # open_frames reports the empty directory
    numbers.sort()
    expected = range(numbers[0], numbers[0] + len(numbers))
    if numbers != list(expected):
        missing = sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))
        if missing:
            return f"frame numbers not contiguous: {len(missing)} missing, first missing {missing[0]:06d}"
        return "frame numbers repeat (e.g. 000001.png and 000001.jpg)"
    return None


def _read_vertices(path: Path, mmap: bool = True) -> np.ndarray:
    if path.is_dir():
        return read_obj_sequence(path)
    if path.suffix == ".pc2":
        return read_pc2(path, mmap=mmap)
    return read_npy(path, mmap=mmap)


def _check_vertices(root, shot_dir, name, found, vertex_count, report) -> int | None:
    if not found:
        report(
            _rel(root, shot_dir) + "/",
            f"missing tracked vertices: expected one of {', '.join(VERTEX_NAMES)} or {MESHES_DIR}/NNNNNN.obj",
            "missing_file",
            shot=name,
        )
        return None
    if len(found) > 1:
        report(
            _rel(root, shot_dir) + "/",
            f"ambiguous vertices: {', '.join(p.name for p in found)}; keep exactly one",
            "ambiguous",
            shot=name,
        )
        return None
    path = found[0]
    rel = _rel(root, path)
    if path.is_dir():
        return _check_obj_sequence(root, path, name, vertex_count, report)
    try:
        data = _read_vertices(path)
    except (PointCacheError, MeshError) as exc:
        report(rel, str(exc).replace(str(path), "").lstrip(":, ") or "unreadable", "unreadable_vertices", shot=name)
        return None
    if data.ndim != 3 or data.shape[2] != 3:
        report(rel, f"expected shape (frames, vertices, 3), got {data.shape}", "bad_shape", shot=name)
        return None
    if data.dtype not in (np.float32, np.float64):
        report(rel, f"expected float32 positions in cm, got dtype {data.dtype}", "bad_dtype", shot=name)
        return None
    ok = True
    if vertex_count is not None and data.shape[1] != vertex_count:
        report(
            rel,
            f"{data.shape[1]} vertices per frame, but the template mesh.obj has {vertex_count}",
            "vertex_count_mismatch",
            shot=name,
        )
        ok = False
    first_bad, bad_frames = _first_non_finite(data)
    if first_bad is not None:
        report(
            rel,
            f"non-finite (NaN/inf) positions in {bad_frames} frame(s), first at frame {first_bad}",
            "non_finite",
            shot=name,
            frame=first_bad,
        )
        ok = False
    return len(data) if ok else None


def _first_non_finite(data: np.ndarray) -> tuple[int | None, int]:
    first, count = None, 0
    for start in range(0, len(data), _FINITE_CHUNK_FRAMES):
        block = np.asarray(data[start : start + _FINITE_CHUNK_FRAMES])
        bad = ~np.isfinite(block).reshape(len(block), -1).all(axis=1)
        if bad.any():
            if first is None:
                first = start + int(np.argmax(bad))
            count += int(bad.sum())
    return first, count


def _check_obj_sequence(root, directory, name, vertex_count, report) -> int | None:
    rel = _rel(root, directory)
    problem = _check_numbering(directory, (".obj",))
    if problem:
        report(rel + "/", problem, "frame_numbering", shot=name)
        return None
    paths = obj_sequence_paths(directory)
    if not paths:
        report(rel + "/", "no .obj files", "missing_file", shot=name)
        return None
    ok = True
    for t, p in enumerate(paths):
        try:
            v = read_obj_vertices(p)
        except MeshError as exc:
            report(_rel(root, p), str(exc).replace(str(p), "").lstrip(":, "), "unreadable_vertices", shot=name, frame=t)
            return None
        if vertex_count is not None and len(v) != vertex_count:
            report(
                _rel(root, p),
                f"{len(v)} vertices, but the template mesh.obj has {vertex_count}",
                "vertex_count_mismatch",
                shot=name,
                frame=t,
            )
            return None
        if ok and not np.isfinite(v).all():
            report(
                _rel(root, p),
                "non-finite (NaN/inf) positions (first bad frame of the sequence)",
                "non_finite",
                shot=name,
                frame=t,
            )
            ok = False
    return len(paths) if ok else None
