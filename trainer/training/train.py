"""The training loop, as the paper's training section reads (SPEC.md "Training").

Adam (beta2 0.999, eps 1e-8); per step the learning rate and beta1 come from `schedule`; each epoch
visits every training frame once in a seeded random order; loss = MSE of the animated vertices' positions
in cm; dropout 0.2 before fc; augmentation in DataLoader workers with its strength ramped over the first
epochs. On CUDA: bfloat16 autocast (output layer in float32) and channels-last. On the CPU: deterministic
algorithms and a fixed seed per epoch, so a run (and a resumed run) repeats bit for bit.

    trainer fit actor_dir/ --preset quick          # CPU, minutes
    trainer fit actor_dir/ --preset paper          # one GPU, hours
    trainer fit --resume runs/00003-anna-quick/    # after a crash or Ctrl-C: loses at most one epoch

`fit()` only trains; `trainer fit` then runs export and eval as their own steps (trainer/training/cli.py).

Must never: overwrite a good checkpoint with a diverged one, train on an actor_dir that failed its check,
or augment validation frames.
"""

import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.atomic import atomic_write
from common.errors import FacecapError, OutputConflict
from common.ownership import OutputLock, OutputRecord, claim_output, existing_record, input_identity
from trainer.training.augment import AugmentRanges
from trainer.training.data import (
    FitError,
    animated_indices,
    autocast,
    load_data,
    open_actor,
    predict,
    to_memory_format,
)
from trainer.training.dataset import EpochSampler, FrameSet, TrainFrames, whitening_stats, worker_init
from trainer.training.metrics import loss_to_rmse_mm
from trainer.training.networks import ConvFaceNet, build_network, component_scales, pca_basis
from trainer.training.options import TrainOptions
from trainer.training.runs import (
    RunLog,
    load_checkpoint,
    new_run_dir,
    read_options,
    save_checkpoint,
    write_options,
)
from trainer.training.schedule import beta1, learning_rate, rampdown_epochs_for

ADAM_BETA2 = 0.999
ADAM_EPS = 1e-8


