"""Shared fixtures. Tests stay fast: small presets of the real code paths."""

import os

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="session")
def ray_cluster():
    """A real local Ray cluster (a head and a second node process on loopback) shared by the farm tests."""
    from tests.solver.ray_cluster import LocalCluster

    local = LocalCluster()
    try:
        yield local
    finally:
        local.shutdown()
