"""Shared fixtures. Tests stay fast: small presets of the real code paths."""

import os

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(autouse=True, scope="session")
def _private_cache_dir(tmp_path_factory):
    """The solver's provider-choice cache (solver_node.autoselect) goes to a temporary folder, never ~/.cache,
    for this process and every node it starts."""
    os.environ["FACECAP_CACHE_DIR"] = str(tmp_path_factory.mktemp("facecap-cache"))
    yield


@pytest.fixture(scope="session")
def ray_cluster():
    """A real local Ray cluster (a head and a second node process on loopback) shared by the farm tests."""
    from tests.solver.ray_cluster import LocalCluster

    local = LocalCluster()
    try:
        yield local
    finally:
        local.shutdown()
