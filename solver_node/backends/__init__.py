"""Every inference library the solver can run a model with, behind one interface (base.Backend).

Providers as the command line names them: "cpu" (onnxruntime's CPU provider), "cuda" and "tensorrt"
(onnxruntime's GPU providers), "openvino" (OpenVINO's CPU plugin). `candidates()` lists the
(provider, precision) pairs this machine can run, which `--provider auto --precision auto` measures.
"""

from pathlib import Path

import onnxruntime

from solver_node.backends import ov
from solver_node.backends.base import PRECISIONS, Backend, LoadOptions, ModelError, TensorInfo
from solver_node.backends.ort import PROVIDER_NAMES, OrtBackend, SessionTuning, precisions_for

PROVIDERS = ("tensorrt", "cuda", "cpu", "openvino")

__all__ = [
    "PRECISIONS",
    "PROVIDERS",
    "Backend",
    "LoadOptions",
    "ModelError",
    "TensorInfo",
    "candidates",
    "open_backend",
]


def provider_available(provider: str) -> bool:
    if provider == "openvino":
        return ov.available()
    return PROVIDER_NAMES[provider] in onnxruntime.get_available_providers()


def precisions(provider: str) -> tuple[str, ...]:
    return ov.precisions() if provider == "openvino" else precisions_for(provider)


def candidates(has_int8: bool) -> list[tuple[str, str]]:
    """(provider, precision) pairs runnable here; int8 only where a calibrated int8 file exists."""
    return [
        (provider, precision)
        for provider in PROVIDERS
        if provider_available(provider)
        for precision in precisions(provider)
        if precision != "int8" or has_int8
    ]


def open_backend(provider: str, precision: str, path: Path, options: LoadOptions, tuning: SessionTuning | None = None):
    """A loaded backend for `path` (the int8 file when precision is int8); provider "auto" is onnxruntime's own
    order (TensorRT, CUDA, CPU), without a measurement (that is solver_node.autoselect)."""
    if provider != "auto" and provider not in PROVIDERS:
        raise ModelError(f"unknown execution provider {provider!r}; choose auto, {', '.join(PROVIDERS)}")
    if provider == "openvino":
        return ov.OpenVinoBackend(path, precision, options)
    if provider != "auto" and precision not in precisions_for(provider):
        raise ModelError(
            f"{path}: onnxruntime's {provider} provider runs {', '.join(precisions_for(provider))}, not {precision}"
        )
    return OrtBackend(path, precision, options, provider=provider, tuning=tuning)
