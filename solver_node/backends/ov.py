"""OpenVINO on the CPU: model.onnx in fp32 or bf16, the QDQ int8 file as it is (OpenVINO runs its Q/DQ pairs as
int8 kernels, VNNI/AMX where the CPU has them).

bf16 runs only the network up to the 160 coefficients in reduced precision: the output layer (the PCA basis
and the mean face, cm-scale values) is applied on the host in float32. In bf16 the mean face alone rounds
to ~0.2 mm (8 mantissa bits on a 10 cm value), more than the whole 0.1 mm budget; the basis product on the
host costs 2 x 160 x 3V flops a frame, a few percent of the network.
The `openvino` package is optional (`pip install facecap[openvino]`): this module imports it only when a
backend is made, and `available()` says whether it can be.
"""

import importlib.util
from pathlib import Path

import numpy as np

from formats.model_file import read_card
from solver_node.backends.base import (
    INPUT_NAME,
    OUTPUT_COEFFS,
    OUTPUT_VERTICES,
    Backend,
    LoadOptions,
    ModelError,
    TensorInfo,
)
from solver_node.backends.ort import physical_core_count

# OpenVINO element type names -> the onnxruntime-style names SolverModel checks.
ELEMENT_TYPES = {"u8": "tensor(uint8)", "f32": "tensor(float)", "f16": "tensor(float16)", "bf16": "tensor(bfloat16)"}
HINTS = {"fp32": "f32", "bf16": "bf16", "int8": "f32"}  # int8: the Q/DQ layers decide; the rest stays f32


def available() -> bool:
    return importlib.util.find_spec("openvino") is not None


def cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def has_bf16() -> bool:
    """bf16 is fast (and offered) only with native bf16 arithmetic: AVX-512 BF16 (Zen 4, Cooper Lake) or AMX."""
    return bool(cpu_flags() & {"avx512_bf16", "amx_bf16"})


def precisions() -> tuple[str, ...]:
    return ("fp32", "int8") + (("bf16",) if has_bf16() else ())


def version() -> str:
    import openvino as ov  # optional: a machine without it runs onnxruntime only

    return ov.get_version()


def port_name(port) -> str:
    """The ONNX tensor name of a port (OpenVINO also gives it the names of the nodes it fused into it)."""
    names = port.get_names()
    known = names & {INPUT_NAME, OUTPUT_VERTICES, OUTPUT_COEFFS}
    return next(iter(known)) if known else port.get_any_name()


class OpenVinoBackend(Backend):
    name = "openvino"

    def __init__(self, path, precision: str, options: LoadOptions, host_head: bool | None = None):
        """host_head: apply the output layer on the host in float32 (default: for bf16 only)."""
        super().__init__(path, precision, options)
        if precision not in HINTS:
            raise ModelError(f"{self.path}: OpenVINO runs fp32, bf16 or int8, not {precision!r}")
        if precision == "bf16" and not has_bf16():
            raise ModelError(
                f"{self.path}: --precision bf16 needs a CPU with AVX-512 BF16 or AMX; this one has neither"
            )
        if not available():
            raise ModelError("--provider openvino: the openvino package is not installed (pip install openvino)")
        import openvino as ov  # optional: a machine without it runs onnxruntime only

        core = ov.Core()
        try:
            model = core.read_model(str(self.path))
        except Exception as error:  # OpenVINO raises RuntimeError subclasses of its own for bad files
            raise ModelError(f"{self.path}: OpenVINO cannot read the model ({type(error).__name__}: {error})") from None
        self._graph = model
        self.host_head = precision == "bf16" if host_head is None else host_head
        if self.host_head:
            card = read_card(self.path)
            self._basis = np.ascontiguousarray(card.basis, np.float32)  # (K, 3V)
            self._mean = np.ascontiguousarray(card.mean, np.float32)
            self._vertex_count = card.vertex_count
            model = ov.Model([model.output(OUTPUT_COEFFS)], model.get_parameters(), "coeffs-only")
        config = {
            "INFERENCE_PRECISION_HINT": HINTS[precision],
            "INFERENCE_NUM_THREADS": options.threads or physical_core_count(),
            "NUM_STREAMS": 1,
            "PERFORMANCE_HINT": "LATENCY",
            # Pinning threads to cores only helps on a machine with nothing else to run: here the node's socket
            # threads and other processes share the cores, and a pinned worker waits for its one core.
            "ENABLE_CPU_PINNING": False,
        }
        try:
            self.compiled = core.compile_model(model, "CPU", config)
        except Exception as error:
            raise ModelError(
                f"{self.path}: OpenVINO cannot compile the model ({type(error).__name__}: {error})"
            ) from None
        actual = str(self.compiled.get_property("INFERENCE_PRECISION_HINT")).lower()
        if precision == "bf16" and "bf16" not in actual:
            raise ModelError(f"{self.path}: asked OpenVINO for bf16 but it compiled the model in {actual}")
        self._request = self.compiled.create_infer_request()
        names = [port_name(port) for port in self.compiled.outputs]
        self._coeffs_index = names.index(OUTPUT_COEFFS)
        self._vertices_index = None if self.host_head else names.index(OUTPUT_VERTICES)
        self._devices = ",".join(self.compiled.get_property("EXECUTION_DEVICES"))

    @property
    def provider(self) -> str:
        return f"OpenVINO-{self._devices}"

    def run(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._request.infer({0: batch}, share_inputs=True)
        if self.host_head:
            coeffs = self._request.get_output_tensor(0).data.copy()
            vertices = coeffs @ self._basis
            vertices += self._mean
            return vertices.reshape(len(batch), self._vertex_count, 3), coeffs
        # The request reuses its output buffers on the next run: the caller gets its own copies.
        vertices = self._request.get_output_tensor(self._vertices_index).data.copy()
        coeffs = self._request.get_output_tensor(self._coeffs_index).data.copy()
        return vertices, coeffs

    def signature(self):
        def infos(ports):
            out = []
            for port in ports:
                dims = [d.get_length() if d.is_static else None for d in port.get_partial_shape()]
                kind = ELEMENT_TYPES.get(port.get_element_type().get_type_name(), str(port.get_element_type()))
                out.append(TensorInfo(port_name(port), kind, dims))
            return out

        return infos(self._graph.inputs), infos(self._graph.outputs)
