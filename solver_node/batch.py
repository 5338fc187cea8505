"""Batch mode: every frame of videos, image sequences or recorded takes, in order, into point caches.

Per input: a producer thread decodes and preprocesses (formats.media + formats.preprocess with
the card's crop, or formats.take.TakeReader frames) into batches while the model solves the previous
one; results stream into `<out>/<name>.pc2.partial` (formats.pointcache.PC2Writer), which doubles as the
resume journal: a rerun of the same model on the same footage after a crash or kill continues after the
last checkpoint whose frames still hash as they did; another model's cache is refused (solver_node.owned_cache,
with the folder's lock: one writer at a time). When the input
is exhausted the frame count is checked against the source, the PC2 is renamed into place and the
.npy / OBJ sequence / USD are written from it (each via a temporary name). Must never leave a final-named
file that is incomplete, nor write a cache whose frame count differs from its input's.
"""

import contextlib
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.errors import FacecapError
from common.ownership import OutputLock
from formats.media import MediaError, open_frames
from formats.mesh import Mesh, write_obj_sequence
from formats.pointcache import NpyStreamWriter, PC2Writer, PointCacheError, read_pc2, read_pc2_header
from formats.preprocess import preprocess
from formats.take import MANIFEST, TakeError, TakeReader
from formats.usd import BlendShapes, require_usd, write_usd
from formats.weights_csv import needs_rig_csv, write_livelink_csv, write_rig_csv
from solver_node.filtering import FilterSettings
from solver_node.model import SolverModel
from solver_node.owned_cache import PRODUCER, OwnedCache
from solver_node.rig import RigOutput, parse_vertex_filter, parse_weight_filter, timecodes, vertex_filter

log = logging.getLogger("solver_node.batch")

FORMATS = ("pc2", "npy", "obj", "usd", "weights-csv")
FLUSH_INTERVAL_S = 2.0  # how much solved work a kill can cost at most
CHECKPOINT_FRAMES = 256  # ... and at most this many frames: a resume starts from the last checkpoint
PREFETCH_BATCHES = 3
NPY_COPY_FRAMES = 1024  # frames per chunk when the .npy is written from the finished PC2
CPU_BATCH_CANDIDATES = (1, 4, 8, 16)
GPU_BATCH_CANDIDATES = (8, 32, 64, 128)


class BatchError(FacecapError, RuntimeError):
    """An input that cannot be solved completely; names the file and, where known, the frame."""


@dataclass
class BatchResult:
    source: Path
    frames: int
    outputs: list[Path] = field(default_factory=list)
    resumed_from: int = 0
    skipped: bool = False  # already complete from an earlier run


def parse_formats(text: str) -> list[str]:
    names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    unknown = [n for n in names if n not in FORMATS]
    if unknown or not names:
        raise ValueError(f"formats {names!r}: expected a comma-separated subset of {list(FORMATS)}")
    return names


# --- inputs ---------------------------------------------------------------------------------------


class SolveInput:
    """One input, seen as a sequence of preprocessed (H, W) uint8 images: frame_count and iter(start, stop).

    Opened from the model card alone (input size, crop, source size), so the farm's driver can check inputs
    without an onnxruntime session of its own."""

    def __init__(self, path: Path, card, crop=None):
        self.path = path
        self.hw = tuple(card.input_hw)
        self._take = None
        self._source = None
        if path.is_dir() and _is_take(path):
            try:
                self._take = TakeReader(path)
            except TakeError as error:
                raise BatchError(str(error)) from None
            for problem in self._take.problems:
                log.warning("%s: %s", path, problem)
            if tuple(self._take.image_hw) == self.hw:
                self._kind = "frames"
            elif self._take.has_raw:
                self._kind = "raw"  # preprocess the raw camera frames with the model's crop instead
            else:
                raise BatchError(
                    f"{path}: take frames are {self._take.image_hw[0]}x{self._take.image_hw[1]} but "
                    f"the model takes {self.hw[0]}x{self.hw[1]} and the take has no raw frames to "
                    f"preprocess again"
                )
            self.frame_count = self._take.frame_count
            self.fps = self._take.fps
            self.start_timecode = self._take.read(0).header.timecode if self.frame_count else None
            self.crop = tuple(crop) if crop else tuple(self._take.crop)
        else:
            try:
                self._source = open_frames(path)
            except MediaError as error:
                raise BatchError(str(error)) from None
            self.frame_count = self._source.frame_count
            self.fps = self._source.fps
            self.start_timecode = None
            self.crop = tuple(crop) if crop else tuple(card.crop)
            size = tuple(self._source.size)
            if crop is None and size != tuple(card.source_size):
                raise BatchError(
                    f"{path}: frames are {size[0]}x{size[1]} but the model was trained on "
                    f"{card.source_size[0]}x{card.source_size[1]} footage (card source_size)"
                    f" with crop {self.crop}; pass --crop x,y,w,h for this footage"
                )
            x, y, w, h = self.crop
            if x < 0 or y < 0 or x + w > size[0] or y + h > size[1]:
                self._source.close()
                raise BatchError(f"{path}: crop {self.crop} does not fit inside the {size[0]}x{size[1]} frames")
            # Every input is checked before any is solved, but decoders stay closed until their turn: a
            # night's batch of hundreds of shots must not hold hundreds of open videos.
            self._source.close()
            self._source = None
        self.name = path.stem if path.is_file() else path.name

    def iter(self, start: int, stop: int | None = None):
        stop = self.frame_count if stop is None else min(stop, self.frame_count)
        if self._take is not None:
            index = start
            for frame in self._take.iter(start, kind=self._kind):
                if index >= stop:
                    return
                image = frame.image
                if self._kind == "raw":
                    image = preprocess(image, self.crop, self.hw)
                elif image.ndim == 3:
                    image = image[:, :, 0]
                yield image
                index += 1
        else:
            self._source = open_frames(self.path)
            try:
                for frame in self._source.iter(start, stop):
                    yield preprocess(frame, self.crop, self.hw)
            finally:
                self.close()

    def close(self):
        if self._source is not None:
            self._source.close()
            self._source = None


