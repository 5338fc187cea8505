"""Disks that refuse writes, for tests of what every command does then: full, and read-only.

Both are small tmpfs mounts (the test machine runs as root, where file permissions refuse nothing); a
test that cannot mount one is skipped with the reason.
"""

from __future__ import annotations

import contextlib
import subprocess
from pathlib import Path

import pytest


@contextlib.contextmanager
def mounted(where: Path, options: str):
    where.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True
    )
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)


@contextlib.contextmanager
def full_disk(tmp_path: Path):
    """A folder on a file system with no space left."""
    with mounted(tmp_path / "full", "size=64k") as where:
        with open(where / "filler", "wb") as fh, contextlib.suppress(OSError):
            fh.write(b"\0" * (128 * 1024))
        yield where


@contextlib.contextmanager
def small_disk(tmp_path: Path, size_kib: int):
    """A folder on a file system of `size_kib` KiB: small files fit, the bulk of an output does not."""
    with mounted(tmp_path / "small", f"size={size_kib}k") as where:
        yield where


@contextlib.contextmanager
def read_only_disk(tmp_path: Path):
    with mounted(tmp_path / "read-only", "ro,size=64k") as where:
        yield where
