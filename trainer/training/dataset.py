"""Training and validation data: every frame preprocessed once into a cached uint8 array, plus the meshes.

Decoding 1200x1600 video every epoch would starve the network, so each split's frames go through the
project's one preprocessing function (`formats.preprocess.preprocess`, the same the capture node
runs live) once, into `<cache>/<actor>-<split>-<key>.npy`. The key hashes the actor's content (shot
files' names, sizes, mtimes and first 64 KiB), the crop, the input size and the preprocessing code,
so any change makes a new cache entry and a stale one is never read.

Must never: preprocess differently from formats.preprocess, augment validation frames, or leave
a half-written cache file under its final name.
"""

import hashlib
import inspect
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from common.atomic import commit, named, partial_path
from common.errors import FacecapError
from common.names import safe_name
from formats import preprocess as preprocess_module
from formats.preprocess import preprocess
from trainer.training.augment import AugmentRanges, augment, sample_rng
from trainer.training.schedule import augmentation_strength

CACHE_FORMAT = 1
log = logging.getLogger(__name__)


class FrameCacheError(FacecapError, ValueError):
    """Frames that cannot be cached as the actor declares them; the message names the file."""

    def __init__(self, message: str, shot: str | None = None):
        super().__init__(message if shot is None else f"shot {shot}: {message}")


@dataclass
class FrameSet:
    """One split: images (T, H, W) uint8 (memory-mapped), vertices (T, V, 3) cm, and the shot layout."""

    images: np.ndarray
    vertices: np.ndarray
    shot_names: list[str] = field(default_factory=list)
    shot_starts: list[int] = field(default_factory=list)  # first frame of each shot; len = shots

    def __len__(self) -> int:
        return len(self.images)

    def shot_slices(self) -> list[tuple[str, slice]]:
        ends = [*self.shot_starts[1:], len(self)]
        return [(name, slice(a, b)) for name, a, b in zip(self.shot_names, self.shot_starts, ends, strict=True)]

    def subsample(self, max_frames: int) -> "FrameSet":
        """An even subsample (whole set when max_frames is 0 or not smaller); shot layout kept."""
        keep = subsample_indices(len(self), max_frames)
        if keep is None:
            return self
        starts = [int(np.searchsorted(keep, s)) for s in self.shot_starts]
        names = [n for n, s, e in zip(self.shot_names, starts, [*starts[1:], len(keep)], strict=True) if e > s]
        starts = sorted(set(s for s, e in zip(starts, [*starts[1:], len(keep)], strict=True) if e > s))
        return FrameSet(np.asarray(self.images[keep]), np.asarray(self.vertices[keep]), names, starts)


def subsample_indices(count: int, max_frames: int) -> np.ndarray | None:
    """The frames FrameSet.subsample keeps (None: all), so arrays beside a split can follow it."""
    if not max_frames or max_frames >= count:
        return None
    return np.unique(np.linspace(0, count - 1, max_frames).round().astype(np.int64))


def default_cache_dir() -> Path:
    return Path(os.environ.get("FACECAP_CACHE") or Path.home() / ".cache" / "facecap" / "frames")


def _fingerprint_dir(directory: Path, digest) -> None:
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        stat = path.stat()
        digest.update(f"{path.relative_to(directory)}|{stat.st_size}|{stat.st_mtime_ns}|".encode())
        with open(path, "rb") as fh:
            digest.update(fh.read(65536))


def cache_key(actor_dir, shots, crop: tuple, out_hw: tuple) -> str:
    digest = hashlib.sha256()
    digest.update(
        json.dumps(
            {"format": CACHE_FORMAT, "crop": list(crop), "out_hw": list(out_hw), "shots": [s.name for s in shots]}
        ).encode()
    )
    # The preprocessing code is part of the key: a fix there must not be masked by old cached frames.
    digest.update(inspect.getsource(preprocess_module).encode())
    actor_dir = Path(actor_dir)
    for name in ("actor.toml", "mesh.obj"):
        if (actor_dir / name).is_file():
            digest.update((actor_dir / name).read_bytes())
    for shot in shots:
        shot_dir = Path(getattr(shot, "path", None) or getattr(shot, "dir", None) or actor_dir / "shots" / shot.name)
        if shot_dir.is_dir():
            _fingerprint_dir(shot_dir, digest)
    return digest.hexdigest()[:16]


