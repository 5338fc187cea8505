"""Run folders `runs/NNNNN-<actor>-<preset>/`: options, log, metrics, atomic checkpoints.

Layout: options.json (exact options + actor_dir), log.txt, metrics.jsonl (one line per epoch),
checkpoint.pt (end of the last finished epoch), pca.npz (the PCA the output layer started from),
model.onnx, report.md / eval.json and plots/. A checkpoint stores the network's own description and a
format version so it still opens after the code moves on.

Must never: write checkpoint.pt (or any file here) in place; a crash mid-write keeps the previous one.
"""

import io
import json
import logging
import re
from pathlib import Path

import torch
from tqdm import tqdm

from common.atomic import atomic_write
from common.errors import FacecapError
from common.logs import TextFormatter
from common.names import safe_name
from trainer.training.options import TrainOptions

CHECKPOINT_FORMAT = 1
CHECKPOINT = "checkpoint.pt"


class RunError(FacecapError, RuntimeError):
    """A run folder that cannot be used; the message names the folder and the missing piece."""


def new_run_dir(runs_dir, actor: str, preset: str) -> Path:
    runs_dir = Path(runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    safe_actor = safe_name(actor)
    while True:
        numbers = [int(m.group(1)) for p in runs_dir.iterdir() if (m := re.match(r"(\d{5})-", p.name))]
        path = runs_dir / f"{max(numbers, default=-1) + 1:05d}-{safe_actor}-{preset}"
        try:
            path.mkdir()  # fails if a concurrent fit took the number: try the next one
            return path
        except FileExistsError:
            continue


def write_json(path, data) -> None:
    with atomic_write(path, "w") as fh:
        json.dump(data, fh, indent=2, sort_keys=True, default=float)
        fh.write("\n")


def write_options(run_dir: Path, options: TrainOptions, actor_dir) -> None:
    write_json(run_dir / "options.json", {"options": json.loads(options.to_json()), "actor_dir": str(actor_dir)})


def read_options(run_dir) -> tuple[TrainOptions, str]:
    path = Path(run_dir) / "options.json"
    if not path.is_file():
        raise RunError(f"{run_dir}: no options.json; is this a run folder made by `trainer fit`?")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise TypeError(f"a JSON {type(data).__name__}")
        options, actor_dir = data["options"], data["actor_dir"]
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise RunError(f"{path}: not valid JSON ({error}); the run folder's options are damaged") from None
    except (KeyError, TypeError) as error:
        what = f"missing {error}" if isinstance(error, KeyError) else f"got {error}"
        raise RunError(f"{path}: expected {{'options': {{...}}, 'actor_dir': ...}}, {what}") from None
    if not isinstance(options, dict):
        raise RunError(f"{path}: field 'options': expected a table of training options")
    return TrainOptions.from_dict(options, str(path)), actor_dir


class RunLog:
    """Lines to log.txt and (through logging, above the progress bars) to the console, in the one log format;
    per-epoch records to metrics.jsonl."""

    def __init__(self, run_dir: Path, quiet: bool = False):
        self.run_dir, self.quiet = Path(run_dir), quiet
        self._logger = logging.getLogger("trainer.run")
        self._file_format = TextFormatter("trainer")

    def __call__(self, message: str) -> None:
        record = self._logger.makeRecord(self._logger.name, logging.INFO, __file__, 0, message, None, None)
        # A path that is not UTF-8 (a Latin-1 share) appears as \xNN rather than failing the run.
        with open(self.run_dir / "log.txt", "a", encoding="utf-8", errors="backslashreplace") as fh:
            fh.write(self._file_format.format(record) + "\n")
        if self.quiet:
            return
        if logging.getLogger().handlers:  # a command set up logging (common.logs)
            self._logger.handle(record)
        else:  # called as a library with no logging set up: still visible, above any bar
            tqdm.write(message)

    def epoch(self, record: dict) -> None:
        with open(self.run_dir / "metrics.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")


def read_metrics(run_dir) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return []
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    # A resumed run repeats epochs after its checkpoint: the latest record of each epoch wins.
    latest = {r["epoch"]: r for r in records}
    return [latest[e] for e in sorted(latest)]


def save_checkpoint(run_dir: Path, state: dict) -> Path:
    path = Path(run_dir) / CHECKPOINT
    buffer = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, **state}, buffer)
    with atomic_write(path) as fh:
        fh.write(buffer.getbuffer())
    return path


def load_checkpoint(run_dir, map_location="cpu") -> dict | None:
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as error:
        raise RunError(f"{path}: cannot read checkpoint ({type(error).__name__}: {error})") from None
    if state.get("format") != CHECKPOINT_FORMAT:
        raise RunError(f"{path}: checkpoint format {state.get('format')!r}, this release reads {CHECKPOINT_FORMAT}")
    return state
