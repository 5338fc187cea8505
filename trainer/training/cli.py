"""`trainer fit | eval | export | calibrate`: the training commands (registered in trainer/cli.py).

    trainer fit actor_dir/ --preset quick              # a numbered run folder under runs/, exported, evaluated
    trainer fit actor_dir/ --no-export --no-eval       # train only; export and eval later, as below
    trainer fit actor_dir/ --preset paper --device cuda
    trainer fit --resume runs/00003-anna-quick/
    trainer eval runs/00003-anna-quick/ [actor_dir/]
    trainer export runs/00003-anna-quick/
    trainer calibrate runs/00003-anna-quick/

Option values: the preset file (trainer/presets/<preset>.toml), then --config FILE.toml, then flags.

Must never: do work itself; it parses options and turns errors into one clear message.
"""

import dataclasses
import tomllib
from pathlib import Path

import click
from tqdm.contrib.logging import logging_redirect_tqdm

from common.cli import CONTEXT, Command, Size, config_option, log_options, setup_logging
from common.config import config_extras, config_file, origin
from trainer.training.options import TrainOptions, preset_names, resolve_options

# Every training option may come from the --config file, also those without a flag (dropout, [augment] ...).
TRAIN_KEYS = tuple(f.name for f in dataclasses.fields(TrainOptions))
FIT_INTERRUPTED = "the checkpoint of the last finished epoch is kept (`trainer fit --resume RUN_DIR` continues from it)"


def _settings(ctx, param, values):
    """KEY=VALUE pairs -> {key: value}; dotted keys go into tables (augment.zoom_frac=0.02)."""
    out: dict = {}
    for item in values:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r}")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word: a string
        *tables, leaf = key.strip().split(".")
        target = out
        for table in tables:
            target = target.setdefault(table, {})
        target[leaf] = value
    return out


@click.command(cls=Command, context_settings=CONTEXT, interrupted=FIT_INTERRUPTED)
@click.argument("actor_dir", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--preset", default="quick", metavar="NAME", help=f"Preset in trainer/presets/ ({', '.join(preset_names())})."
)
@config_option(
    "TOML file of training options (any TrainOptions key, dashes or underscores, top level or a [fit] table, "
    "[augment] for augmentation); over the preset, under flags.",
    extra_keys=TRAIN_KEYS,
)
@click.option(
    "--resume",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Continue a run folder from its last checkpoint (its options.json is used).",
)
@click.option("--epochs", type=click.IntRange(min=1), help="Epochs [default: preset].")
@click.option("--batch-size", type=click.IntRange(min=1), help="Minibatch size [default: preset].")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Peak learning rate [default: preset].")
@click.option(
    "--width", type=click.FloatRange(min=0, min_open=True), help="Channel multiplier, 1 = paper [default: preset]."
)
@click.option("--input-hw", type=Size("rows-columns", min_px=8), help="Network input size [default: preset].")
@click.option("--aug-rampup-epochs", type=click.FloatRange(min=0), help="Augmentation ramp length [default: preset].")
@click.option("--workers", type=click.IntRange(min=0), help="DataLoader augmentation workers [default: preset].")
@click.option("--threads", type=click.IntRange(min=1), help="torch CPU threads [default: 2].")
@click.option("--seed", type=int, help="Random seed [default: 0].")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), help="Where to train [default: auto].")
@click.option("--amp/--no-amp", default=None, help="bfloat16 mixed precision on CUDA [default: on].")
@click.option("--max-train-frames", type=click.IntRange(min=0), help="Even subsample of training frames, 0 = all.")
@click.option("--max-val-frames", type=click.IntRange(min=0), help="Even subsample of validation frames, 0 = all.")
@click.option("--runs-dir", type=click.Path(file_okay=False), help="Where run folders go [default: runs].")
@click.option(
    "--set",
    "settings",
    multiple=True,
    metavar="KEY=VALUE",
    callback=_settings,
    help="Any other option as a TOML value, e.g. --set dropout=0.1 --set augment.rotate_deg=3.",
)
@click.option(
    "--cache-dir",
    type=click.Path(file_okay=False),
    help="Preprocessed-frame cache [default: $FACECAP_CACHE or ~/.cache/facecap/frames].",
)
@click.option(
    "--dry-run",
    is_flag=True,
    help="Print the resolved options and where each came from (preset, config, flag); train nothing.",
)
@click.option(
    "--export/--no-export",
    "export_after",
    default=True,
    show_default=True,
    help="After training, export model.onnx (the step `trainer export RUN_DIR` runs).",
)
@click.option(
    "--eval/--no-eval",
    "evaluate_after",
    default=None,
    help="Then evaluate the exported model (the step `trainer eval RUN_DIR`) [default: with --export].",
)
@log_options
def fit(actor_dir, preset, resume, settings, dry_run, export_after, evaluate_after, log_level, log_json, **flags):
    """Train a face network on ACTOR_DIR; writes runs/NNNNN-<actor>-<preset>/, then exports model.onnx and
    evaluates it (each step skipped with --no-export / --no-eval)."""
    setup_logging("trainer", log_level, log_json)
    if evaluate_after is None:
        evaluate_after = export_after
    elif evaluate_after and not export_after:
        raise click.UsageError("--eval evaluates the model.onnx this fit exports; drop --no-export or add --no-eval")
    if resume:
        if dry_run:
            from trainer.training.runs import read_options

            options, _ = read_options(resume)
            return _print_options(options, dict.fromkeys(TRAIN_KEYS, f"run folder {resume / 'options.json'}"))
        from trainer.training.train import fit as run_fit  # torch: only once there is training to do

        with logging_redirect_tqdm():  # log lines above the epoch bars
            run_dir = run_fit(actor_dir, resume=resume)
            _after_fit(run_dir, actor_dir, export_after, evaluate_after)
    else:
        if actor_dir is None:
            raise click.UsageError("give ACTOR_DIR (or --resume RUN_DIR)")
        options, origins = _resolved(click.get_current_context(), preset, settings, flags)
        if dry_run:
            return _print_options(options, origins)
        from trainer.training.train import fit as run_fit  # torch: only once there is training to do

        with logging_redirect_tqdm():
            run_dir = run_fit(actor_dir, options)
            _after_fit(run_dir, actor_dir, export_after, evaluate_after)
    click.echo(f"run folder: {run_dir}")


