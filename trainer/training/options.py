"""Training options: a preset TOML (trainer/presets/<name>.toml), then an optional config TOML, then flags.

Every value of a run is in `TrainOptions`; a run folder stores it as options.json so the run can be
reproduced and resumed from its folder alone.

Must never: import torch (the CLI's --help must stay fast), or silently accept an unknown key.
"""

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import FacecapError
from trainer.training.augment import AugmentRanges

PRESETS_DIR = Path(__file__).resolve().parent.parent / "presets"


class OptionsError(FacecapError, ValueError):
    """A preset or config file with an unknown key or a bad value; the message names the file and key."""


@dataclass
class TrainOptions:
    preset: str = "quick"
    input_hw: tuple[int, int] = (120, 160)
    width: float = 0.5
    epochs: int = 12
    batch_size: int = 32
    lr: float = 1e-3
    rampup_start: float = 1e-3  # first-epoch geometric ramp starts at lr * rampup_start
    rampdown_fraction: float = 0.15  # of the epochs, at the end (30 of 200 in the paper)
    aug_rampup_epochs: float = 5.0
    dropout: float = 0.2
    whiten_coeffs: bool = True  # output layer = PCA basis x component std (False: the orthonormal basis)
    workers: int = 1  # DataLoader worker processes computing augmentation beside the step
    threads: int = 2  # torch intra-op threads on the CPU
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    amp: bool = True  # bfloat16 autocast on CUDA and on CPUs with bf16 hardware (precision.use_bf16)
    augment: dict = field(default_factory=dict)  # AugmentRanges fields
    max_train_frames: int = 0  # 0 = all; otherwise an even subsample (CI)
    max_val_frames: int = 0
    cache_dir: str = ""  # preprocessed-frame cache; "" = $FACECAP_CACHE or ~/.cache/facecap/frames
    runs_dir: str = "runs"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict, source: str) -> "TrainOptions":
        return cls().updated(values, source)

    def updated(self, values: dict, source: str) -> "TrainOptions":
        known = {f.name: f for f in dataclasses.fields(self)}
        out = dataclasses.replace(self)
        for key, value in values.items():
            if key not in known:
                raise OptionsError(f"{source}: unknown option {key!r}; known options: {', '.join(sorted(known))}")
            default = getattr(self, key)
            try:
                if key == "input_hw":
                    value = tuple(int(v) for v in value)
                    if len(value) != 2 or min(value) < 8:
                        raise ValueError("expected [rows, columns], each >= 8")
                elif key == "augment":
                    if not isinstance(value, dict):
                        raise ValueError("expected a table of augmentation ranges")
                    value = {**default, **value}
                elif isinstance(default, bool):
                    if not isinstance(value, bool):
                        raise ValueError("expected true or false")
                elif isinstance(default, int):
                    value = int(value)
                elif isinstance(default, float):
                    value = float(value)
                else:
                    value = str(value)
            except (TypeError, ValueError) as error:
                raise OptionsError(f"{source}: option {key!r} = {value!r}: {error}") from None
            setattr(out, key, value)
        out.check(source)
        return out

    def check(self, source: str) -> None:
        problems = []
        if self.epochs < 1:
            problems.append(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            problems.append(f"batch_size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            problems.append(f"lr must be > 0, got {self.lr}")
        if not 0 <= self.rampdown_fraction <= 1:
            problems.append(f"rampdown_fraction must be in [0, 1], got {self.rampdown_fraction}")
        if not 0 <= self.dropout < 1:
            problems.append(f"dropout must be in [0, 1), got {self.dropout}")
        if self.device not in ("auto", "cpu", "cuda"):
            problems.append(f"device must be auto, cpu or cuda, got {self.device!r}")

        try:
            AugmentRanges.from_dict(self.augment)
        except (TypeError, ValueError) as error:
            problems.append(f"augment: {error}")
        if problems:
            raise OptionsError(f"{source}: " + "; ".join(problems))


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def read_toml(path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise OptionsError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as error:
        raise OptionsError(f"{path}: not valid TOML ({error})") from None


def resolve_options(preset: str, layers: list[tuple[str, dict]]) -> tuple[TrainOptions, dict[str, str]]:
    """The preset, then each (source, values) layer in order -> (options, {option: where its value came from}).

    `trainer fit` passes two layers, its --config file's values and the flags given; `--dry-run` prints
    the origins. None means 'not given' in every layer.
    """
    preset_path = PRESETS_DIR / f"{preset}.toml"
    if not preset_path.is_file():
        raise OptionsError(f"unknown preset {preset!r}; presets: {', '.join(preset_names())} (in {PRESETS_DIR})")
    preset_values = read_toml(preset_path)
    options = TrainOptions(preset=preset).updated(preset_values, str(preset_path))
    origins = {f.name: "default" for f in dataclasses.fields(TrainOptions)}
    origins.update({key: f"preset {preset_path}" for key in preset_values})
    for source, values in layers:
        given = {k: v for k, v in values.items() if v is not None}
        if given:
            options = options.updated(given, source)
            origins.update({key: source for key in given})
    return options, origins


def load_options(preset: str, config=None, overrides: dict | None = None) -> TrainOptions:
    """Preset, then a TOML file of TrainOptions keys, then overrides (only the ones given: None means 'not given')."""
    layers = [(str(config), read_toml(config))] if config else []
    return resolve_options(preset, [*layers, ("command line", overrides or {})])[0]
