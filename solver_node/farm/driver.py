"""The farm's driver: plan chunks, keep every worker busy, retry what a dead worker dropped, assemble in order.

    solver-node farm --model model.onnx shots/*.mp4 takes/T001 --out caches/ --address auto

The driver opens every input (it must see the footage too, to count frames), skips inputs whose outputs
are already complete, and cuts the rest into chunks (solver_node.farm.chunks). It starts one
ChunkSolver actor per CPU share or GPU, hands each two chunks at a time so none waits for the
driver, and writes nothing but the final caches: workers write chunk files, the driver appends them
in frame order into `<name>.pc2` and derives the other formats with batch mode's own functions, then
checks one output frame per input frame. A worker killed mid-chunk is restarted by Ray and the chunk
handed out again; a rerun after the driver itself was killed finds the finished chunk files and solves
only the rest. Must never assemble a cache from chunks of another plan, nor leave a final-named output
that is incomplete.
"""

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from common.ownership import OutputLock
from formats.model_file import read_card
from formats.pointcache import PC2Writer
from solver_node.batch import (
    CPU_BATCH_CANDIDATES,
    GPU_BATCH_CANDIDATES,
    BatchResult,
    SolveInput,
    finish_outputs,
    open_inputs,
    output_paths,
    result_options,
    rig_filters,
    vertex_smoother,
)
from solver_node.farm.chunks import DEFAULT_CHUNK_FRAMES, Chunk, ChunkStore, chunk_frames_for, plan_chunks
from solver_node.farm.worker import ChunkSolver, FarmError, WorkerSpec
from solver_node.model import ModelError, check_card, int8_sibling
from solver_node.owned_cache import OwnedCache

log = logging.getLogger("solver_node.farm")

ADDRESS_HELP = "auto (the cluster this machine belongs to), ray://HOST:PORT (Ray Client), or local"
IN_FLIGHT_PER_WORKER = 2  # one chunk solving, one queued behind it: no worker waits for the driver
MAX_CHUNK_RETRIES = 3
STOP_WAIT_S = 10.0  # how long a failing job waits for the chunks still being solved
WAIT_S = 0.5  # how often the progress bar is refreshed while no chunk finishes


@dataclass
class FarmReport:
    results: list[BatchResult] = field(default_factory=list)
    workers: list[dict] = field(default_factory=list)
    batch_size: int = 0
    chunk_frames: int = 0
    frames_in: int = 0  # input frames of the inputs solved in this run
    frames_out: int = 0  # samples in the caches this run assembled
    chunks: int = 0
    chunks_already_done: int = 0  # found finished on disk (a rerun after the driver was killed)
    chunks_retried: int = 0  # handed out again after their worker died
    chunk_stats: list[dict] = field(default_factory=list)
    assemble_s: float = 0.0
    run_s: float = 0.0  # from the first chunk handed out to the last cache written (workers started and warm)

    def summary(self) -> str:
        return (
            f"farm: {self.frames_in} frames in, {self.frames_out} frames out; {self.chunks} chunks of "
            f"{self.chunk_frames} frames ({self.chunks_already_done} already done, {self.chunks_retried} retried) "
            f"on {len(self.workers)} workers, batch {self.batch_size}"
        )


