"""The actor_dir layout (trainer/ACTOR_DIR.md): its file names, actor.toml and shot.toml read into plain
values, and where a shot's frames are. The one parser of those files.

Two readers build on it: `trainer.actordir` validates a whole actor_dir (template mesh, every frame,
every vertex) for training, and the live side (`read_actor_files`: the capture node's `synth:` source and
`--actor` crop) reads only what playing a shot needs, without importing the trainer. Parsers report
every problem through a `report(file, message, code, shot=None, frame=None, field_name=None)` callback
rather than stopping at the first. Must never modify an actor_dir, and never decode frames or vertices.
"""

from __future__ import annotations

import hashlib
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

from common.atomic import PARTIAL_SUFFIX
from common.errors import FacecapError
from formats.media import FrameSource, open_frames
from formats.preprocess import Crop, PreprocessError
from formats.toml import read_toml

ACTOR_TOML = "actor.toml"
TEMPLATE_OBJ = "mesh.obj"
SHOTS_DIR = "shots"
SHOT_TOML = "shot.toml"
VIDEO_NAMES = ("video.mp4", "video.mkv", "video.mov")
FRAMES_DIR = "frames"
VERTEX_NAMES = ("vertices.npy", "vertices.pc2")
CLEAN_VERTICES_NAME = "vertices_clean.npy"  # optional noise-free truth beside the tracked vertices
MESHES_DIR = "meshes"
SHOT_KINDS = ("rom", "facs", "pangram", "in_character")
SPLITS = ("train", "val")
REQUIRED_UNITS = "cm"
SHOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")

Report = Callable[..., None]


@dataclass(frozen=True)
class Problem:
    """One thing wrong, located: file (relative to the actor_dir), shot, frame, field."""

    file: str
    message: str
    shot: str | None = None
    frame: int | None = None
    field: str | None = None
    code: str = "invalid"  # stable tag for tests and tooling, e.g. "frame_count_mismatch"

    def __str__(self) -> str:
        where = [self.file]
        if self.shot is not None:
            where.append(f"shot {self.shot}")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        if self.field is not None:
            where.append(f"field {self.field}")
        return f"{', '.join(where)}: {self.message}"


def problem_collector() -> tuple[list[Problem], Report]:
    """(problems, report): `report(...)` appends one Problem to `problems`."""
    problems: list[Problem] = []

    def report(file, message, code, shot=None, frame=None, field_name=None):
        problems.append(Problem(str(file), message, shot=shot, frame=frame, field=field_name, code=code))

    return problems, report


def rel(root: Path, path) -> str:
    """`path` relative to the actor_dir, as problems name files."""
    try:
        return str(Path(path).relative_to(root))
    except ValueError:
        return str(path)


def shot_dirs(root: Path) -> list[Path]:
    """The shot directories under shots/, sorted; unfinished (`*.partial`) and hidden ones left out."""
    shots = Path(root) / SHOTS_DIR
    if not shots.is_dir():
        return []
    return sorted(
        p for p in shots.iterdir() if p.is_dir() and not p.name.endswith(PARTIAL_SUFFIX) and not p.name.startswith(".")
    )


def find_files(shot_dir: Path, names: tuple[str, ...], directory: str) -> list[Path]:
    """Every candidate present: the files among `names`, then `directory` if it exists (exactly one is valid)."""
    found = [shot_dir / n for n in names if (shot_dir / n).is_file()]
    if (shot_dir / directory).is_dir():
        found.append(shot_dir / directory)
    return found


def frame_files(shot_dir: Path) -> list[Path]:
    """The shot's footage candidates: video.mp4|mkv|mov and/or frames/."""
    return find_files(shot_dir, VIDEO_NAMES, FRAMES_DIR)


def vertex_files(shot_dir: Path) -> list[Path]:
    """The shot's tracked-vertex candidates: vertices.npy|pc2 and/or meshes/."""
    return find_files(shot_dir, VERTEX_NAMES, MESHES_DIR)


def sha256_file(path, chunk_bytes: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's bytes (shot.toml's [sha256] table), read in chunks (videos are large)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