def load_split(actor, actor_dir, shots, out_hw: tuple[int, int], cache_dir=None, split: str = "train") -> FrameSet:
    """Preprocessed images (cached) and meshes of `shots`, concatenated in order."""
    shots = list(shots)
    crop = actor.crop.as_tuple() if hasattr(actor.crop, "as_tuple") else tuple(actor.crop)
    counts = [int(s.frame_count) for s in shots]
    starts = [int(v) for v in np.cumsum([0, *counts])[:-1]]
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
    key = cache_key(actor_dir, shots, crop, out_hw)
    path = cache_dir / f"{safe_name(actor.name)}-{split}-{out_hw[0]}x{out_hw[1]}-{key}.npy"  # names from files
    if not path.is_file():
        _build_cache(path, actor, shots, counts, out_hw, split)
    images = _open_cache(path, (int(sum(counts)), *out_hw))
    if images is None:  # derived data damaged after it was written (a cut copy, a full disk elsewhere): remake it
        log.warning("frame cache %s is damaged or of another shape; rebuilding it", path)
        path.unlink()
        _build_cache(path, actor, shots, counts, out_hw, split)
        images = _open_cache(path, (int(sum(counts)), *out_hw))
    vertices = (
        np.concatenate([np.asarray(s.vertices(), np.float32) for s in shots])
        if shots
        else np.zeros((0, len(actor.template.vertices), 3), np.float32)
    )
    if images is None or len(images) != len(vertices):
        raise FrameCacheError(
            f"{path}: the {split} frame cache does not match the {len(vertices)} meshes of {actor_dir}"
        )
    return FrameSet(images, vertices, [s.name for s in shots], starts)


def _open_cache(path: Path, shape: tuple) -> np.ndarray | None:
    """The cache entry memory-mapped, or None when it is not a whole uint8 array of `shape`."""
    try:
        images = np.load(path, mmap_mode="r")
    except (ValueError, OSError, EOFError):
        return None
    if images.dtype != np.uint8 or images.shape != shape:
        return None
    return images


def _build_cache(path: Path, actor, shots, counts, out_hw, split) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path)
    total = int(sum(counts))
    try:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(total, *out_hw))
        with tqdm(total=total, desc=f"preprocess {split} frames", unit="frame", dynamic_ncols=True) as bar:
            row = 0
            for shot, count in zip(shots, counts, strict=True):
                source = shot.open_frames()
                try:
                    seen = 0
                    for frame in source.iter():
                        if seen >= count:
                            break
                        out[row] = preprocess(frame, actor.crop, out_hw)
                        row, seen = row + 1, seen + 1
                        bar.update(1)
                finally:
                    source.close()
                if seen != count:
                    raise FrameCacheError(
                        f"{getattr(shot, 'frames_path', 'frames')}: gave {seen} frames, shot.toml/meshes say {count}",
                        shot=shot.name,
                    )
        out.flush()
        del out
        commit(tmp, path)
    except BaseException as error:
        tmp.unlink(missing_ok=True)
        if isinstance(error, OSError):
            raise named(error, tmp) from None
        raise


def whitening_stats(images: np.ndarray, chunk: int = 1024) -> tuple[float, float]:
    """One mean and one std over all pixels of all training images (SPEC.md "Whitening")."""
    total, sum1, sum2 = 0, 0.0, 0.0
    for start in range(0, len(images), chunk):
        block = np.asarray(images[start : start + chunk], np.float64)
        total += block.size
        sum1 += float(block.sum())
        sum2 += float(np.square(block).sum())
    if total == 0:
        raise ValueError("no training pixels to compute the whitening from")
    mean = sum1 / total
    std = max(float(np.sqrt(max(sum2 / total - mean * mean, 0.0))), 1e-3)
    return mean, std


class EpochSampler(torch.utils.data.Sampler):
    """All frames each epoch in a seeded random order; each item carries (index, epoch, strength).

    The sampler runs in the main process, so the augmentation strength (ramped linearly over the first
    epochs, per sample) reaches the worker processes with each index; nothing in a worker holds state.
    """

    def __init__(self, count: int, seed: int, aug_rampup_epochs: float):
        self.count, self.seed, self.aug_rampup_epochs, self.epoch = int(count), int(seed), aug_rampup_epochs, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.count

    def __iter__(self):
        generator = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        order = torch.randperm(self.count, generator=generator).tolist()
        for position, index in enumerate(order):
            strength = augmentation_strength(self.epoch + position / self.count, self.aug_rampup_epochs)
            yield index, self.epoch, strength


class TrainFrames(torch.utils.data.Dataset):
    """Augmented training pictures; returns (image uint8 (1, H, W), frame index). Meshes stay in the main process."""

    def __init__(self, images: np.ndarray, ranges: AugmentRanges, seed: int):
        self.images, self.ranges, self.seed = images, ranges, int(seed)

    def __len__(self) -> int:
        return len(self.images)

    def __getstate__(self):
        # Workers are spawned (see train.py): pickling a memory-mapped cache would copy every frame into
        # every worker, so a worker re-opens the cache file instead.
        state = dict(self.__dict__)
        if isinstance(self.images, np.memmap) and self.images.filename:
            state["images"] = ("npy-memmap", str(self.images.filename))
        return state

    def __setstate__(self, state):
        images = state["images"]
        if isinstance(images, tuple) and images[0] == "npy-memmap":
            state["images"] = np.load(images[1], mmap_mode="r")
        self.__dict__.update(state)

    def __getitem__(self, key):
        index, epoch, strength = key
        image = augment(np.array(self.images[index]), strength, self.ranges, sample_rng(self.seed, epoch, index))
        return torch.from_numpy(np.ascontiguousarray(image)[None]), index


def worker_init(_worker_id: int) -> None:
    # Workers do cheap OpenCV work; extra threads there would only fight the training step for the cores.

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
