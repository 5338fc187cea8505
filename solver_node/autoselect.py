"""`--provider auto` / `--precision auto`: measure every backend x precision this machine runs, take the fastest
that agrees with fp32 on the model's own check frames, and remember the choice.

At start-up each candidate (solver_node.backends.candidates) is loaded, its outputs on the check frames
(formats.model_file.read_check_frames, written by `trainer export`) are compared with onnxruntime fp32
(RMSE in mm as the paper defines it, over the card's animated vertices), and it is timed at the batch sizes
the mode will run, in interleaved short windows (a busy machine slows every candidate alike, not the
last one), in at most BUDGET_S seconds of timing; candidates over the bound are timed too, so the table
shows what they would have given. The fastest within AGREE_MM of fp32 wins; fp32 always
agrees with itself, so there is always a choice. Without check frames only fp32 candidates take part:
a reduced precision is never taken unchecked.

The choice is cached under $FACECAP_CACHE_DIR (default ~/.cache/facecap) keyed by the model files' sha256
and the machine (CPU model and flags, library versions, threads, batch sizes), so the next start is
instant. Must never pick a candidate over AGREE_MM, nor hide a failed candidate: it is in the table.
"""

import hashlib
import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from common.atomic import atomic_write
from common.ownership import sha256_file
from formats.model_file import check_frames_path, read_check_frames
from solver_node import backends
from solver_node.backends import ov
from solver_node.backends.base import ModelError
from solver_node.model import SessionTuning, SolverModel, int8_sibling

log = logging.getLogger("solver_node.autoselect")

BUDGET_S = 3.0  # timing budget for all candidates together (loading and the accuracy check come on top)
AGREE_MM = 0.1  # the bound: RMSE against fp32 on real frames
ROUNDS = 3
MAX_RUNS_PER_WINDOW = 40  # a tiny model's window ends on runs, not time
CACHE_FILE = "solver-choice.json"
CACHE_VERSION = 1


@dataclass
class Trial:
    provider: str
    precision: str
    fps: dict = field(default_factory=dict)  # batch -> best-window frames/s
    rmse_mm: float | None = None  # against onnxruntime fp32 on the check frames; None = not checked
    error: str = ""  # why the candidate could not run

    @property
    def score(self) -> float:
        """Geometric mean frames/s over the mode's batch sizes (0 when it failed)."""
        values = [v for v in self.fps.values() if v > 0]
        return float(np.exp(np.mean(np.log(values)))) if values and not self.error else 0.0

    def agrees(self) -> bool:
        return not self.error and (self.precision == "fp32" or (self.rmse_mm is not None and self.rmse_mm <= AGREE_MM))

    def line(self) -> str:
        fps = " ".join(f"b{b} {v:.1f}/s" for b, v in sorted(self.fps.items(), key=lambda kv: int(kv[0])))
        rmse = "-" if self.rmse_mm is None else f"{self.rmse_mm:.4f} mm"
        state = self.error or ("ok" if self.agrees() else f"over {AGREE_MM} mm")
        return f"{self.provider}/{self.precision}: {fps or '-'}, rmse {rmse}, {state}"


@dataclass
class Choice:
    provider: str
    precision: str
    trials: list[Trial]
    cached: bool = False
    reason: str = ""

    def summary(self) -> str:
        """One line for `stats` (values there must be scalars)."""
        how = "cached" if self.cached else "measured"
        return f"{self.provider}/{self.precision} ({how}) of " + "; ".join(t.line() for t in self.trials)


def cache_dir() -> Path:
    return Path(os.environ.get("FACECAP_CACHE_DIR") or Path.home() / ".cache" / "facecap")


def machine_fingerprint() -> dict:
    cpu = ""
    try:
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        cpu = platform.processor()
    return {
        "cpu": cpu,
        "flags": hashlib.sha256(" ".join(sorted(ov.cpu_flags())).encode()).hexdigest()[:16],
        "cores": os.cpu_count(),
        "onnxruntime": ort.__version__,
        "ort_providers": ",".join(ort.get_available_providers()),
        "openvino": ov.version() if ov.available() else "",
    }


