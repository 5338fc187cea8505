"""Locate and (re)build the C++ client's targets for the tests: $FACECAP_CPP_BUILD, default build/cpp.

The build is incremental (cmake decides what is stale), so tests never run an outdated binary and a
fresh clone builds on first use. It must never build anything but protocol/cpp.
"""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SOURCE = REPO / "protocol" / "cpp"


def build_dir() -> Path:
    path = Path(os.environ.get("FACECAP_CPP_BUILD", "build/cpp"))
    return path if path.is_absolute() else REPO / path


def build_target(target: str) -> Path:
    """Configure if needed, build `target`, return its path; fails the test with cmake's output."""
    if shutil.which("cmake") is None:
        pytest.fail("cmake not found: install cmake, libzmq3-dev and libmsgpack-cxx-dev (make setup does as root)")
    build = build_dir()
    steps = []
    if not (build / "CMakeCache.txt").exists():
        steps.append(["cmake", "-S", str(SOURCE), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"])
    steps.append(["cmake", "--build", str(build), "--target", target, "-j", "2"])
    for cmd in steps:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            pytest.fail(f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    exe = build / target
    assert exe.is_file(), f"{exe}: not produced by the build"
    return exe