class TrainingDiverged(FacecapError, RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


def pick_device(requested: str) -> torch.device:
    if requested == "cuda" or (requested == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise FitError("--device cuda asked for, but torch sees no CUDA device")
        return torch.device("cuda")
    return torch.device("cpu")


def configure_torch(options: TrainOptions, device: torch.device) -> None:
    torch.set_num_threads(max(1, options.threads))
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    else:
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


def masked_mse(pred: torch.Tensor, target: torch.Tensor, animated: torch.Tensor) -> torch.Tensor:
    """Mean over batch, animated vertices and x/y/z of the squared error in cm^2 (the paper's loss)."""
    return torch.mean(torch.square(pred.index_select(1, animated) - target))


def new_network(options: TrainOptions, actor, train: FrameSet, run_dir: Path, log: RunLog) -> ConvFaceNet:
    net = ConvFaceNet(len(actor.template.vertices), options.input_hw, options.width, dropout=options.dropout)
    mean_px, std_px = whitening_stats(train.images)
    net.set_whitening(mean_px, std_px)
    pca_path = run_dir / "pca.npz"
    if pca_path.is_file():
        with np.load(pca_path) as pca:
            mean, basis, variances = pca["mean"], pca["basis"], pca["variances"]
    else:
        mean, basis, variances = pca_basis(train.vertices, net.coeff_count, seed=options.seed)
        total = float(np.var(train.vertices.reshape(len(train), -1), axis=0, dtype=np.float64, ddof=1).sum())
        explained = float(variances.sum() / total) if total > 0 else 1.0
        with atomic_write(pca_path) as fh:
            np.savez(fh, mean=mean, basis=basis, variances=variances, explained=explained)
        log(
            f"PCA output layer: {net.coeff_count} components explain {100 * explained:.3f}% of the training "
            f"meshes' variance"
        )
    net.set_pca_output(mean, basis, component_scales(variances) if options.whiten_coeffs else None)
    log(f"whitening over {train.images.size:,} training pixels: mean {mean_px:.3f}, std {std_px:.3f}")
    return net


def fit(actor_dir=None, options: TrainOptions | None = None, resume=None, quiet: bool = False) -> Path:
    """Train (or resume) a run; returns its folder, holding checkpoint.pt, options.json and the log.

    Only trains: export (`trainer.training.export.export_run`) and evaluation
    (`trainer.training.evaluate.evaluate_run`) are the next steps, which `trainer fit` runs unless told not to.
    """
    if resume:
        run_dir = Path(resume)
        options, stored_actor_dir = read_options(run_dir)
        actor_dir = actor_dir or stored_actor_dir
    elif options is None or actor_dir is None:
        raise FitError("fit needs an actor_dir and options (or resume=run_dir)")
    actor = open_actor(actor_dir)  # raises ActorDirError with every problem before anything is written
    device = pick_device(options.device)
    train, val = load_data(actor, actor_dir, options)  # every frame read before a run folder exists
    if not resume:
        run_dir = new_run_dir(options.runs_dir, actor.name, options.preset)
        try:
            write_options(run_dir, options, Path(actor_dir).resolve())
        except OSError:
            shutil.rmtree(run_dir, ignore_errors=True)  # a full disk leaves no empty run folder behind
            raise
    with OutputLock(run_dir, "trainer fit"):  # one fit (or resume) of a run folder at a time
        claim_run(run_dir, actor, actor_dir, options)
        return _fit_locked(run_dir, actor, options, resume, quiet, device, (train, val))


def claim_run(run_dir: Path, actor, actor_dir, options: TrainOptions) -> None:
    """A run trains on one actor's data: a resume with another actor_dir, or the same one changed since (shots
    added, replaced), would mix two data sets in one network, so it is refused naming both."""
    record = OutputRecord("trainer fit", actor=actor.name, input_digest=input_identity(actor_dir))
    earlier = existing_record(run_dir, "run")
    if earlier is not None and record.differences(earlier):
        raise OutputConflict(
            f"{run_dir}: this run trained on {earlier.describe()}; {actor_dir} is {record.describe()} (they differ "
            f"in {'; '.join(record.differences(earlier))}); a resume must use the same data: start a new run "
            f"with `trainer fit {actor_dir}`"
        )
    if earlier is None:  # a new run, or one made before runs recorded their data
        claim_output(run_dir, "run", record).begin()


def _fit_locked(run_dir: Path, actor, options: TrainOptions, resume, quiet: bool, device, data):
    train, val = data
    log = RunLog(run_dir, quiet=quiet)
    configure_torch(options, device)
    log(
        f"{'resuming' if resume else 'starting'} run {run_dir} on {device} ({torch.get_num_threads()} threads): "
        f"actor {actor.name}, preset {options.preset}"
    )
    log(
        f"{len(train)} training frames ({len(actor.train_shots)} shots), {len(val)} validation frames "
        f"({len(actor.val_shots)} shots), input {options.input_hw[0]}x{options.input_hw[1]}"
    )

    state = load_checkpoint(run_dir) if resume else None
    torch.manual_seed(options.seed)
    if state is None:
        net = new_network(options, actor, train, run_dir, log)
        start_epoch, history = 0, []
    else:
        net = build_network(state["network"])
        net.load_state_dict(state["model"])
        start_epoch, history = state["epoch"] + 1, state["history"]
        log(f"checkpoint at the end of epoch {state['epoch'] + 1}: continuing with epoch {start_epoch + 1}")
    net.to(device)
    if device.type == "cuda":
        net.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(net.parameters(), lr=options.lr, betas=(0.9, ADAM_BETA2), eps=ADAM_EPS)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
    log(f"network: {sum(p.numel() for p in net.parameters()):,} parameters, flatten {net.flatten_width}")

    if start_epoch < options.epochs:
        train_epochs(net, optimizer, train, val, actor, options, device, run_dir, log, start_epoch, history)
    return run_dir


def train_epochs(
    net,
    optimizer,
    train: FrameSet,
    val: FrameSet,
    actor,
    options: TrainOptions,
    device,
    run_dir,
    log: RunLog,
    start_epoch: int,
    history: list,
) -> None:
    animated_np = animated_indices(actor.template)
    animated = torch.from_numpy(animated_np).to(device)
    # Meshes live on the training device once (0.9 GB for the paper's 15k frames x 5k vertices), so a step
    # moves only its pictures.
    targets = torch.from_numpy(np.ascontiguousarray(train.vertices[:, animated_np])).to(device)
    val_targets = torch.from_numpy(np.ascontiguousarray(val.vertices[:, animated_np]))
    sampler = EpochSampler(len(train), options.seed, options.aug_rampup_epochs)
    workers = max(0, options.workers)
    loader = torch.utils.data.DataLoader(
        TrainFrames(train.images, AugmentRanges.from_dict(options.augment), options.seed),
        batch_size=options.batch_size,
        sampler=sampler,
        num_workers=workers,
        worker_init_fn=worker_init,
        persistent_workers=workers > 0,
        pin_memory=device.type == "cuda",
        prefetch_factor=4 if workers > 0 else None,
        # Workers are spawned, not forked: a fork of a process whose thread pools (torch, onnxruntime,
        # ZeroMQ) are already running can inherit a held lock and hang forever (seen in the test suite).
        multiprocessing_context="spawn" if workers > 0 else None,
    )
    steps_per_epoch = len(loader)
    rampdown = rampdown_epochs_for(options.epochs, options.rampdown_fraction)
    for epoch in range(start_epoch, options.epochs):
        sampler.set_epoch(epoch)
        torch.manual_seed(options.seed * 1000 + epoch)  # dropout draws: same per epoch after a resume
        net.train()
        started, seen, loss_sum = time.perf_counter(), 0, 0.0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{options.epochs}", unit="batch", leave=False, dynamic_ncols=True)
        for step, (images, indices) in enumerate(bar):
            t_epochs = epoch + step / steps_per_epoch
            lr, b1 = (
                learning_rate(t_epochs, options.epochs, options.lr, rampdown, options.rampup_start),
                beta1(t_epochs, options.epochs, rampdown),
            )
            for group in optimizer.param_groups:
                group["lr"], group["betas"] = lr, (b1, ADAM_BETA2)
            images = to_memory_format(images.to(device, non_blocking=True), device)
            target = targets[indices.to(device, non_blocking=True)]
            with autocast(device, options.amp):
                vertices, _ = net(images)
            loss = masked_mse(vertices.float(), target, animated)
            value = float(loss.detach())
            if not math.isfinite(value):
                checkpoint = run_dir / "checkpoint.pt"
                kept = (
                    f"the last good checkpoint {checkpoint} (end of epoch {epoch}) is kept"
                    if checkpoint.is_file()
                    else "no checkpoint had been written yet"
                )
                message = (
                    f"training loss became {value} at epoch {epoch + 1}, step {step + 1} (lr {lr:.3g}); "
                    f"{kept}. Lower --lr or check the actor's meshes/frames, then "
                    f"`trainer fit --resume {run_dir}`."
                )
                log(message)
                raise TrainingDiverged(message)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            seen += len(images)
            loss_sum += value * len(images)
            bar.set_postfix(loss=f"{value:.4g}", lr=f"{lr:.2g}")
        bar.close()
        seconds = time.perf_counter() - started
        train_loss = loss_sum / max(seen, 1)
        val_pred, _ = predict(net, val.images, device, desc="validate")
        val_loss = float(torch.mean(torch.square(torch.from_numpy(val_pred[:, animated_np]) - val_targets)))
        record = {
            "epoch": epoch + 1,
            "train_loss_cm2": train_loss,
            "val_loss_cm2": val_loss,
            "train_rmse_mm": loss_to_rmse_mm(train_loss),
            "val_rmse_mm": loss_to_rmse_mm(val_loss),
            "lr_end": lr,
            "beta1_end": b1,
            "seconds": seconds,
            "frames_per_s": seen / seconds,
        }
        history.append(record)
        log.epoch(record)
        save_checkpoint(
            run_dir,
            {
                "network": net.describe(),
                "model": {k: v.cpu() for k, v in net.state_dict().items()},
                "optimizer": optimizer.state_dict(),
                "epoch": epoch,
                "history": history,
                "options": options.to_json(),
            },
        )
        log(
            f"epoch {epoch + 1}/{options.epochs}: train loss {train_loss:.5f} cm^2, val loss {val_loss:.5f} cm^2 "
            f"(val RMSE {record['val_rmse_mm']:.3f} mm), {seen / seconds:.1f} frames/s, {seconds:.1f} s"
        )