def read_actor_toml(root: Path, report: Report) -> dict | None:
    """actor.toml as plain values: name, fps (float), units, source_size (w, h), crop (Crop), notes.

    None when the file is missing or not TOML. A field that is wrong is reported; `fps` and
    `source_size` are then None, and the dict carries `_invalid` when anything was reported.
    """
    file = ACTOR_TOML
    try:
        data = read_toml(root / file)
    except FileNotFoundError:
        report(file, "missing file: every actor_dir starts with actor.toml (see trainer/ACTOR_DIR.md)", "missing_file")
        return None
    except (tomllib.TOMLDecodeError, OSError, UnicodeDecodeError) as exc:
        report(file, f"bad TOML: {exc}", "bad_toml")
        return None
    meta: dict = {}
    ok = True
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        report(file, "missing or empty; expected the actor's name as a string", "bad_field", field_name="name")
        ok = False
    meta["name"] = name
    fps = data.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        report(file, f"expected frames per second > 0, got {fps!r}", "bad_field", field_name="fps")
        ok = False
    else:
        meta["fps"] = float(fps)
    units = data.get("units")
    if units is None:
        report(
            file,
            f'units missing; expected units = "{REQUIRED_UNITS}" (vertex positions in centimetres)',
            "units_missing",
            field_name="units",
        )
        ok = False
    elif units != REQUIRED_UNITS:
        report(
            file,
            f'expected "{REQUIRED_UNITS}", got {units!r}; convert the caches to centimetres',
            "bad_units",
            field_name="units",
        )
        ok = False
    meta["units"] = units
    size = data.get("source_size")
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    ):
        report(file, f"expected [width, height] in pixels, got {size!r}", "bad_field", field_name="source_size")
        ok = False
    else:
        meta["source_size"] = (size[0], size[1])
    crop_value = data.get("crop")
    crop = None
    try:
        if isinstance(crop_value, str):
            crop = Crop.parse(crop_value)
        elif isinstance(crop_value, list):
            crop = Crop.from_sequence(crop_value)
        else:
            report(file, f"expected [x, y, w, h] in source pixels, got {crop_value!r}", "bad_field", field_name="crop")
            ok = False
    except PreprocessError as exc:
        report(file, str(exc), "bad_field", field_name="crop")
        ok = False
    if crop is not None and "source_size" in meta and not crop.fits(meta["source_size"]):
        w, h = meta["source_size"]
        report(
            file,
            f"crop {crop.as_tuple()} (x, y, w, h) reaches ({crop.x + crop.w}, {crop.y + crop.h}), outside the {w}x{h} "
            f"source frame; expected x + w <= {w} and y + h <= {h}",
            "crop_outside",
            field_name="crop",
        )
        ok = False
    meta["crop"] = crop
    notes = data.get("notes", "")
    if not isinstance(notes, str):
        report(file, "expected a string", "bad_field", field_name="notes")
    meta["notes"] = notes if isinstance(notes, str) else ""
    # Per-shot checks still need fps / source size even when another field is bad.
    meta.setdefault("fps", None)
    meta.setdefault("source_size", None)
    return meta if ok else {**meta, "_invalid": True}


@dataclass(frozen=True)
class ShotToml:
    """shot.toml as plain values. `name` falls back to the directory's name; `ok` is False when anything
    was reported (missing or bad file, a bad field)."""

    name: str
    kind: str | None
    split: str | None
    notes: str
    frame_count: int | None  # the declared count, when given and valid
    sha256: object  # the [sha256] table as written (checked by the validator), None when absent
    parsed: bool  # False when shot.toml is missing or not TOML
    ok: bool