def _is_take(path: Path) -> bool:
    return (path / MANIFEST).is_file()


def frame_batches(source: SolveInput, start: int, stop: int | None, batch_size: int):
    """(first_index, images (N, H, W)) batches of frames start..stop: batch and farm cut frames into the same
    batches, so the same frames meet the same onnxruntime runs and the vertices come out bit-identical."""
    images, first, index = [], start, start
    for image in source.iter(start, stop):
        images.append(image)
        index += 1
        if len(images) == batch_size:
            yield first, np.stack(images)
            images, first = [], index
    if images:
        yield first, np.stack(images)


def _producer(source: SolveInput, start: int, batch_size: int, out: queue.Queue, stop: threading.Event):
    """frame_batches into a queue; None at the end, an exception on error."""
    try:
        for item in frame_batches(source, start, None, batch_size):
            if stop.is_set():
                return
            out.put(item)
        out.put(None)
    except Exception as error:  # handed to the solving thread, which reports it with the file name
        out.put(error)


# --- solving --------------------------------------------------------------------------------------


def rig_filters(card, model_path, formats, rig: bool, rig_filter: str, vertex_filter: str):
    """(RigOutput or None, vertex FilterSettings or None) for the --rig / --rig-filter / --vertex-filter options."""
    rig_output = RigOutput.from_card(card, parse_weight_filter(rig_filter)) if rig else None
    if "weights-csv" in formats and rig_output is None:
        raise BatchError(
            f"{model_path}: --formats weights-csv needs the model's rig, but "
            + ("--no-rig was given" if not rig else "this model has none (export it from an actor_dir with rig/)")
        )
    return rig_output, parse_vertex_filter(vertex_filter)


def open_inputs(inputs: list[Path], card, crop, formats) -> list[SolveInput]:
    """Every input opened and checked before any is solved: a night's batch must not fail at its first write."""
    sources = [SolveInput(Path(p), card, crop) for p in inputs]
    names = [s.name for s in sources]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise BatchError(f"inputs {duplicates} would write the same output names; give them distinct names")
    if "usd" in formats:
        try:
            for source in sources:
                require_usd(source.frame_count, card.vertex_count, str(source.path))
        except PointCacheError as error:
            raise BatchError(str(error)) from None
    return sources


def solve_inputs(
    model: SolverModel,
    inputs: list[Path],
    out_dir: Path,
    *,
    batch_size: int = 0,
    formats=("pc2", "npy"),
    overwrite: bool = False,
    crop=None,
    progress: bool = True,
    rig: bool = True,
    rig_filter: str = "default",
    vertex_filter: str = "off",
) -> list[BatchResult]:
    out_dir = Path(out_dir)
    filters = rig_filters(model.card, model.path, formats, rig, rig_filter, vertex_filter)
    with OutputLock(out_dir, PRODUCER):  # one writer per folder: a second run is refused naming this one
        return _solve_locked(model, inputs, out_dir, batch_size, formats, overwrite, crop, progress, filters)


