"""onnxruntime: fp32 and the QDQ int8 file on the CPU provider, fp32 on CUDA, fp16 engines on TensorRT.

The session settings are the ones measured fastest on the project's machines (SessionTuning). The provider
that runs the graph is read back from the session: onnxruntime silently falls back to the CPU when a GPU
provider fails to initialise, and a node must not report a GPU it is not using.
"""

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from formats.model_file import onnx_source
from solver_node.backends.base import (
    INPUT_NAME,
    OUTPUT_COEFFS,
    OUTPUT_VERTICES,
    Backend,
    LoadOptions,
    ModelError,
    TensorInfo,
)

# Preference order for provider="auto" without a measurement: fastest available first.
PROVIDER_ORDER = ("tensorrt", "cuda", "cpu")
PROVIDER_NAMES = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}


def physical_core_count() -> int:
    """Cores (not hyper-threads) this process may run on: intra-op threads beyond this only contend."""
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    cores = set()
    for cpu in allowed:
        base = Path(f"/sys/devices/system/cpu/cpu{cpu}/topology")
        try:
            cores.add(
                (base.joinpath("physical_package_id").read_text().strip(), base.joinpath("core_id").read_text().strip())
            )
        except OSError:
            cores.add(("?", str(cpu)))
    return max(1, len(cores))


def resolve_providers(provider: str) -> list[str]:
    """onnxruntime provider names for "auto" | "tensorrt" | "cuda" | "cpu"; CPU is always the last fallback."""
    available = ort.get_available_providers()
    if provider == "auto":
        chosen = [PROVIDER_NAMES[p] for p in PROVIDER_ORDER if PROVIDER_NAMES[p] in available]
    elif provider in PROVIDER_NAMES:
        if PROVIDER_NAMES[provider] not in available:
            raise ModelError(
                f"execution provider {provider!r} ({PROVIDER_NAMES[provider]}) is not available in "
                f"this onnxruntime build; available: {available}"
            )
        chosen = [PROVIDER_NAMES[provider]]
    else:
        raise ModelError(f"unknown execution provider {provider!r}; choose auto, {', '.join(PROVIDER_ORDER)}")
    if PROVIDER_NAMES["cpu"] not in chosen:
        chosen.append(PROVIDER_NAMES["cpu"])
    return chosen


def provider_entries(providers: list[str], model_path: Path, max_batch: int = 256) -> list:
    """Providers with their options. TensorRT builds an engine per input-shape profile, which takes minutes:
    it is cached beside the model (keyed by the model file) and covers batch 1..max_batch in one profile,
    with fp16 on (the network's outputs are cm-scale vertex positions; fp16 keeps them well under 0.1 mm)."""
    entries = []
    for name in providers:
        if name == PROVIDER_NAMES["tensorrt"]:
            meta = (
                ort.InferenceSession(onnx_source(model_path), providers=["CPUExecutionProvider"]).get_inputs()[0].shape
            )
            h, w = meta[2], meta[3]
            cache = model_path.with_name(model_path.name + ".trt-cache")
            entries.append(
                (
                    name,
                    {
                        "trt_fp16_enable": True,
                        "trt_engine_cache_enable": True,
                        "trt_engine_cache_path": str(cache),
                        "trt_timing_cache_enable": True,
                        "trt_profile_min_shapes": f"{INPUT_NAME}:1x1x{h}x{w}",
                        "trt_profile_opt_shapes": f"{INPUT_NAME}:1x1x{h}x{w}",
                        "trt_profile_max_shapes": f"{INPUT_NAME}:{max_batch}x1x{h}x{w}",
                    },
                )
            )
        elif name == PROVIDER_NAMES["cuda"]:
            # Exhaustive cuDNN search once per shape beats the heuristic for a fixed conv stack.
            entries.append((name, {"cudnn_conv_algo_search": "EXHAUSTIVE", "do_copy_in_default_stream": True}))
        else:
            entries.append(name)
    return entries


@dataclass
class SessionTuning:
    """CPU session settings. Defaults are what measured fastest on the project's machines."""

    intra_op_threads: int = 0  # 0 = physical core count
    # Spinning workers save a wake-up per parallel section, but only where cores sit idle: with anything else
    # runnable (the node's own socket threads, a capture node, other jobs) a spinning worker burns the CPU
    # the other thread needed, and a parallel section waits for a descheduled spinner. Measured on the
    # project's 2-core machine under load: 2-5x lower throughput and 2x the CPU per frame with spinning.
    spin: bool = False
    arena: bool = True
    optimization: str = "all"  # "all" | "extended" | "basic" | "none"

    def session_options(self) -> ort.SessionOptions:
        levels = {
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        }
        if self.optimization not in levels:
            raise ModelError(f"unknown graph optimisation level {self.optimization!r}; choose {sorted(levels)}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = self.intra_op_threads or physical_core_count()
        # One network per run and no parallel branches: a second inter-op pool would only steal cores.
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = levels[self.optimization]
        options.enable_cpu_mem_arena = self.arena
        options.enable_mem_pattern = True
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.spin else "0")
        options.log_severity_level = 3
        return options


def precisions_for(provider: str) -> tuple[str, ...]:
    """Precisions onnxruntime runs on one provider: the file decides fp32 or int8 on the CPU; TensorRT builds its
    engine in fp16, with the QDQ file's int8 layers in int8; CUDA runs the fp32 graph (QDQ there is emulated)."""
    return {"tensorrt": ("fp16", "int8"), "cuda": ("fp32",), "cpu": ("fp32", "int8")}[provider]


class OrtBackend(Backend):
    name = "onnxruntime"

    def __init__(self, path, precision: str, options: LoadOptions, provider: str = "auto", tuning=None):
        super().__init__(path, precision, options)
        self.tuning = tuning or SessionTuning(intra_op_threads=options.threads, spin=options.spin)
        self.requested = provider
        self.providers = resolve_providers(provider)
        try:
            self.session = ort.InferenceSession(
                onnx_source(self.path),
                sess_options=self.tuning.session_options(),
                providers=provider_entries(self.providers, self.path, options.max_batch),
            )
        except Exception as error:  # onnxruntime raises its own exception types for bad files
            raise ModelError(
                f"{self.path}: onnxruntime cannot load the model ({type(error).__name__}: {error})"
            ) from None
        actual = self.session.get_providers()[0]
        if provider != "auto" and actual != PROVIDER_NAMES[provider]:
            raise ModelError(
                f"{self.path}: asked for {PROVIDER_NAMES[provider]} but onnxruntime runs the model on {actual} "
                f"(the provider failed to initialise; see onnxruntime's log above)"
            )
        self._provider = actual

    @property
    def provider(self) -> str:
        return self._provider

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vertices, coeffs = self.session.run([OUTPUT_VERTICES, OUTPUT_COEFFS], {INPUT_NAME: batch})
        return vertices, coeffs

    def signature(self):
        def infos(args):
            return [TensorInfo(a.name, a.type, list(a.shape)) for a in args]

        return infos(self.session.get_inputs()), infos(self.session.get_outputs())

    def metadata(self) -> dict[str, str]:
        return self.session.get_modelmeta().custom_metadata_map
