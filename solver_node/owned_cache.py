"""Batch outputs that know what made them: whether an earlier run's cache may be skipped, resumed or must be
refused, and the checkpoints that make a resume trustworthy (common.ownership does the bookkeeping).

A cache belongs to the model file that solved it (its sha256: another actor's network, or the same actor's
other seed, is another producer), the footage (input identity) and the crop. A rerun of the same producer
skips a cache only after checking every output file whole (size, frame count, sha256), and resumes a
`.partial` only up to its last checkpoint whose frames still hash as they did; anything else is solved
again. Another producer's cache is refused unless --overwrite. Must never trust a file because of its name.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from pathlib import Path

import numpy as np

from common.atomic import partial_path
from common.ownership import FileRecord, OutputRecord, claim_output, input_identity, sha256_file
from formats.mesh import obj_sequence_paths
from formats.pointcache import PC2_HEADER_BYTES, read_npy, read_pc2
from formats.usd import usd_sample_count

log = logging.getLogger("solver_node.batch")

PRODUCER = "solver-node batch"


def model_identity(model) -> str:
    """sha256 of the model file that actually runs (the int8 one when int8 runs), computed once per model."""
    cached = getattr(model, "_owned_sha256", None)
    if cached is None:
        cached = sha256_file(model.run_path)
        model._owned_sha256 = cached
    return cached


def output_frame_count(path: Path) -> int:
    """Frames in a finished output, read in its own format (a truncated PC2 or npy raises)."""
    path = Path(path)
    if path.suffix == ".pc2":
        return len(read_pc2(path))
    if path.suffix == ".npy":
        return len(read_npy(path))
    if path.suffix == ".usdc":
        return usd_sample_count(path)
    if path.suffix == ".csv":  # a weights CSV: a header row, then one row per frame
        with open(path) as fh:
            return sum(1 for _ in fh) - 1
    return len(obj_sequence_paths(path))


class OwnedCache:
    """One input's cache in an output folder, claimed for this model, footage and crop."""

    def __init__(
        self,
        out_dir: Path,
        name: str,
        model,
        source_path: Path,
        crop,
        outputs: list[Path],
        overwrite: bool,
        result_options: dict | None = None,
    ):
        self.out_dir, self.name, self.outputs = Path(out_dir), name, list(outputs)
        self.pc2_path = self.out_dir / f"{name}.pc2"
        self.frame_bytes = int(model.card.vertex_count) * 12
        self.record = OutputRecord(
            PRODUCER,
            model_sha256=model_identity(model),
            actor=model.card.actor,
            input_digest=input_identity(source_path),
            options={"crop": ",".join(str(int(v)) for v in crop), **(result_options or {})},
        )
        journal = [self.pc2_path, *self.outputs]
        self.claim = claim_output(self.out_dir, name, self.record, paths=journal, overwrite=overwrite)
        self._hash = hashlib.sha256()

    def already_solved(self) -> bool:
        """The same producer finished this cache, and every requested output is still whole."""
        if self.claim.status != "complete":
            return False
        recorded = {f.path for f in self.claim.previous.files}
        missing = [p for p in self.outputs if p.relative_to(self.out_dir).as_posix() not in recorded]
        problems = self.claim.verify_complete(output_frame_count)
        if problems or missing:
            why = "; ".join(problems) if problems else f"{', '.join(p.name for p in missing)} not written then"
            log.warning("%s: the earlier result cannot be trusted (%s); solving it again", self.name, why)
            return False
        return True

    def start_frame(self) -> int:
        """Frames of an interrupted run of this producer that are intact (the .partial is cut to them); 0 when
        there are none. Claims the output for this run either way."""
        partial = partial_path(self.pc2_path)
        start = 0
        if self.claim.status == "resume" and partial.exists():
            if self.claim.verify_prefix(partial, PC2_HEADER_BYTES, self.frame_bytes):
                start = self.claim.previous.frames
                with open(partial, "r+b") as fh:
                    fh.truncate(PC2_HEADER_BYTES + start * self.frame_bytes)
                    os.fsync(fh.fileno())
                self._hash = _prefix_hash(partial, start * self.frame_bytes)
            else:
                log.warning("%s does not match its last checkpoint; solving from frame 0", partial)
        if start == 0:
            with contextlib.suppress(FileNotFoundError):
                partial.unlink()  # another producer's, a damaged one, or one --overwrite discards
        self.claim.begin(frames=start, prefix_sha256=self._hash.hexdigest())
        return start

    def appended(self, vertices: np.ndarray) -> None:
        """Frames just handed to the PC2 writer (the same bytes it writes)."""
        self._hash.update(np.ascontiguousarray(vertices, dtype="<f4").tobytes())

    def checkpoint(self, frames: int) -> None:
        """After the writer's flush: `frames` frames are durable and may be resumed from."""
        self.claim.checkpoint(frames, self._hash.hexdigest())

    def complete(self, frames: int) -> None:
        self.claim.complete([FileRecord.of(self.out_dir, p, frames) for p in self.outputs], frames)


def _prefix_hash(path: Path, length: int):
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        fh.seek(PC2_HEADER_BYTES)
        while length > 0:
            chunk = fh.read(min(1 << 20, length))
            if not chunk:
                break
            digest.update(chunk)
            length -= len(chunk)
    return digest
