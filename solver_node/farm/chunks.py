"""Split inputs into chunks of frames, and keep each finished chunk's vertices on disk until assembly.

A chunk is a frame range [start, stop) of one input: in a video the worker seeks by frame index
(formats.media checks the seek landed on that frame and decodes from the start where it did not), in an
image sequence it reads those files, in a take it reads those records from the segments they lie in.
Chunk boundaries fall on multiples of the solve batch size, so every chunk is cut into the same
onnxruntime runs as `solver-node batch` makes of the whole input, which is what keeps the output bytes
identical. Must never hold a whole input's vertices in memory, nor leave a chunk file that looks finished
but is not (each is written through common.atomic).
"""

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import PARTIAL_SUFFIX, atomic_write
from formats.pointcache import PointCacheError, read_npy, write_npy

log = logging.getLogger("solver_node.farm")

DEFAULT_CHUNK_FRAMES = 512
CHUNK_DIR_SUFFIX = ".chunks"
PLAN_FILE = "plan.json"


@dataclass(frozen=True)
class Chunk:
    """Frames [start, stop) of the input at `path` (absolute: every worker opens it by that path)."""

    path: str
    name: str
    start: int
    stop: int

    @property
    def frames(self) -> int:
        return self.stop - self.start

    @property
    def file_name(self) -> str:
        return f"{self.start:09d}-{self.stop:09d}.npy"


def chunk_frames_for(chunk_frames: int, batch_size: int) -> int:
    """chunk_frames rounded up to a whole number of solve batches."""
    batches = max(1, -(-int(chunk_frames) // int(batch_size)))
    return batches * int(batch_size)


def plan_chunks(path: Path, name: str, frame_count: int, chunk_frames: int) -> list[Chunk]:
    return [
        Chunk(str(path), name, start, min(start + chunk_frames, frame_count))
        for start in range(0, frame_count, chunk_frames)
    ]


def chunk_dir(out_dir: Path, name: str) -> Path:
    return Path(out_dir) / f"{name}{CHUNK_DIR_SUFFIX}"


class ChunkStore:
    """The chunk folder of one input: `<out>/<name>.chunks/plan.json` plus one `.npy` per finished chunk.

    plan.json records what the chunks were solved with (model, precision file, batch size, chunk size,
    frame count, crop); a folder left by a different plan is discarded rather than mixed in, so a resumed
    run never assembles vertices of two models or two cuttings."""

    def __init__(self, out_dir: Path, name: str, plan: dict):
        self.dir = chunk_dir(out_dir, name)
        self.plan = plan
        existing = self.dir / PLAN_FILE
        if self.dir.exists():
            try:
                old = json.loads(existing.read_text())
            except (OSError, json.JSONDecodeError):
                old = None
            if old != plan:
                log.warning("%s: left by a different run (%s); solving its chunks again", self.dir, _diff(old, plan))
                shutil.rmtree(self.dir)
        if not self.dir.exists():
            self.dir.mkdir(parents=True)
            with atomic_write(existing, "w") as fh:
                json.dump(plan, fh, indent=1, sort_keys=True)
        self.remove_partials()

    def remove_partials(self) -> None:
        """Chunk files a killed worker was writing (never under a final name, but no use to anyone)."""
        for leftover in self.dir.glob(f"*{PARTIAL_SUFFIX}"):
            leftover.unlink(missing_ok=True)

    def path(self, chunk: Chunk) -> Path:
        return self.dir / chunk.file_name

    def is_done(self, chunk: Chunk, vertex_count: int) -> bool:
        """A chunk file of exactly its frames: only complete files ever get the final name, but a file
        from a crashed disk or a hand edit must not slip in."""
        try:
            return read_npy(self.path(chunk)).shape == (chunk.frames, vertex_count, 3)
        except (PointCacheError, OSError, ValueError):
            return False

    def read(self, chunk: Chunk) -> np.ndarray:
        return read_npy(self.path(chunk))

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def write_chunk(path: Path, vertices: np.ndarray) -> None:
    write_npy(path, np.ascontiguousarray(vertices, np.float32))


def _diff(old: dict | None, new: dict) -> str:
    if old is None:
        return "no readable plan.json"
    changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed)