def read_shot_toml(root: Path, shot_dir: Path, report: Report) -> ShotToml:
    dir_name = shot_dir.name
    toml_rel = rel(root, shot_dir / SHOT_TOML)
    try:
        data = read_toml(shot_dir / SHOT_TOML)
    except FileNotFoundError:
        report(toml_rel, "missing file: expected kind and split", "missing_file", shot=dir_name)
        return ShotToml(dir_name, None, None, "", None, None, parsed=False, ok=False)
    except (tomllib.TOMLDecodeError, OSError, UnicodeDecodeError) as exc:
        report(toml_rel, f"bad TOML: {exc}", "bad_toml", shot=dir_name)
        return ShotToml(dir_name, None, None, "", None, None, parsed=False, ok=False)
    ok = True
    name = data.get("name", dir_name)
    if not isinstance(name, str) or not SHOT_NAME.fullmatch(name):
        report(
            toml_rel,
            f"expected letters, digits, '_', '-', '.', got {name!r}",
            "bad_field",
            shot=dir_name,
            field_name="name",
        )
        name, ok = dir_name, False
    kind = data.get("kind")
    if kind not in SHOT_KINDS:
        report(
            toml_rel,
            f"unknown shot kind {kind!r}; expected one of {', '.join(SHOT_KINDS)}",
            "unknown_kind",
            shot=name,
            field_name="kind",
        )
        ok = False
    split = data.get("split")
    if split not in SPLITS:
        report(
            toml_rel,
            f"unknown split {split!r}; expected one of {', '.join(SPLITS)}",
            "unknown_split",
            shot=name,
            field_name="split",
        )
        ok = False
    notes = data.get("notes", "") if isinstance(data.get("notes", ""), str) else ""
    declared_count = data.get("frame_count")
    if declared_count is not None and (
        isinstance(declared_count, bool) or not isinstance(declared_count, int) or declared_count < 1
    ):
        report(
            toml_rel,
            f"expected a positive frame count, got {declared_count!r}",
            "bad_field",
            shot=name,
            field_name="frame_count",
        )
        declared_count, ok = None, False
    return ShotToml(name, kind, split, notes, declared_count, data.get("sha256"), parsed=True, ok=ok)


# ---- the live side's reader -----------------------------------------------------------------------


@dataclass(frozen=True)
class ShotFiles:
    """A shot as the live side plays it: its footage and where it belongs."""

    name: str
    kind: str
    split: str
    path: Path
    frames_path: Path
    fps: float

    def open_frames(self, backend: str = "auto") -> FrameSource:
        """A streaming reader of this shot's BGR frames (close it, or use it as a context manager)."""
        return open_frames(self.frames_path, fps=self.fps, backend=backend)


@dataclass(frozen=True)
class ActorFiles:
    path: Path
    name: str
    fps: float
    source_size: tuple[int, int]
    crop: Crop
    shots: list[ShotFiles] = field(default_factory=list)

    @property
    def val_shots(self) -> list[ShotFiles]:
        return [s for s in self.shots if s.split == "val"]


class ActorLayoutError(FacecapError, ValueError):
    """An actor_dir whose actor.toml, shot.toml files or footage cannot be used; `.problems` lists them all."""

    def __init__(self, path, problems: list[Problem]):
        self.path = str(path)
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{self.path}: {len(self.problems)} problem(s) in actor_dir:\n{lines}")


def read_actor_files(path) -> ActorFiles:
    """actor.toml and every shot's shot.toml and footage, checked as far as playing a shot needs (the
    trainer's `check_actor` also checks the template, the vertices and every frame); raises
    ActorLayoutError listing every problem."""
    root = Path(path)
    problems, report = problem_collector()
    if not root.is_dir():
        report(root, "actor_dir not found (expected a directory with actor.toml, mesh.obj, shots/)", "missing_file")
        raise ActorLayoutError(root, problems)
    meta = read_actor_toml(root, report)
    shots = []
    for shot_dir in shot_dirs(root):
        toml = read_shot_toml(root, shot_dir, report)
        frames = frame_files(shot_dir)
        if len(frames) != 1:
            report(
                rel(root, shot_dir) + "/",
                f"expected exactly one of {', '.join(VIDEO_NAMES)} or {FRAMES_DIR}/, found "
                f"{', '.join(p.name for p in frames) or 'none'}",
                "missing_file" if not frames else "ambiguous",
                shot=toml.name,
            )
        elif toml.ok and meta is not None:
            kind, split = cast(str, toml.kind), cast(str, toml.split)  # set whenever toml.ok
            shots.append(ShotFiles(toml.name, kind, split, shot_dir, frames[0], meta["fps"] or 0.0))
    if meta is not None and not shot_dirs(root):
        report(f"{SHOTS_DIR}/", "no shots", "no_shots")
    if problems:
        raise ActorLayoutError(root, problems)
    meta = cast(dict, meta)  # an unreadable actor.toml is a problem, raised above
    return ActorFiles(root, meta["name"], meta["fps"], meta["source_size"], meta["crop"], shots)
