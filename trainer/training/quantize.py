"""`trainer calibrate`: static int8 QDQ model.onnx (per-channel weights) calibrated on real training frames.

onnxruntime.quantization.quantize_static with a CalibrationDataReader over an even sample of the run's
preprocessed training frames (the same cache training used). The output layer (the PCA basis, 160 -> 3V)
and the fc layer before it stay in float: the output weights are the basis clients decode coefficient
streams with, and int8 in these two layers adds error on every vertex for little speed. Writes model_int8.onnx
(card quantization = "int8-qdq") and
calibrate.json with the RMSE it adds on the validation frames, in mm.

Must never: calibrate on validation frames (that would flatter the added error), or replace model.onnx.
"""

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    QuantFormat,
    QuantType,
    quant_pre_process,
    quantize_static,
)

from common.atomic import atomic_path
from common.ownership import sha256_file
from formats.model_file import onnx_source, read_card
from trainer.training.data import animated_indices, load_data, open_actor
from trainer.training.evaluate import run_onnx
from trainer.training.metrics import rmse_mm
from trainer.training.runs import RunError, read_options, write_json


class FrameReader(CalibrationDataReader):
    """Feeds uint8 (N, 1, H, W) batches of training frames to the calibrator."""

    def __init__(self, images: np.ndarray, batch_size: int = 16):
        self.images, self.batch_size, self.position = images, batch_size, 0

    def get_next(self):
        if self.position >= len(self.images):
            return None
        batch = np.ascontiguousarray(self.images[self.position : self.position + self.batch_size])[:, None]
        self.position += self.batch_size
        return {"image": batch}

    def rewind(self):
        self.position = 0


def head_nodes(model: onnx.ModelProto) -> list[str]:
    """The fc (flatten -> 160) and output (160 -> 3V) Gemms: kept in float by default.

    Both are small (under 2% of the multiply-adds at 120x160) but every vertex depends on them; measured on
    the synthetic actor's quick run, int8 there added most of the quantisation error.
    """
    return [
        n.name
        for n in model.graph.node
        if n.op_type in ("Gemm", "MatMul", "Add") and ("/output/" in n.name or "/fc/" in n.name)
    ]


def quantize_model(float_path, out_path, calibration_images: np.ndarray, keep_output_float: bool = True) -> Path:
    float_path, out_path = Path(float_path), Path(out_path)
    card = read_card(float_path)
    with tempfile.TemporaryDirectory(dir=out_path.parent) as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        try:
            quant_pre_process(str(float_path), str(prepared), skip_symbolic_shape=True)
        except Exception:  # pre-processing only helps; the float model itself is valid input
            prepared = float_path
        exclude = head_nodes(onnx.load(str(prepared))) if keep_output_float else []
        quantized = Path(tmp) / "quantized.onnx"
        quantize_static(
            str(prepared),
            str(quantized),
            FrameReader(calibration_images),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            # 7-bit weights: without VNNI (AVX2, AVX-512F) the u8 x s8 kernels add pairs of products in int16 and
            # saturate, which turned this network's output into noise on an AVX2-only AMD EPYC. A model is
            # exported once and solved on whatever CPU the node lands on, so it must be safe on all of them.
            reduce_range=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=exclude,
            extra_options={"ActivationSymmetric": False},
        )
        model = onnx.load(str(quantized))
        card = dataclasses.replace(
            card,
            quantization="int8-qdq",
            model_id=card.model_id + "-int8",
            extra={
                **card.extra,
                "float_model_id": card.model_id,
                # the solver runs an int8 model only beside the very float model it was calibrated from
                "float_model_sha256": sha256_file(float_path),
                "calibration_frames": str(len(calibration_images)),
            },
        )
        del model.metadata_props[:]
        for key, value in card.to_metadata().items():
            model.metadata_props.add(key=key, value=value)
        onnx.checker.check_model(model)
        with atomic_path(out_path) as partial:
            onnx.save(model, str(partial))
    return out_path


def _frames_per_s(model_path, images: np.ndarray, repeats: int = 30) -> float:
    session = ort.InferenceSession(onnx_source(model_path), providers=["CPUExecutionProvider"])
    frame = np.ascontiguousarray(images[:1])[:, None]
    session.run(None, {"image": frame})
    started = time.perf_counter()
    for _ in range(repeats):
        session.run(None, {"image": frame})
    return repeats / (time.perf_counter() - started)


def calibrate_run(run_dir, actor_dir=None, frames: int = 256, keep_output_float: bool = True, log=print) -> dict:
    run_dir = Path(run_dir)
    float_path = run_dir / "model.onnx"
    if not float_path.is_file():
        raise RunError(f"{float_path}: not found; run `trainer export {run_dir}` first")
    options, stored_actor_dir = read_options(run_dir)
    actor_dir = actor_dir or stored_actor_dir
    actor = open_actor(actor_dir)
    train, val = load_data(actor, actor_dir, options)
    calibration = train.subsample(frames).images
    out_path = quantize_model(float_path, run_dir / "model_int8.onnx", calibration, keep_output_float)
    animated = animated_indices(actor.template)
    fp32_pred, _ = run_onnx(float_path, val.images, desc="calibrate: fp32 on validation")
    int8_pred, _ = run_onnx(out_path, val.images, desc="calibrate: int8 on validation")
    fp32_rmse, int8_rmse = rmse_mm(fp32_pred, val.vertices, animated), rmse_mm(int8_pred, val.vertices, animated)
    result = {
        "model": str(out_path),
        "calibration_frames": int(len(calibration)),
        "validation_frames": len(val),
        "fp32_rmse_mm": fp32_rmse,
        "int8_rmse_mm": int8_rmse,
        "added_rmse_mm": int8_rmse - fp32_rmse,
        "int8_vs_fp32_rmse_mm": rmse_mm(int8_pred, fp32_pred, animated),
        "output_layer_float": keep_output_float,
        "fp32_frames_per_s_batch1": _frames_per_s(float_path, val.images),
        "int8_frames_per_s_batch1": _frames_per_s(out_path, val.images),
    }
    write_json(run_dir / "calibrate.json", result)
    log(
        f"int8 QDQ model {out_path}: val RMSE {int8_rmse:.3f} mm vs fp32 {fp32_rmse:.3f} mm (adds "
        f"{result['added_rmse_mm']:+.3f} mm; {result['int8_vs_fp32_rmse_mm']:.3f} mm from fp32's output); batch-1 "
        f"{result['int8_frames_per_s_batch1']:.0f} vs {result['fp32_frames_per_s_batch1']:.0f} frames/s"
    )
    return result