def farm_inputs(
    model_path,
    inputs: list,
    out_dir,
    *,
    address: str = "local",
    chunk_frames: int = DEFAULT_CHUNK_FRAMES,
    batch_size: int = 0,
    formats=("pc2", "npy"),
    overwrite: bool = False,
    crop=None,
    provider: str = "auto",
    precision: str = "auto",
    int8_path=None,
    threads: int = 0,
    spin: bool = False,
    expect_topology: str | None = None,
    workers: int = 0,
    cpus_per_worker: float = 1.0,
    progress: bool = True,
    rig: bool = True,
    rig_filter: str = "default",
    vertex_filter: str = "off",
) -> FarmReport:
    """Solve `inputs` on the Ray cluster at `address`; the same outputs as solver_node.batch.solve_inputs."""
    import ray

    model_path = Path(model_path).resolve()
    out_dir = Path(out_dir).resolve()
    card = read_card(model_path)
    check_card(card, model_path, expect_topology, None)
    formats = list(formats)
    rig_output, vertex_settings = rig_filters(card, model_path, formats, rig, rig_filter, vertex_filter)
    with OutputLock(out_dir, "solver-node farm"):  # one writer per folder, as for batch
        sources = open_inputs([Path(p).resolve() for p in inputs], card, crop, formats)
        report = FarmReport()
        _connect(ray, address)
        try:
            gpu_count = int(ray.cluster_resources().get("GPU", 0))
            provider_key = provider if provider != "auto" else ("cuda" if gpu_count else "cpu")
            int8 = _int8_for(model_path, int8_path, precision, provider_key)
            spec = WorkerSpec(str(model_path), int8, provider_key, threads, spin, crop)
            # The outputs' producer is the model file that runs, as in batch mode (the same bytes come out, so a
            # batch rerun skips a farm's finished cache and the other way round); another producer's is refused.
            run_model = RunModel(card, Path(int8 or model_path))
            owned, todo = {}, []
            for source in sources:
                outputs = output_paths(out_dir, source.name, formats, rig_output)
                options = result_options(rig_output, vertex_settings)
                cache = OwnedCache(
                    out_dir, source.name, run_model, source.path, source.crop, outputs, overwrite, options
                )
                if cache.already_solved():
                    log.info("%s: already solved (%d frames); skipping", source.path, source.frame_count)
                    report.results.append(BatchResult(source.path, source.frame_count, outputs, skipped=True))
                else:
                    owned[source.name] = cache
                    todo.append(source)
            if not todo:
                return report
            actors = _start_workers(ray, spec, workers, cpus_per_worker, provider_key != "cpu")
            report.workers = _gather(ray, [a.info.remote() for a in actors], "starting the workers")
            for info in report.workers:
                log.info("%s: %s, %d intra-op threads", info["where"], info["provider"], info["threads"])
            if batch_size <= 0:
                candidates = list(CPU_BATCH_CANDIDATES if provider_key == "cpu" else GPU_BATCH_CANDIDATES)
                batch_size = _gather(ray, [actors[0].choose_batch_size.remote(candidates)], "measuring")[0]
                log.info("batch size %d (fastest measured on %s)", batch_size, report.workers[0]["where"])
            _gather(ray, [a.warm_up.remote(batch_size) for a in actors], "warming up")
            report.batch_size = batch_size
            report.chunk_frames = chunk_frames_for(chunk_frames, batch_size)
            finish = Finish(card, formats, rig_output, vertex_settings)
            _run(ray, actors, spec, todo, owned, out_dir, finish, overwrite, report, progress)
        finally:
            ray.shutdown()
        return report


@dataclass
class Finish:
    """How assembly turns chunks into caches: batch mode's vertex filter, rig output and formats."""

    card: object
    formats: list
    rig_output: object
    vertex_settings: object


@dataclass
class RunModel:
    """What solver_node.owned_cache needs of a model without loading a session on the driver."""

    card: object
    run_path: Path


def _connect(ray, address: str) -> None:
    quiet = {"logging_level": logging.WARNING, "configure_logging": True}
    try:
        if address == "local":  # a Ray of this machine alone: its ports on loopback, no dashboard
            ray.init(include_dashboard=False, _node_ip_address="127.0.0.1", **quiet)
        else:
            ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise FarmError(f"--address {address}: cannot connect to a Ray cluster ({error})") from None


def _int8_for(model_path: Path, int8_path, precision: str, provider_key: str) -> str | None:
    """The int8 model the workers run, decided once here as batch mode decides it (solver_node.model)."""
    if precision == "fp32":
        if int8_path is not None:
            raise ModelError(f"{int8_path}: an int8 model was given but --precision is fp32")
        return None
    if int8_path is not None:
        return str(Path(int8_path).resolve())
    sibling = int8_sibling(model_path)
    if precision == "int8" and not sibling.is_file():
        raise ModelError(
            f"{model_path}: --precision int8 but no int8 model given and {sibling.name} does not exist beside it"
        )
    if precision == "int8" or (sibling.is_file() and provider_key == "cpu"):
        return str(sibling)
    return None


