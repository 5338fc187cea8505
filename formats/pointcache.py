"""Per-frame vertex caches: PC2 point caches (Maya, 3ds Max, Blender, Houdini read them) and .npy.

PC2 layout (little-endian): 12 bytes "POINTCACHE2\\0", int32 version (1), int32 point count,
float32 start frame, float32 sample rate, int32 sample count, then float32 x, y, z per point per
sample. Readers memory-map, so a long take is never read whole. Writers write `<path>.partial` and
rename on completion; must never leave a final-named file that is incomplete.
"""

from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path

import numpy as np

from common.atomic import atomic_write, commit, named, partial_path
from common.errors import FacecapError

PC2_MAGIC = b"POINTCACHE2\0"
PC2_VERSION = 1
PC2_HEADER = struct.Struct("<12siiffi")  # magic, version, points, start frame, sample rate, samples
PC2_HEADER_BYTES = PC2_HEADER.size  # 32
_SAMPLE_COUNT_OFFSET = 28
NPY_HEADER_BYTES = 128  # fixed so a streamed .npy can have its shape patched in place


class PointCacheError(FacecapError, ValueError):
    """A point cache that does not match its published layout; names the file and field."""


def read_pc2_header(path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(PC2_HEADER_BYTES)
    except OSError as exc:
        raise PointCacheError(f"{path}: cannot read: {exc.strerror}") from None
    if len(raw) < PC2_HEADER_BYTES:
        raise PointCacheError(f"{path}: {len(raw)} bytes, shorter than the 32-byte PC2 header")
    magic, version, points, start, rate, samples = PC2_HEADER.unpack(raw)
    if magic != PC2_MAGIC:
        raise PointCacheError(f"{path}, field signature: expected b'POINTCACHE2\\x00', got {magic!r}")
    if version != PC2_VERSION:
        raise PointCacheError(f"{path}, field version: expected 1, got {version}")
    if points <= 0 or samples < 0:
        raise PointCacheError(f"{path}, header: point count {points} / sample count {samples} invalid")
    return {"point_count": points, "start_frame": start, "sample_rate": rate, "sample_count": samples}


def read_pc2(path, mmap: bool = True) -> np.ndarray:
    """-> (T, V, 3) float32, memory-mapped read-only unless mmap=False; checks the file length."""
    path = Path(path)
    header = read_pc2_header(path)
    frames, points = header["sample_count"], header["point_count"]
    expected = PC2_HEADER_BYTES + frames * points * 12
    actual = path.stat().st_size
    if actual != expected:
        complete = (actual - PC2_HEADER_BYTES) // (points * 12)
        raise PointCacheError(
            f"{path}: {actual} bytes but the header promises {frames} samples x {points} points "
            f"({expected} bytes); truncated or padded (complete samples on disk: {complete})"
        )
    if frames == 0:
        return np.zeros((0, points, 3), dtype=np.float32)
    data = np.memmap(path, dtype="<f4", mode="r", offset=PC2_HEADER_BYTES, shape=(frames, points, 3))
    return data if mmap else np.array(data, dtype=np.float32)


def write_pc2(path, vertices, start_frame: float = 0.0, sample_rate: float = 1.0) -> None:
    """Write (T, V, 3) cm positions as a PC2 file (atomically)."""
    vertices = np.asarray(vertices)
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise PointCacheError(f"{path}: vertices must be (T, V, 3), got {vertices.shape}")
    with PC2Writer(path, vertices.shape[1], start_frame, sample_rate) as writer:
        writer.append(vertices)


class _StreamingCache:
    """Frames appended to `<path>.partial`; close() writes the final header, fsyncs and renames to `path`,
    so a half-written cache never looks complete. Subclasses say where the header goes."""

    sample_count: int
    point_count: int

    def _final_header(self) -> tuple[int, bytes]:
        """(offset, bytes) to write over the provisional header once the sample count is known."""
        raise NotImplementedError

    def append(self, frames) -> None:
        """Append one (V,3) sample or a (T,V,3) block."""
        if self._fh is None:
            raise PointCacheError(f"{self.path}: writer already closed")
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        if frames.ndim != 3 or frames.shape[1:] != (self.point_count, 3):
            raise PointCacheError(f"{self.path}: samples must be (T, {self.point_count}, 3), got {frames.shape}")
        try:
            self._fh.write(np.ascontiguousarray(frames, dtype="<f4").tobytes())
        except OSError as error:  # a full disk: name the file, so the command says so in one line
            raise named(error, self.partial) from None
        self.sample_count += len(frames)

    def close(self) -> None:
        if self._fh is None:
            return
        offset, header = self._final_header()
        try:
            self._fh.seek(offset)
            self._fh.write(header)
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError as error:
            self.abandon()
            raise named(error, self.partial) from None
        self._fh.close()
        self._fh = None
        commit(self.partial, self.path)

    def abandon(self) -> None:
        """Stop without completing: the .partial stays on disk (PC2Writer can resume it)."""
        if self._fh is not None:
            with contextlib.suppress(OSError):  # what a full disk refused is lost; the rest stays in the .partial
                self._fh.flush()
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abandon()


class PC2Writer(_StreamingCache):
    """Streams samples into `<path>.partial`; close() fixes the sample count and renames to `path`.

    resume=True continues an interrupted `.partial` (same point count, start frame and rate): the
    sample count comes from the file length, a half-written trailing sample is cut off, and
    `.sample_count` tells the caller how many frames are already safe so it can skip them.
    """

    def __init__(
        self, path, point_count: int, start_frame: float = 0.0, sample_rate: float = 1.0, resume: bool = False
    ):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.point_count = int(point_count)
        self.start_frame = float(start_frame)
        self.sample_rate = float(sample_rate)
        if self.point_count <= 0:
            raise PointCacheError(f"{self.path}: point_count must be > 0, got {point_count}")
        self._sample_bytes = self.point_count * 12
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume and self.partial.exists():
            self._fh = open(self.partial, "r+b")
            self.sample_count = self._resume_state()
            self._fh.truncate(PC2_HEADER_BYTES + self.sample_count * self._sample_bytes)
            self._fh.seek(0, os.SEEK_END)
        else:
            self._fh = open(self.partial, "wb")
            self.sample_count = 0
            self._write_header()
        self.resumed_from = self.sample_count

    def _resume_state(self) -> int:
        raw = self._fh.read(PC2_HEADER_BYTES)
        if len(raw) < PC2_HEADER_BYTES:  # died before the header hit the disk: start over
            self._fh.seek(0)
            self._fh.truncate(0)
            self._write_header()
            return 0
        magic, version, points, start, rate, _ = PC2_HEADER.unpack(raw)
        if magic != PC2_MAGIC or version != PC2_VERSION:
            self._fh.close()
            raise PointCacheError(f"{self.partial}: not a PC2 file, cannot resume")
        if points != self.point_count or start != np.float32(self.start_frame) or rate != np.float32(self.sample_rate):
            self._fh.close()
            raise PointCacheError(
                f"{self.partial}: cannot resume: file has {points} points, start {start}, rate {rate}; "
                f"asked for {self.point_count} points, start {self.start_frame}, rate {self.sample_rate}"
            )
        size = os.fstat(self._fh.fileno()).st_size
        return (size - PC2_HEADER_BYTES) // self._sample_bytes

    def _write_header(self):
        self._fh.write(PC2_HEADER.pack(PC2_MAGIC, PC2_VERSION, self.point_count, self.start_frame, self.sample_rate, 0))

    def flush(self) -> None:
        """Make every sample so far durable, and the .partial a valid PC2 of them (for inspection)."""
        if self._fh is not None:
            offset, header = self._final_header()
            self._fh.seek(offset)
            self._fh.write(header)
            self._fh.seek(0, os.SEEK_END)
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def _final_header(self) -> tuple[int, bytes]:
        return _SAMPLE_COUNT_OFFSET, struct.pack("<i", self.sample_count)


def read_npy(path, mmap: bool = True) -> np.ndarray:
    """Load a .npy (memory-mapped read-only by default); raises PointCacheError naming the file."""
    path = Path(path)
    try:
        loaded = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise PointCacheError(f"{path}: unreadable or truncated .npy: {exc}") from None
    if not isinstance(loaded, np.ndarray):  # np.load opens an .npz archive whatever the file is called
        loaded.close()
        raise PointCacheError(f"{path}: an .npz archive saved under a .npy name; expected one array (numpy.save)")
    return loaded


def write_npy(path, array) -> None:
    """np.save via `<path>.partial` + rename, so a crash leaves no half-written final file."""
    with atomic_write(path, "wb") as fh:
        np.save(fh, np.asarray(array), allow_pickle=False)


def _npy_header(shape: tuple[int, ...]) -> bytes:
    # NPY 1.0: magic, version, uint16 header length, a Python-literal dict padded with spaces to
    # a fixed total, ending in "\n". A fixed 128 bytes lets NpyStreamWriter patch the shape later.
    shape_text = repr(tuple(int(s) for s in shape))
    text = "{'descr': '<f4', 'fortran_order': False, 'shape': " + shape_text + ", }"
    body_len = NPY_HEADER_BYTES - 10
    if len(text) + 1 > body_len:
        raise PointCacheError(f"shape {shape} too long for a fixed npy header")
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", body_len) + (text.ljust(body_len - 1) + "\n").encode("latin1")


class NpyStreamWriter(_StreamingCache):
    """Streams (V,3) float32 frames into a .npy whose shape is set at close (via `.partial` + rename)."""

    def __init__(self, path, point_count: int):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.point_count = int(point_count)
        self.sample_count = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.partial, "wb")
        self._fh.write(_npy_header((0, self.point_count, 3)))

    @property
    def frame_count(self) -> int:
        return self.sample_count

    def _final_header(self) -> tuple[int, bytes]:
        return 0, _npy_header((self.sample_count, self.point_count, 3))
