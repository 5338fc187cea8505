"""Fixtures for the rig tests: a tiny synthetic actor (which ships its rig and true weights) and a real
model.onnx carrying that rig in its card, made by the trainer's make_test_model."""

from pathlib import Path

import pytest

INPUT_HW = (60, 80)
TINY_ACTOR = {"minutes": 0.03, "source_size": (120, 160)}


@pytest.fixture(scope="session")
def rig_actor_dir(tmp_path_factory) -> Path:
    from trainer.synth.actor import synthesize_actor

    out = tmp_path_factory.mktemp("rig") / "actor"
    synthesize_actor(out, seed=2, progress=False, **TINY_ACTOR)
    return out


@pytest.fixture(scope="session")
def rig_actor(rig_actor_dir):
    from trainer.actordir import load_actor

    return load_actor(rig_actor_dir)


@pytest.fixture(scope="session")
def rig_model(rig_actor, tmp_path_factory) -> Path:
    from trainer.training.export import make_test_model

    path = tmp_path_factory.mktemp("rigmodel") / "model.onnx"
    make_test_model(
        path,
        rig_actor.template,
        input_hw=INPUT_HW,
        seed=0,
        actor="rig",
        source_size=rig_actor.source_size,
        crop=rig_actor.crop.as_tuple(),
        rig=rig_actor.rig,
    )
    return path
