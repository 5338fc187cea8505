#!/usr/bin/env bash
# One-time, idempotent set-up of a fresh machine: Debian packages (when root), .venv, Python packages.
# Safe to run again: every step checks before it acts. Never pulls a CUDA build of torch on a CPU machine.
set -euo pipefail
cd "$(dirname "$0")/.."

# libltc11: SMPTE LTC decoding and encoding for capture-node --ltc (capture_node/ltc.py, through ctypes).
# xvfb: an X display for the viewer window tests (glfw, pyglet on Mesa GLX) on machines without a screen.
APT_PACKAGES=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libzmq3-dev cppzmq-dev libmsgpack-cxx-dev cmake g++ make
              xvfb libltc11)
missing=()
for pkg in "${APT_PACKAGES[@]}"; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if ((${#missing[@]})); then
    if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
        echo "setup: installing Debian packages: ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
    else
        echo "setup: missing Debian packages; run:" >&2
        echo "  sudo apt-get install -y ${missing[*]}" >&2
        exit 1
    fi
fi

PYTHON=${PYTHON:-python3}

# The Blender extension's tests: bpy (Blender as a module, from PyPI) in an environment of its own, because
# bpy pins numpy < 2 and exactly CPython 3.11. Its pyzmq and msgpack come from the extension's own wheels.
BPY_REQUIREMENTS=("bpy==5.0.1" "pytest>=8" "pytest-timeout>=2.3")
blender_stamp=.venv-blender/.facecap-installed
if [[ ! -f $blender_stamp || $(cat "$blender_stamp") != "${BPY_REQUIREMENTS[*]}" ]]; then
    if [[ $("$PYTHON" -c 'import sys; print(sys.version_info[:2] == (3, 11))') != True ]]; then
        echo "setup: the Blender tests need CPython 3.11 for bpy 5.0.1; set PYTHON=python3.11" >&2
        exit 1
    fi
    [[ -x .venv-blender/bin/python ]] || "$PYTHON" -m venv .venv-blender
    echo "setup: installing ${BPY_REQUIREMENTS[*]} into .venv-blender"
    .venv-blender/bin/python -m pip install -q "${BPY_REQUIREMENTS[@]}"
    echo "${BPY_REQUIREMENTS[*]}" > "$blender_stamp"
fi

[[ -x .venv/bin/python ]] || "$PYTHON" -m venv .venv
stamp=.venv/.facecap-installed
want=$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)
if [[ -f $stamp && $(cat "$stamp") == "$want" ]]; then
    exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch first and exactly pinned: this release is a local CPU wheel on the project's machines, and
# installing it before the project means no later resolver step can reach for a CUDA build.
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[trainer,depthai,usd,openvino,farm,dev]"
echo "$want" > "$stamp"
echo "setup: done ($(.venv/bin/python -c 'import torch, onnxruntime; print("torch", torch.__version__, "| onnxruntime", onnxruntime.__version__)'))"