def _after_fit(run_dir: Path, actor_dir: Path | None, export_after: bool, evaluate_after: bool) -> None:
    """The steps after training, as `trainer export` and `trainer eval` run them, logged to the run's log.txt."""
    from trainer.training.runs import RunLog

    log = RunLog(run_dir)
    if export_after:
        from trainer.training.export import export_run  # torch

        export_run(run_dir, actor_dir, log=log)
    if evaluate_after:
        from trainer.training.evaluate import evaluate_run  # torch

        evaluate_run(run_dir, actor_dir, log=log)


def _resolved(ctx: click.Context, preset: str, settings: dict, flags: dict):
    """Preset -> config file -> flags, each layer holding only what it set, and the origin of every value."""
    config_layer, flag_layer = config_extras(ctx), {}
    for name, value in [*flags.items(), ("settings", settings)]:
        where = origin(ctx, name)
        if where is not None and value not in (None, {}):
            layer = flag_layer if where == "command line" else config_layer
            layer.update(value if name == "settings" else {name: value})
    config_source = f"config {config_file(ctx)}"
    options, origins = resolve_options(preset, [(config_source, config_layer), ("flag", flag_layer)])
    origins["preset"] = {"command line": "flag", None: "default"}.get(origin(ctx, "preset"), config_source)
    return options, origins


def _print_options(options: TrainOptions, origins: dict) -> None:
    values = dataclasses.asdict(options)
    width = max(len(k) for k in values)
    click.echo("trainer fit --dry-run: the options a fit would use (nothing trained)")
    for key in sorted(values):
        click.echo(f"  {key:<{width}}  {values[key]!r:<28}  {origins.get(key, 'default')}")


@click.command("eval", cls=Command, context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("actor_dir", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--model", default="model.onnx", help="Model file in the run folder (e.g. model_int8.onnx).")
@click.option("--worst", default=3, type=click.IntRange(min=1), help="Worst frames shown in the heat-map plot.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder for report.md, eval.json and plots [default: RUN_DIR for the run's own actor, "
    "RUN_DIR/eval-<actor> for another].",
)
@click.option("--overwrite", is_flag=True, help="Replace a report in the folder made on another actor's data.")
@config_option()
def evaluate(run_dir, actor_dir, model, worst, out_dir, overwrite):
    """Validation RMSE (mm) of RUN_DIR's exported model beside the mean-face and PCA-floor baselines, plus plots."""
    from trainer.training.evaluate import evaluate_run  # torch

    evaluate_run(run_dir, actor_dir, model=model, worst=worst, log=click.echo, out_dir=out_dir, overwrite=overwrite)


@click.command(cls=Command, context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("actor_dir", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--out", type=click.Path(dir_okay=False, path_type=Path), help="Output file [default: RUN_DIR/model.onnx]."
)
@click.option("--overwrite", is_flag=True, help="Replace an existing --out file (RUN_DIR/model.onnx is the run's own).")
@config_option()
def export(run_dir, actor_dir, out, overwrite):
    """Export RUN_DIR's checkpoint to model.onnx (uint8 input, whitening inside, model card in metadata)."""
    from trainer.training.export import export_run  # torch

    export_run(run_dir, actor_dir, out, log=click.echo, overwrite=overwrite)


@click.command(cls=Command, context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("actor_dir", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--frames", default=256, type=click.IntRange(min=1), help="Training frames used for calibration.")
@click.option(
    "--keep-output-float/--quantize-output", default=True, help="Keep the fc and PCA output layers in float32."
)
@config_option()
def calibrate(run_dir, actor_dir, frames, keep_output_float):
    """Static int8 QDQ model (per-channel weights) of RUN_DIR/model.onnx; reports the RMSE it adds (mm)."""
    from trainer.training.quantize import calibrate_run  # torch

    calibrate_run(run_dir, actor_dir, frames=frames, keep_output_float=keep_output_float, log=click.echo)