def _start_workers(ray, spec: WorkerSpec, workers: int, cpus_per_worker: float, gpu: bool) -> list:
    resources = ray.cluster_resources()
    if gpu:
        fits = int(resources.get("GPU", 0))
        if fits == 0:
            raise FarmError(f"--provider {spec.provider}: the Ray cluster has no GPUs (resources: {resources})")
    else:
        fits = int(resources.get("CPU", 0) // cpus_per_worker)
    count = workers or fits
    if count < 1 or count > fits:
        raise FarmError(
            f"--workers {count}: the cluster fits {fits} workers of {cpus_per_worker} CPUs"
            + (" and one GPU each" if gpu else "")
            + f" (resources: {resources})"
        )
    # max_restarts: Ray starts a killed actor again (a fresh process, the model loaded anew); the chunks it
    # held are handed out again by the driver, which counts them.
    remote = ray.remote(ChunkSolver).options(
        num_cpus=cpus_per_worker, num_gpus=1 if gpu else 0, max_restarts=MAX_CHUNK_RETRIES, max_task_retries=0
    )
    return [remote.remote(spec, cpus_per_worker) for _ in range(count)]


def _gather(ray, futures: list, what: str) -> list:
    try:
        return ray.get(futures)
    except ray.exceptions.RayError as error:
        raise FarmError(f"{what}: {_reason(error)}") from None


def _reason(error) -> str:
    """The user's error inside a Ray exception: the message of a FacecapError raised on the worker, not its
    remote traceback."""
    cause = getattr(error, "cause", None)
    if cause is not None and not isinstance(cause, type(error)):
        return str(cause)
    text = str(error).strip().splitlines()
    return next((line for line in reversed(text) if line.strip()), type(error).__name__)


def _run(ray, actors, spec, sources: list[SolveInput], owned, out_dir, finish: Finish, overwrite, report, progress):
    from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError, RayTaskError, WorkerCrashedError

    lost = (ActorDiedError, ActorUnavailableError, RayActorError, WorkerCrashedError)
    card = finish.card
    vertex_count = card.vertex_count
    stores, remaining, pending = {}, {}, deque()
    total = 0
    for source in sources:
        plan = {
            "source": str(source.path),
            "frame_count": source.frame_count,
            "crop": list(source.crop),
            "model": spec.model_path,
            "model_id": card.model_id,
            "int8_model": spec.int8_path,
            "provider": spec.provider,
            "batch_size": report.batch_size,
            "chunk_frames": report.chunk_frames,
        }
        store = ChunkStore(out_dir, source.name, plan)
        if overwrite:
            store.remove()
            store = ChunkStore(out_dir, source.name, plan)
        chunks = plan_chunks(source.path, source.name, source.frame_count, report.chunk_frames)
        stores[source.name] = (store, chunks, source)
        todo = [c for c in chunks if not store.is_done(c, vertex_count)]
        report.chunks += len(chunks)
        report.chunks_already_done += len(chunks) - len(todo)
        report.frames_in += source.frame_count
        total += source.frame_count
        remaining[source.name] = len(todo)
        pending.extend(todo)
    if report.chunks_already_done:
        log.info("resuming: %d of %d chunks already done", report.chunks_already_done, report.chunks)
    bar = tqdm(
        total=total,
        initial=total - sum(c.frames for c in pending),
        unit="frame",
        desc="farm",
        disable=not progress,
        dynamic_ncols=True,
        smoothing=0.1,
    )
    run_started = time.perf_counter()
    # An actor is "alive" (takes chunks), "restarting" (Ray is starting a fresh process for it; a probe call
    # returns once it is up) or "dead" (Ray gave up restarting it).
    state = ["alive"] * len(actors)
    load = [0] * len(actors)
    retries: dict[Chunk, int] = {}
    in_flight: dict = {}
    probes: dict = {}
    for name, count in list(remaining.items()):
        if count == 0:
            _assemble(*stores[name], owned[name], out_dir, finish, report)
    try:
        while pending or in_flight:
            for index, actor in enumerate(actors):
                while state[index] == "alive" and pending and load[index] < IN_FLIGHT_PER_WORKER:
                    chunk = pending.popleft()
                    store = stores[chunk.name][0]
                    in_flight[actor.solve.remote(chunk, str(store.path(chunk)), report.batch_size)] = (chunk, index)
                    load[index] += 1
            if not in_flight and not probes:
                raise FarmError(f"all {len(actors)} workers died and Ray gave up restarting them; see the log above")
            ready, _ = ray.wait([*in_flight, *probes], num_returns=1, timeout=WAIT_S)
            for future in ready:
                if future in probes:
                    index = probes.pop(future)
                    try:
                        report.workers[index] = ray.get(future)
                        state[index] = "alive"
                        log.info("%s: back (restarted by Ray)", report.workers[index]["where"])
                    except ActorDiedError:
                        state[index] = "dead"
                    except lost:
                        probes[actors[index].info.remote()] = index
                    continue
                chunk, index = in_flight.pop(future)
                load[index] -= 1
                try:
                    stats = ray.get(future)
                except RayTaskError as error:
                    raise FarmError(f"{chunk.path}, frames {chunk.start}..{chunk.stop - 1}: {_reason(error)}") from None
                except lost as error:
                    if state[index] == "alive":  # the probe says whether Ray restarts it or gave up
                        state[index] = "restarting"
                        probes[actors[index].info.remote()] = index
                    retries[chunk] = retries.get(chunk, 0) + 1
                    report.chunks_retried += 1
                    if retries[chunk] > MAX_CHUNK_RETRIES:
                        raise FarmError(
                            f"{chunk.path}, frames {chunk.start}..{chunk.stop - 1}: lost its worker "
                            f"{retries[chunk]} times ({_reason(error)}); giving up"
                        ) from None
                    log.warning(
                        "%s frames %d..%d: %s lost (%s); handing the chunk out again",
                        chunk.name,
                        chunk.start,
                        chunk.stop - 1,
                        report.workers[index]["where"],
                        type(error).__name__,
                    )
                    pending.appendleft(chunk)
                    continue
                report.chunk_stats.append(stats)
                bar.update(chunk.frames)
                remaining[chunk.name] -= 1
                if remaining[chunk.name] == 0:
                    _assemble(*stores[chunk.name], owned[chunk.name], out_dir, finish, report)
            alive = state.count("alive")
            bar.set_postfix_str(f"workers {alive}/{len(actors)}, chunks retried {report.chunks_retried}")
    except BaseException:
        for future in in_flight:
            ray.cancel(future, force=False)
        # Let chunks being written finish (or fail) before Ray stops their workers, so no half-written
        # chunk file is left behind by this driver's own exit.
        ray.wait(list(in_flight), num_returns=len(in_flight), timeout=STOP_WAIT_S)
        for store, _, _ in stores.values():
            store.remove_partials()
        raise
    finally:
        bar.close()
    report.run_s = time.perf_counter() - run_started


def _assemble(store: ChunkStore, chunks, source: SolveInput, owned: OwnedCache, out_dir: Path, finish: Finish, report):
    """The chunk files in frame order into `<name>.pc2`, then batch mode's other formats from it. A `.partial`
    that batch mode or an earlier assembly left at a verified checkpoint is kept: its frames are these
    frames' bytes, so only the rest is appended."""
    started = time.perf_counter()
    card = finish.card
    pc2_path = out_dir / f"{source.name}.pc2"
    smooth = vertex_smoother(card, finish.vertex_settings, source.fps)  # in frame order, as batch runs it
    start = owned.start_frame()
    writer = PC2Writer(pc2_path, card.vertex_count, resume=True)
    try:
        if writer.sample_count != start:
            raise FarmError(f"{writer.partial}: {writer.sample_count} frames, its checkpoint says {start}")
        expected = 0
        for chunk in chunks:
            if chunk.start != expected:
                raise FarmError(f"{store.dir}: chunk {chunk.file_name} starts at {chunk.start}, expected {expected}")
            expected = chunk.stop
            if chunk.stop <= start:
                continue
            vertices = store.read(chunk)
            if vertices.shape != (chunk.frames, card.vertex_count, 3):
                raise FarmError(f"{store.path(chunk)}: shape {vertices.shape}, expected {chunk.frames} frames")
            skip = max(0, start - chunk.start)
            vertices = vertices[skip:]
            if smooth is not None:
                vertices = smooth(vertices, chunk.start + skip)
            writer.append(vertices)
            owned.appended(vertices)
        if writer.sample_count != source.frame_count:
            raise FarmError(
                f"{source.path}: {source.frame_count} input frames but {writer.sample_count} solved; "
                f"the chunks in {store.dir} stay for a rerun"
            )
        written = writer.sample_count
        writer.close()
    except BaseException:
        writer.abandon()
        raise
    finish_outputs(card, pc2_path, source, finish.formats, finish.rig_output)
    owned.complete(source.frame_count)
    store.remove()
    outputs = output_paths(out_dir, source.name, finish.formats, finish.rig_output)
    report.frames_out += written
    report.results.append(BatchResult(source.path, source.frame_count, outputs))
    report.assemble_s += time.perf_counter() - started
    log.info("%s: %d frames -> %s", source.path, source.frame_count, ", ".join(map(str, outputs)))
