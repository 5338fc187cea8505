"""ONNX export of a trained face network: model.onnx with whitening in the graph and the model card in metadata.

Graph: input `image` uint8 (N, 1, H, W) -> Cast -> (x - mean) / std -> conv net -> outputs `vertices`
float32 (N, V, 3) cm and `coeffs` float32 (N, 160). N is dynamic. Metadata = ModelCard.to_metadata();
the card's basis/mean/whitening are taken from the network itself so they cannot disagree with the graph.
`make_test_model` gives other parts a real, small ONNX file in about a second.

Must never: leave a half-written model.onnx (temp file + rename), or write a model that onnx.checker
rejects or whose onnxruntime output differs from torch's by more than 1e-4 cm.
"""

import copy
import dataclasses
import errno
import io
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from common.atomic import commit, fsync_file, named, partial_path
from common.errors import FacecapError
from common.ownership import refuse_existing
from formats.model_file import onnx_source, write_check_frames
from formats.rig import ActorRig
from formats.rigsolve import SolveSettings
from protocol.model_card import ModelCard
from protocol.topology import topology_hash
from trainer.training.confidence import DEFINITION, calibrate_threshold, coefficient_stats
from trainer.training.data import animated_indices, load_data, open_actor, predict
from trainer.training.metrics import rmse_mm
from trainer.training.networks import COEFF_COUNT, ConvFaceNet, build_network, component_scales, pca_basis
from trainer.training.runs import RunError, load_checkpoint, read_options

OPSET = 17
ROUND_TRIP_TOLERANCE_CM = 1e-4


class ExportError(FacecapError, RuntimeError):
    """The export could not be made or failed its own checks; the message names the file."""


class _UInt8Graph(nn.Module):
    """What goes into the ONNX graph: the network on a uint8 image (the net whitens internally)."""

    def __init__(self, net: ConvFaceNet):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor):
        return self.net(image)


def _card_from_net(net: ConvFaceNet, card: ModelCard) -> ModelCard:
    weight = net.output.weight.detach().cpu().numpy()  # (3V, K)
    bias = net.output.bias.detach().cpu().numpy()
    if card.vertex_count != net.vertex_count:
        raise ExportError(
            f"model card says vertex_count={card.vertex_count} but the network outputs {net.vertex_count} vertices"
        )
    if tuple(card.input_hw) != tuple(net.input_hw):
        raise ExportError(f"model card says input_hw={tuple(card.input_hw)} but the network takes {net.input_hw}")
    out = dataclasses.replace(
        card,
        basis=np.ascontiguousarray(weight.T, np.float32),
        mean=bias.astype(np.float32),
        whitening_mean=float(net.whitening_mean),
        whitening_std=float(net.whitening_std),
        extra={"confidence": DEFINITION, **card.extra},
    )
    out.validate("model card")
    return out


