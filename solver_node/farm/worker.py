"""The farm's worker: one Ray actor per reserved CPU share or GPU, holding one onnxruntime session for its life.

The class is plain Python (the driver wraps it with `ray.remote`), so this module imports without Ray.
Each actor loads the model once, sizes onnxruntime's intra-op pool to the CPUs Ray reserved for it (Ray
sets OMP_NUM_THREADS=1 in its workers, and onnxruntime's own default of every core would make the
actors of one machine fight over the same cores), and refuses to run when onnxruntime did not give it
the execution provider it asked for (onnxruntime falls back to the CPU silently). Per chunk it reads
the frames through batch mode's readers, solves them in batch mode's batches and writes the chunk file
atomically. Must never write an output cache itself: assembly is the driver's.
"""

import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import FacecapError
from solver_node.batch import SolveInput, frame_batches
from solver_node.farm.chunks import Chunk, write_chunk
from solver_node.model import PROVIDER_NAMES, SessionTuning, SolverModel, resolve_providers


class FarmError(FacecapError, RuntimeError):
    """A farm job that cannot finish: names the input, the chunk or the worker (node and process)."""


class WorkerPathError(FarmError):
    """A worker that cannot see a path the driver gave it (footage or model not on shared storage)."""


@dataclass(frozen=True)
class WorkerSpec:
    """What every actor of a job loads: the same model, precision and provider as the driver was asked for."""

    model_path: str
    int8_path: str | None
    provider: str  # "cpu" | "cuda" | "tensorrt" (never "auto": the driver resolves it once for all actors)
    threads: int  # intra-op threads; 0 = the CPUs Ray reserved for this actor
    spin: bool
    crop: tuple | None


def where() -> str:
    return f"worker {socket.gethostname()} pid {os.getpid()}"


def require_visible(path: str, what: str) -> None:
    if not os.path.exists(path):
        raise WorkerPathError(
            f"{where()}: cannot see {what} {path}; farm footage, models and --out must be on storage every "
            f"worker mounts at the same path"
        )


class ChunkSolver:
    """Solves chunks with one session. Methods return plain dicts so the driver needs none of this module's types."""

    def __init__(self, spec: WorkerSpec, reserved_cpus: float):
        require_visible(spec.model_path, "the model")
        if spec.int8_path:
            require_visible(spec.int8_path, "the int8 model")
        threads = spec.threads or max(1, int(reserved_cpus))
        self.model = SolverModel(
            spec.model_path,
            provider=spec.provider,
            int8_path=spec.int8_path,
            tuning=SessionTuning(intra_op_threads=threads, spin=spec.spin),
        )
        # onnxruntime's providers are checked by name; OpenVINO has no silent fallback to check for.
        asked = resolve_providers(spec.provider)[0] if spec.provider in PROVIDER_NAMES else self.model.provider
        if self.model.provider != asked:
            raise FarmError(
                f"{where()}: asked onnxruntime for {asked} but the session runs on {self.model.provider}; "
                f"check the node's CUDA/TensorRT libraries and that Ray gave this actor a GPU (num_gpus)"
            )
        self.spec = spec
        self.threads = threads
        self._inputs: dict[str, SolveInput] = {}

    def info(self) -> dict:
        return {
            "where": where(),
            "pid": os.getpid(),
            "provider": self.model.provider,
            "threads": self.threads,
            "gpu_ids": os.environ.get("CUDA_VISIBLE_DEVICES", ""),
        }

    def choose_batch_size(self, candidates: list[int]) -> int:
        return self.model.choose_batch_size(candidates)

    def warm_up(self, batch_size: int) -> None:
        self.model.warm_up({1, batch_size})

    def solve(self, chunk: Chunk, out_file: str, batch_size: int) -> dict:
        """Solve frames chunk.start..chunk.stop into out_file; timings in seconds for the bench."""
        try:
            return self._solve(chunk, out_file, batch_size)
        except FarmError:
            raise
        except FacecapError as error:  # as a message-only error: Ray must pickle it back to the driver
            raise FarmError(f"{where()}: {error}") from None

    def _solve(self, chunk: Chunk, out_file: str, batch_size: int) -> dict:
        began_at = time.time()  # wall clock, comparable across the workers of one machine (the bench's gaps)
        started = time.perf_counter()
        require_visible(chunk.path, "the input")
        require_visible(str(Path(out_file).parent), "the chunk folder")
        source = self._inputs.get(chunk.path)
        if source is None:
            source = self._inputs[chunk.path] = SolveInput(Path(chunk.path), self.model.card, self.spec.crop)
        opened = time.perf_counter()
        solved, decode_s, solve_s = [], 0.0, 0.0
        batches = frame_batches(source, chunk.start, chunk.stop, batch_size)
        expected = chunk.start
        while True:
            t0 = time.perf_counter()
            item = next(batches, None)
            t1 = time.perf_counter()
            decode_s += t1 - t0
            if item is None:
                break
            first, images = item
            if first != expected:
                raise FarmError(f"{where()}: {chunk.path}: expected frame {expected}, read frame {first}")
            solved.append(self.model.solve(images)[0])
            expected += len(images)
            solve_s += time.perf_counter() - t1
        if expected != chunk.stop:
            raise FarmError(
                f"{where()}: {chunk.path}: frames {chunk.start}..{chunk.stop - 1} asked for but only "
                f"{expected - chunk.start} could be read"
            )
        t2 = time.perf_counter()
        write_chunk(Path(out_file), np.concatenate(solved))
        done = time.perf_counter()
        return {
            "frames": chunk.frames,
            "where": where(),
            "open_s": opened - started,
            "decode_s": decode_s,
            "solve_s": solve_s,
            "write_s": done - t2,
            "total_s": done - started,
            "began_at": began_at,
            "ended_at": time.time(),
        }


GPU_PROVIDERS = {PROVIDER_NAMES["cuda"], PROVIDER_NAMES["tensorrt"]}