def _solve_locked(
    model, inputs, out_dir: Path, batch_size, formats, overwrite: bool, crop, progress, filters=(None, None)
) -> list:
    sources = open_inputs(inputs, model.card, crop, formats)
    if batch_size <= 0:
        gpu = model.provider != "CPUExecutionProvider"
        batch_size = model.choose_batch_size(GPU_BATCH_CANDIDATES if gpu else CPU_BATCH_CANDIDATES)
        log.info("batch size %d (fastest measured)", batch_size)
    model.warm_up({1, batch_size})
    results = []
    for source in sources:
        try:
            results.append(_solve_one(model, source, out_dir, batch_size, list(formats), overwrite, progress, *filters))
        finally:
            source.close()
    return results


def _solve_one(
    model,
    source: SolveInput,
    out_dir: Path,
    batch_size: int,
    formats: list[str],
    overwrite: bool,
    progress: bool,
    rig_output: RigOutput | None = None,
    vertex_settings: FilterSettings | None = None,
) -> BatchResult:
    pc2_path = out_dir / f"{source.name}.pc2"
    outputs = output_paths(out_dir, source.name, formats, rig_output)
    result = BatchResult(source.path, source.frame_count, outputs)
    owned = OwnedCache(
        out_dir,
        source.name,
        model,
        source.path,
        source.crop,
        outputs,
        overwrite,
        result_options(rig_output, vertex_settings),
    )
    if owned.already_solved():
        log.info(
            "%s: already solved (%d frames in %s); skipping",
            source.path,
            source.frame_count,
            ", ".join(map(str, outputs)),
        )
        result.skipped = True
        return result
    vertex_count = model.card.vertex_count
    owned.start_frame()
    try:
        writer = PC2Writer(pc2_path, vertex_count, resume=True)
    except PointCacheError as error:
        raise BatchError(f"{error}; rerun with --overwrite to discard it") from None
    start = writer.sample_count
    if start > source.frame_count:
        writer.abandon()
        raise BatchError(
            f"{writer.partial} holds {start} frames but {source.path} has only {source.frame_count}; "
            f"it belongs to other footage: rerun with --overwrite"
        )
    result.resumed_from = start
    if start:
        log.info("%s: resuming after frame %d of %d", source.path, start, source.frame_count)

    batches: queue.Queue = queue.Queue(maxsize=PREFETCH_BATCHES)
    stop = threading.Event()
    producer = threading.Thread(
        target=_producer, args=(source, start, batch_size, batches, stop), name=f"decode-{source.name}", daemon=True
    )
    producer.start()
    bar = tqdm(
        total=source.frame_count,
        initial=start,
        unit="frame",
        desc=source.name,
        disable=not progress,
        dynamic_ncols=True,
        smoothing=0.1,
    )
    done = start
    last_flush, last_checkpoint = time.monotonic(), start
    smooth = vertex_smoother(model.card, vertex_settings, source.fps)
    try:
        while True:
            item = batches.get()
            if item is None:
                break
            if isinstance(item, Exception):
                raise BatchError(f"{source.path}: reading frames after frame {done} failed: {item}") from item
            first, images = item
            if first != done:
                raise BatchError(f"{source.path}: internal order error, expected frame {done}, got {first}")
            vertices, _ = model.solve(images)
            if smooth is not None:  # a resumed run starts the filter afresh at its first frame
                vertices = smooth(vertices, first)
            writer.append(vertices)
            owned.appended(vertices)
            done += len(images)
            bar.update(len(images))
            if time.monotonic() - last_flush > FLUSH_INTERVAL_S or done - last_checkpoint >= CHECKPOINT_FRAMES:
                writer.flush()
                owned.checkpoint(writer.sample_count)
                last_flush, last_checkpoint = time.monotonic(), done
        if done != source.frame_count or writer.sample_count != source.frame_count:
            raise BatchError(
                f"{source.path}: {source.frame_count} frames declared but {done} decoded and "
                f"{writer.sample_count} solved; the cache stays partial ({writer.partial})"
            )
        writer.close()
    except BaseException:
        stop.set()
        _drain(batches)
        with contextlib.suppress(OSError, ValueError):
            writer.flush()  # the .partial keeps every solved frame for the next run to resume from
            owned.checkpoint(writer.sample_count)
        writer.abandon()
        raise
    finally:
        bar.close()
        producer.join(timeout=5)
    finish_outputs(model.card, pc2_path, source, formats, rig_output)
    owned.complete(source.frame_count)
    log.info("%s: %d frames -> %s", source.path, source.frame_count, ", ".join(map(str, outputs)))
    return result


