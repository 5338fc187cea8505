"""Fixtures for the launcher and demo tests: a tiny synthetic actor and a real model.onnx for it."""

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def tiny_actor(tmp_path_factory) -> Path:
    from trainer.synth.actor import synthesize_actor

    out = tmp_path_factory.mktemp("facecap") / "actor"
    synthesize_actor(out, minutes=0.05, seed=1, source_size=(300, 400), progress=False)
    return out
