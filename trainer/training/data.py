"""What training, export, evaluation and calibration all read: an actor's frames and meshes, and the
network's predictions for a set of frames.

The modules of `trainer.training` form a tree with `train` and the steps after it (`export`, `evaluate`,
`quantize`) as leaves: they share this module and never import each other's loops.
Must never: augment the frames it predicts for (validation and export see the frames as captured).
"""

import numpy as np
import torch
from tqdm import tqdm

from common.errors import FacecapError
from trainer.actordir import load_actor
from trainer.actordir.actor import count_frames_to_decode
from trainer.training.dataset import FrameSet, load_split
from trainer.training.networks import ConvFaceNet
from trainer.training.options import TrainOptions
from trainer.training.precision import use_bf16


class FitError(FacecapError, RuntimeError):
    """A fit that cannot start (no validation shots, ...); the message says what to fix."""


def open_actor(actor_dir):
    """load_actor with its full problem list (ActorDirError) before any training work starts.

    The same checks as `trainer check` (every frame decoded, checksums compared): fit refuses what check refuses.
    """
    total = count_frames_to_decode(actor_dir)
    with tqdm(total=total, desc="checking frames", unit="frame", disable=total == 0, dynamic_ncols=True) as bar:
        return load_actor(actor_dir, decode="all", progress=bar.update)


def load_data(actor, actor_dir, options: TrainOptions) -> tuple[FrameSet, FrameSet]:
    if not actor.train_shots:
        raise FitError(f'{actor_dir}: no shots with split = "train" in their shot.toml')
    if not actor.val_shots:
        raise FitError(f'{actor_dir}: no shots with split = "val"; hold out at least one shot for validation')
    train = load_split(actor, actor_dir, actor.train_shots, options.input_hw, options.cache_dir, "train")
    val = load_split(actor, actor_dir, actor.val_shots, options.input_hw, options.cache_dir, "val")
    return train.subsample(options.max_train_frames), val.subsample(options.max_val_frames)


def animated_indices(template) -> np.ndarray:
    mask = getattr(template, "mask", None)
    return np.arange(len(template.vertices)) if mask is None else np.flatnonzero(np.asarray(mask, bool))


@torch.no_grad()
def predict(
    net: ConvFaceNet, images: np.ndarray, device: torch.device, batch_size: int = 128, desc: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Network outputs (vertices (T, V, 3) cm, coeffs (T, K)) for uint8 images (T, H, W); never augmented."""
    net.eval()
    vertices = np.empty((len(images), net.vertex_count, 3), np.float32)
    coeffs = np.empty((len(images), net.coeff_count), np.float32)
    starts = range(0, len(images), batch_size)
    for start in tqdm(starts, desc=desc, unit="batch", leave=False, disable=desc is None, dynamic_ncols=True):
        batch = torch.from_numpy(np.array(images[start : start + batch_size])[:, None]).to(device)
        with autocast(device):
            v, c = net(to_memory_format(batch, device))
        vertices[start : start + len(batch)] = v.float().cpu().numpy()
        coeffs[start : start + len(batch)] = c.float().cpu().numpy()
    return vertices, coeffs


def autocast(device: torch.device, enabled: bool = True):
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_bf16(device.type, enabled))


def to_memory_format(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last) if device.type == "cuda" else x