def cache_key(model_path: Path, int8_path: Path | None, batch_sizes, threads: int, wanted) -> str:
    parts = {
        "model": sha256_file(model_path),
        "int8": sha256_file(int8_path) if int8_path else "",
        "frames": check_frames_path(model_path).is_file(),
        "machine": machine_fingerprint(),
        "batches": sorted(int(b) for b in batch_sizes),
        "threads": threads,
        "wanted": list(wanted),
        "version": CACHE_VERSION,
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def _read_cache(key: str) -> dict | None:
    path = cache_dir() / CACHE_FILE
    try:
        entries = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    entry = entries.get(key) if isinstance(entries, dict) else None
    return entry if isinstance(entry, dict) else None


def _write_cache(key: str, choice: Choice) -> None:
    path = cache_dir() / CACHE_FILE
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            entries = json.loads(path.read_text())
            entries = entries if isinstance(entries, dict) else {}
        except (OSError, ValueError):
            entries = {}
        entries[key] = {
            "provider": choice.provider,
            "precision": choice.precision,
            "trials": [asdict(t) for t in choice.trials],
            "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        with atomic_write(path, "w", encoding="utf-8") as fh:
            json.dump(entries, fh, indent=1)
    except OSError as error:  # a read-only home must not stop the node: it measures again next time
        log.warning("cannot cache the provider choice in %s: %s", path, error)


def rmse_mm(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """The paper's RMSE: sqrt of the mean squared Euclidean vertex distance, cm in, mm out."""
    d2 = np.sum((np.asarray(pred, np.float64) - np.asarray(truth, np.float64)) ** 2, axis=-1)
    if mask is not None and mask.any():
        d2 = d2[:, mask]
    return 10.0 * float(np.sqrt(d2.mean()))


def wanted_candidates(provider: str, precision: str, has_int8: bool) -> list[tuple[str, str]]:
    """Candidates this machine runs that match a forced provider or precision ("auto" matches all)."""
    return [(p, q) for p, q in backends.candidates(has_int8) if provider in ("auto", p) and precision in ("auto", q)]


def choose(
    model_path,
    *,
    provider: str = "auto",
    precision: str = "auto",
    int8_path=None,
    batch_sizes=(1,),
    tuning: SessionTuning | None = None,
    expected_topology: str | None = None,
    budget_s: float = BUDGET_S,
    use_cache: bool = True,
) -> tuple[SolverModel, Choice]:
    """The fastest agreeing SolverModel among the candidates, and the measurement that chose it."""
    model_path = Path(model_path)
    tuning = tuning or SessionTuning()
    if int8_path is None and int8_sibling(model_path).is_file():
        int8_path = int8_sibling(model_path)
    int8_path = Path(int8_path) if int8_path is not None else None
    wanted = wanted_candidates(provider, precision, int8_path is not None)
    if not wanted:
        raise ModelError(
            f"{model_path}: no backend here runs provider {provider!r} at precision {precision!r} "
            f"(available: {', '.join(f'{p}/{q}' for p, q in backends.candidates(int8_path is not None))})"
        )
    key = cache_key(model_path, int8_path, batch_sizes, tuning.intra_op_threads, wanted) if use_cache else ""
    cached = _read_cache(key) if use_cache else None
    if cached and (cached.get("provider"), cached.get("precision")) in wanted:
        trials = [Trial(**t) for t in cached.get("trials", [])]
        choice = Choice(cached["provider"], cached["precision"], trials, cached=True, reason="cached")
        model = _open(model_path, int8_path, choice.provider, choice.precision, tuning, expected_topology)
        log.info("solver backend %s/%s (cached choice for this model and machine)", choice.provider, choice.precision)
        model.choice = choice
        return model, choice
    # A forced precision is what the user asked for: its distance from fp32 is measured and logged, not enforced.
    enforce = precision == "auto"
    model, choice = _measure(model_path, int8_path, wanted, batch_sizes, tuning, expected_topology, budget_s, enforce)
    if use_cache:
        _write_cache(key, choice)
    model.choice = choice
    return model, choice


def _open(model_path, int8_path, provider, precision, tuning, expected_topology) -> SolverModel:
    return SolverModel(
        model_path,
        provider=provider,
        precision=precision,
        int8_path=int8_path if precision == "int8" else None,
        tuning=tuning,
        expected_topology=expected_topology,
    )


def _measure(model_path, int8_path, wanted, batch_sizes, tuning, expected_topology, budget_s, enforce=True):
    reference = _open(model_path, None, "cpu", "fp32", tuning, expected_topology)
    frames = read_check_frames(model_path, reference.input_hw)
    mask = reference.card.mask.astype(bool)
    truth = reference.solve(frames)[0] if frames is not None else None
    if frames is None:
        log.warning(
            "%s: no check frames beside the model (re-export it with `trainer export`); only fp32 is considered",
            model_path,
        )
    trials, models = [], {}
    for provider, precision in wanted:
        trial = Trial(provider, precision)
        trials.append(trial)
        if precision != "fp32" and frames is None:
            trial.error = "no check frames"
            continue
        try:
            model = (
                reference
                if (provider, precision) == ("cpu", "fp32")
                else _open(model_path, int8_path, provider, precision, tuning, expected_topology)
            )
            model.warm_up(batch_sizes)
            if frames is not None:
                trial.rmse_mm = rmse_mm(model.solve(frames)[0], truth, mask)
        except Exception as error:  # one backend failing must not stop the node: the others still run
            trial.error = f"{type(error).__name__}: {error}"[:200]
            continue
        models[(provider, precision)] = model
    # Candidates over the bound are timed too: the table then says what their speed would have been.
    runnable = [t for t in trials if (t.provider, t.precision) in models]
    h, w = reference.input_hw
    images = {b: np.random.default_rng(b).integers(0, 256, (b, 1, h, w), dtype=np.uint8) for b in batch_sizes}
    window_s = budget_s / max(1, ROUNDS * len(runnable) * len(images))
    for _ in range(ROUNDS):
        for trial in runnable:
            model = models[(trial.provider, trial.precision)]
            for batch, batch_images in images.items():
                fps = _window_fps(model, batch_images, window_s)
                trial.fps[str(batch)] = max(trial.fps.get(str(batch), 0.0), fps)
    eligible = [t for t in runnable if t.agrees() or (not enforce and not t.error)]
    if not eligible:
        raise ModelError(
            f"{model_path}: no candidate backend ran and agreed with fp32 within {AGREE_MM} mm: "
            + "; ".join(t.line() for t in trials)
        )
    best = max(eligible, key=lambda t: t.score)
    choice = Choice(best.provider, best.precision, trials, reason="measured")
    log.info("solver backends measured (batch %s), chose %s/%s:", list(images), best.provider, best.precision)
    for trial in trials:
        log.info("  %s", trial.line())
    return models[(best.provider, best.precision)], choice


def _window_fps(model: SolverModel, images: np.ndarray, window_s: float) -> float:
    runs, start = 0, time.perf_counter()
    while runs < 2 or (time.perf_counter() - start < window_s and runs < MAX_RUNS_PER_WINDOW):
        model.solve(images)
        runs += 1
    return runs * len(images) / (time.perf_counter() - start)