def vertex_smoother(card, settings: FilterSettings | None, fps: float):
    """smooth(vertices (N, V, 3), first_frame) -> filtered vertices, frame after frame in order (the filter has
    state: batch runs it as it solves, the farm as it assembles its chunks); None when filtering is off."""
    step = vertex_filter(card, settings) if settings is not None else None
    if step is None:
        return None
    return lambda vertices, first: np.stack([step(v, (first + i) / fps) for i, v in enumerate(vertices)])


def finish_outputs(card, pc2_path: Path, source: SolveInput, formats: list[str], rig_output=None) -> None:
    """From a closed PC2 of every frame: check it holds one sample per input frame, write the other formats
    beside it, and drop the PC2 where it was only the journal."""
    written = read_pc2_header(pc2_path)["sample_count"]
    if written != source.frame_count:
        raise BatchError(f"{pc2_path}: {written} samples after closing, expected {source.frame_count}")
    write_derived(card, pc2_path, pc2_path.parent, source.name, formats, source.fps, rig_output, source.start_timecode)
    if "pc2" not in formats:
        pc2_path.unlink()


def result_options(rig_output: RigOutput | None, vertex_settings: FilterSettings | None) -> dict:
    """The options besides model, footage and crop that change what a cache holds (compared on a rerun)."""
    options = {}
    if vertex_settings is not None and vertex_settings.enabled:
        options["vertex_filter"] = repr(vertex_settings.groups)
    if rig_output is not None and rig_output.weight_filter.enabled:
        options["rig_filter"] = repr(rig_output.weight_filter.groups)
    return options


def output_paths(out_dir: Path, name: str, formats: list[str], rig_output: RigOutput | None = None) -> list[Path]:
    paths = {
        "pc2": [out_dir / f"{name}.pc2"],
        "npy": [out_dir / f"{name}.npy"],
        "obj": [out_dir / f"{name}_obj"],
        "usd": [out_dir / f"{name}.usdc"],
        "weights-csv": [out_dir / f"{name}_weights.csv"],
    }
    if rig_output is not None and needs_rig_csv(rig_output.rig):
        paths["weights-csv"].append(out_dir / f"{name}_rig.csv")
    return [p for f in formats for p in paths[f]]


def _rig_weights(rig_output: RigOutput, vertices, fps: float) -> np.ndarray:
    """(T, N) weights of the finished cache, solved a chunk at a time, filtered as online would."""
    chunks = [
        rig_output.solve.solve_many(vertices[i : i + NPY_COPY_FRAMES]) for i in range(0, len(vertices), NPY_COPY_FRAMES)
    ]
    return rig_output.filter_many(np.concatenate(chunks), np.arange(len(vertices)) / fps)


def write_derived(
    card,
    pc2_path: Path,
    out_dir: Path,
    name: str,
    formats: list[str],
    fps: float,
    rig_output: RigOutput | None = None,
    start_timecode=None,
) -> None:
    """The .npy, OBJ sequence and USD, from the finished PC2 (memory-mapped, chunked: never the whole shot
    in RAM, except inside USD's own writer, whose size require_usd bounded)."""
    vertices = read_pc2(pc2_path)
    if "npy" in formats:
        writer = NpyStreamWriter(out_dir / f"{name}.npy", card.vertex_count)
        try:
            for i in range(0, len(vertices), NPY_COPY_FRAMES):
                writer.append(vertices[i : i + NPY_COPY_FRAMES])
            writer.close()
        except BaseException:
            writer.abandon()
            raise
    mesh = Mesh(card.rest, card.triangles.astype(np.int32), card.mask.astype(bool), dict(card.regions))
    if "obj" in formats:
        write_obj_sequence(out_dir / f"{name}_obj", vertices, mesh, overwrite=True)
    weights = None
    if rig_output is not None and ("weights-csv" in formats or "usd" in formats):
        weights = _rig_weights(rig_output, vertices, fps)
    if "weights-csv" in formats:
        codes = timecodes(len(weights), fps, start_timecode)
        write_livelink_csv(out_dir / f"{name}_weights.csv", rig_output.rig, weights, codes)
        if needs_rig_csv(rig_output.rig):
            write_rig_csv(out_dir / f"{name}_rig.csv", rig_output.rig, weights, codes)
    if "usd" in formats:
        shapes = None if weights is None else BlendShapes(rig_output.rig.names, card.rig_deltas, weights)
        write_usd(
            out_dir / f"{name}.usdc",
            vertices,
            mesh,
            fps,
            metadata={"model_id": card.model_id, "topology_hash": card.topology_hash, "actor": card.actor},
            blend_shapes=shapes,
        )


def _drain(q: queue.Queue) -> None:
    while True:
        try:
            q.get_nowait()
        except queue.Empty:
            return