def export_model(net: ConvFaceNet, card: ModelCard, path, check_batch: int = 2) -> ModelCard:
    """Write `net` to `path` as model.onnx with `card` as metadata; returns the card as written."""
    path = Path(path)
    net = copy.deepcopy(net).to("cpu", memory_format=torch.contiguous_format).float().eval()
    card = _card_from_net(net, card)
    h, w = net.input_hw
    example = torch.zeros(1, 1, h, w, dtype=torch.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # the legacy path is chosen on purpose
            # The exporter restores the wrapper's training flag afterwards, so the wrapper itself must be in
            # eval mode or dropout comes back on for the round-trip check.
            # The legacy TorchScript exporter: for a plain conv stack it gives a clean Conv/Relu/Gemm graph
            # in well under a second, where the dynamo path takes several seconds per export.
            graph = io.BytesIO()  # in memory: torch's exporter cannot take a path that is not UTF-8
            torch.onnx.export(
                _UInt8Graph(net).eval(),
                (example,),
                graph,
                dynamo=False,
                opset_version=OPSET,
                input_names=["image"],
                output_names=["vertices", "coeffs"],
                dynamic_axes={"image": {0: "N"}, "vertices": {0: "N"}, "coeffs": {0: "N"}},
                do_constant_folding=True,
            )
        model = onnx.load_from_string(graph.getvalue())
        del model.metadata_props[:]
        for key, value in card.to_metadata().items():
            model.metadata_props.add(key=key, value=value)
        model.producer_name = "facecap trainer"
        onnx.checker.check_model(model, full_check=True)
        onnx.save(model, str(tmp))
        _check_round_trip(net, tmp, check_batch)
        fsync_file(tmp)
        commit(tmp, path)
    except Exception as error:
        tmp.unlink(missing_ok=True)
        if isinstance(error, ExportError):
            raise
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
            raise named(error, path) from None  # a full or read-only disk: the CLI's one line, exit 3
        raise ExportError(f"{path}: export failed ({type(error).__name__}: {error})") from error
    return card


def _check_round_trip(net: ConvFaceNet, onnx_path: Path, batch: int) -> None:
    net.eval()
    h, w = net.input_hw
    rng = np.random.default_rng(12345)
    image = rng.integers(0, 256, size=(batch, 1, h, w), dtype=np.uint8)
    session = ort.InferenceSession(onnx_source(onnx_path), providers=["CPUExecutionProvider"])
    got_vertices, got_coeffs = session.run(["vertices", "coeffs"], {"image": image})
    with torch.no_grad():
        want_vertices, want_coeffs = (t.numpy() for t in net(torch.from_numpy(image)))
    error_cm = float(np.abs(got_vertices - want_vertices).max())
    if got_vertices.shape != want_vertices.shape or error_cm > ROUND_TRIP_TOLERANCE_CM:
        raise ExportError(
            f"{onnx_path}: onnxruntime output differs from torch by {error_cm:.3g} cm "
            f"(limit {ROUND_TRIP_TOLERANCE_CM} cm); shapes {got_vertices.shape} vs {want_vertices.shape}"
        )
    if got_coeffs.shape != want_coeffs.shape:
        raise ExportError(f"{onnx_path}: coeffs shape {got_coeffs.shape}, expected {want_coeffs.shape}")


def random_smooth_deformations(
    rest: np.ndarray, count: int, rng: np.random.Generator, bumps: int = 3, amplitude_cm: float = 0.4
) -> np.ndarray:
    """(count, V, 3) meshes: rest plus a few Gaussian bumps of random position, size and direction."""
    rest = np.asarray(rest, np.float32)
    extent = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0))) or 1.0
    centres = rest[rng.integers(0, len(rest), size=count * bumps)]  # (count*bumps, 3)
    radii = extent * rng.uniform(0.05, 0.25, size=count * bumps)
    directions = rng.standard_normal((count * bumps, 3)) * amplitude_cm
    out = np.repeat(rest[None], count, axis=0)
    for i in range(count * bumps):
        falloff = np.exp(-np.sum((rest - centres[i]) ** 2, axis=1) / (2 * radii[i] ** 2))
        out[i // bumps] += falloff[:, None] * directions[i]
    return out.astype(np.float32)


def _smooth_images(count: int, hw: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(count, 1, H, W) uint8 blurry random pictures, closer to camera frames than white noise."""
    h, w = hw
    coarse = rng.uniform(0, 255, size=(count, 1, max(2, h // 8), max(2, w // 8))).astype(np.float32)
    fine = torch.nn.functional.interpolate(torch.from_numpy(coarse), size=(h, w), mode="bilinear", align_corners=False)
    return fine.clamp(0, 255).to(torch.uint8).numpy()


def rig_fields(rig: ActorRig | None, settings: SolveSettings | None = None) -> dict:
    """The model card's rig fields for an actor's rig (none for an actor without one)."""
    if rig is None:
        return {}
    return {"rig": rig.rig, "rig_deltas": rig.deltas, "rig_solve": (settings or SolveSettings()).to_dict()}


def make_test_model(
    path,
    template_mesh,
    input_hw=(60, 80),
    seed=0,
    *,
    actor="test",
    width=0.125,
    source_size=None,
    crop=None,
    rig: ActorRig | None = None,
) -> ModelCard:
    """Export an untrained small network of the real architecture with a real PCA output layer.

    The output layer holds a 160-component PCA of random smooth deformations of `template_mesh`
    (a formats.mesh.Mesh or anything with .vertices/.triangles/.mask/.regions); the fc layer is
    rescaled so that blurry pictures give unit-variance coefficients, i.e. faces of the PCA's own spread.
    """
    rng = np.random.default_rng(seed)
    rest = np.asarray(template_mesh.vertices, np.float32)
    triangles = np.asarray(template_mesh.triangles, np.int64)
    vertex_count = len(rest)
    mask = getattr(template_mesh, "mask", None)
    mask = np.ones(vertex_count, bool) if mask is None else np.asarray(mask, bool)
    regions = {k: np.asarray(v, np.uint32) for k, v in (getattr(template_mesh, "regions", None) or {}).items()}
    h, w = int(input_hw[0]), int(input_hw[1])
    if source_size is None:
        source_size = (w * 4, h * 4)
    if crop is None:
        crop = (0, 0, int(source_size[0]), int(source_size[1]))

    mean, basis, variances = pca_basis(random_smooth_deformations(rest, 2 * COEFF_COUNT + 40, rng), COEFF_COUNT)
    torch.manual_seed(seed)
    net = ConvFaceNet(vertex_count, (h, w), width=width)
    net.set_pca_output(mean, basis, component_scales(variances))
    net.set_whitening(127.5, 64.0)
    net.eval()
    with torch.no_grad():
        _, coeffs = net(torch.from_numpy(_smooth_images(64, (h, w), rng)))
        spread = coeffs.std(dim=0).clamp_min(1e-6)
        scale = 1.0 / spread  # whitened coefficients: the output layer holds the components' spread
        net.fc.weight.mul_(scale[:, None])
        net.fc.bias.copy_(scale * (net.fc.bias - coeffs.mean(dim=0)))
        train_coeffs = net(torch.from_numpy(_smooth_images(128, (h, w), rng)))[1].numpy()
        val_coeffs = net(torch.from_numpy(_smooth_images(64, (h, w), rng)))[1].numpy()
    coeff_mean, coeff_cov = coefficient_stats(train_coeffs)
    tri_u32 = triangles.astype(np.uint32)
    topo = topology_hash(vertex_count, tri_u32)
    card = ModelCard(
        actor=actor,
        model_id=f"{actor}-untrained-s{seed}-{topo[:8]}",
        crop=tuple(int(v) for v in crop),
        source_size=tuple(int(v) for v in source_size),
        input_hw=(h, w),
        vertex_count=vertex_count,
        topology_hash=topo,
        units="cm",
        triangles=tri_u32,
        rest=rest,
        mask=mask.astype(np.uint8),
        basis=basis,
        mean=mean,
        coeff_mean=coeff_mean,
        coeff_cov=coeff_cov,
        confidence_threshold=calibrate_threshold(val_coeffs, coeff_mean, coeff_cov),
        regions=regions,
        extra={"trained": "false"},
        **rig_fields(rig),
    )
    return export_model(net, card, path)


CHECK_FRAMES = 32  # validation frames written beside the model for the solver's precision check

# Training frames used for the coefficient statistics: an even subsample is plenty for a 160-d covariance.
COEFF_STATS_MAX_FRAMES = 4000


def check_export_target(run_dir: Path, out_path, overwrite: bool) -> None:
    if out_path is None or overwrite or not Path(out_path).exists():
        return
    if Path(out_path).resolve() == (run_dir / "model.onnx").resolve():
        return  # the run's own model, made again from its checkpoint
    refuse_existing(out_path)


def export_run(run_dir, actor_dir=None, out_path=None, log=print, overwrite: bool = False) -> ModelCard:
    """model.onnx of a run folder from its checkpoint: card with RMSEs, coefficient statistics, threshold.
    An existing out_path other than the run's own model.onnx is replaced only with overwrite."""
    run_dir = Path(run_dir)
    options, stored_actor_dir = read_options(run_dir)
    check_export_target(run_dir, out_path, overwrite)
    actor_dir = actor_dir or stored_actor_dir
    state = load_checkpoint(run_dir)
    if state is None:
        raise RunError(f"{run_dir}: no checkpoint.pt yet; train at least one epoch (`trainer fit`)")

    net = build_network(state["network"])
    net.load_state_dict(state["model"])
    net.eval()
    actor = open_actor(actor_dir)
    train, val = load_data(actor, actor_dir, options)
    train = train.subsample(COEFF_STATS_MAX_FRAMES)
    device = torch.device("cpu")
    animated = animated_indices(actor.template)
    train_vertices, train_coeffs = predict(net, train.images, device, desc="export: training frames")
    val_vertices, val_coeffs = predict(net, val.images, device, desc="export: validation frames")
    coeff_mean, coeff_cov = coefficient_stats(train_coeffs)
    template = actor.template
    triangles = np.asarray(template.triangles, np.uint32)
    topo = topology_hash(len(template.vertices), triangles)
    mask = np.zeros(len(template.vertices), np.uint8)
    mask[animated] = 1
    card = ModelCard(
        actor=actor.name,
        model_id=f"{actor.name}-{run_dir.name}-e{state['epoch'] + 1}",
        crop=actor.crop.as_tuple(),
        source_size=tuple(actor.source_size),
        input_hw=tuple(net.input_hw),
        vertex_count=len(template.vertices),
        topology_hash=topo,
        units="cm",
        triangles=triangles,
        rest=np.asarray(template.vertices, np.float32),
        mask=mask,
        basis=np.zeros((net.coeff_count, 3), np.float32),
        mean=np.zeros(3, np.float32),
        coeff_mean=coeff_mean,
        coeff_cov=coeff_cov,
        confidence_threshold=calibrate_threshold(val_coeffs, coeff_mean, coeff_cov),
        regions={k: np.asarray(v, np.uint32) for k, v in template.regions.items()},
        train_rmse_mm=rmse_mm(train_vertices, train.vertices, animated),
        val_rmse_mm=rmse_mm(val_vertices, val.vertices, animated),
        extra={"preset": options.preset, "epochs": str(state["epoch"] + 1), "run": run_dir.name},
        **rig_fields(actor.rig),
    )
    out_path = Path(out_path) if out_path else run_dir / "model.onnx"
    written = export_model(net, card, out_path)
    # Held-out frames beside the model: the solver checks a faster precision against fp32 on them.
    write_check_frames(out_path, val.subsample(CHECK_FRAMES).images)
    log(
        f"exported {out_path}: val RMSE {written.val_rmse_mm:.3f} mm, train RMSE {written.train_rmse_mm:.3f} mm, "
        f"confidence threshold {written.confidence_threshold:.2f}"
    )
    return written
