#!/usr/bin/env bash
# The GPU check (issue 15) for a machine with an NVIDIA GPU: onnxruntime TensorRT / CUDA and torch CUDA frames/s
# for the paper network against the paper's 287 / 870 frames/s, and `trainer fit --preset paper` seconds per
# epoch with bf16 autocast (python -m bench gpu). Never run by CI; about 6 minutes on one H100.
#
#   scripts/gpu-check.sh --fetch   on a machine with PyPI: wheels the GPU machine lacks, into .whl/
#                                  (GPU_ORT=1 adds onnxruntime-gpu, several hundred MB)
#   scripts/gpu-check.sh           on the GPU machine: .venv-gpu on top of the machine's own CUDA torch, the
#                                  wheels from .whl/ and this checkout (no downloads), then the check
set -euo pipefail
cd "$(dirname "$0")/.."

# What bench gpu imports that a CUDA image with torch, numpy, OpenCV, msgpack, click and tqdm lacks.
WHEELS=("pyzmq==27.1.0" "av==16.0.1" "moderngl==5.12.0" "glcontext==3.0.0")
GPU_PYTHON_VERSION=${GPU_PYTHON_VERSION:-3.12}

if [[ ${1:-} == --fetch ]]; then
    wanted=("${WHEELS[@]}")
    [[ ${GPU_ORT:-0} == 1 ]] && wanted+=("onnxruntime-gpu")
    mkdir -p .whl
    for wheel in "${wanted[@]}"; do
        python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$GPU_PYTHON_VERSION" \
            --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
            --platform manylinux2014_x86_64 -d .whl "$wheel"
    done
    du -sh .whl
    exit 0
fi

command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
started=$(date +%s)
# System site packages: the machine's CUDA build of torch (and onnxruntime, if it has a GPU build) stay in use;
# nothing of this venv reaches the project's .venv.
[[ -x .venv-gpu/bin/python ]] || python3 -m venv --system-site-packages .venv-gpu
if compgen -G ".whl/*.whl" >/dev/null; then
    .venv-gpu/bin/python -m pip install -q --no-index --no-deps --no-cache-dir .whl/*.whl
fi
.venv-gpu/bin/python -m pip install -q --no-index --no-deps --no-build-isolation -e . 2>/dev/null \
    || echo "gpu-check: running from the checkout (PYTHONPATH) instead of an editable install"
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
echo "gpu-check: set-up took $(($(date +%s) - started)) s"
.venv-gpu/bin/python -m bench gpu "$@"
echo "gpu-check: $(($(date +%s) - started)) s in all"
