"""Batch caches are owned: a damaged cache is never "already solved", a second writer into the folder is refused
(two real processes), another model's cache (the same actor's other seed) is refused unless --overwrite, and a
resume of the same model continues to the result an uninterrupted run gives. An int8 model calibrated from
another network is refused even though topology and sizes agree."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.errors import ExitCode, OutputConflict
from common.ownership import LOCK_NAME, sha256_file
from formats.pointcache import read_npy, read_pc2
from solver_node.batch import solve_inputs
from solver_node.model import ModelError, SolverModel
from tests.solver.conftest import INPUT_HW, grid_mesh
from tests.solver.helpers import face_like_frames, random_images
from tests.solver.test_batch import checkpointed_frames, write_video
from tests.waiting import wait_until

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def other_seed_model(tmp_path_factory):
    """The same actor's network trained from another seed: same topology, sizes and actor, other weights."""
    from trainer.training.export import make_test_model

    path = tmp_path_factory.mktemp("model_b") / "model.onnx"
    make_test_model(path, grid_mesh(), input_hw=INPUT_HW, seed=1)
    return path


@pytest.fixture(scope="module")
def model(tiny_model):
    return SolverModel(tiny_model[0], provider="cpu")


def batch_command(model_path, video, out, *extra):
    return [
        sys.executable,
        "-m",
        "solver_node.cli",
        "batch",
        "--model",
        str(model_path),
        str(video),
        "--out",
        str(out),
        "--batch",
        "4",
        "--formats",
        "pc2,npy",
        "--no-progress",
        "--threads",
        "1",
        *extra,
    ]


def run(command, timeout=180):
    return subprocess.run(
        command, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=timeout
    )


def test_a_damaged_cache_is_solved_again_not_skipped(model, tmp_path, caplog):
    video = write_video(tmp_path / "shot.mp4", face_like_frames(20, model.card.source_size))
    out = tmp_path / "out"
    solve_inputs(model, [video], out, batch_size=4, progress=False)
    whole = np.array(read_pc2(out / "shot.pc2"))
    with open(out / "shot.pc2", "r+b") as fh:  # the header still says 20 frames
        fh.truncate(32 + 5 * model.card.vertex_count * 12)
    again = solve_inputs(model, [video], out, batch_size=4, progress=False)
    assert not again[0].skipped
    assert "shot.pc2" in caplog.text and "cannot be trusted" in caplog.text
    np.testing.assert_array_equal(read_pc2(out / "shot.pc2"), whole)
    # one flipped value, same size and header: the checksum finds it
    data = np.array(read_npy(out / "shot.npy"))
    data[7, 3, 1] += 1.0
    np.save(out / "shot.npy", data)
    assert not solve_inputs(model, [video], out, batch_size=4, progress=False)[0].skipped
    np.testing.assert_array_equal(read_npy(out / "shot.npy"), whole)
    assert solve_inputs(model, [video], out, batch_size=4, progress=False)[0].skipped


def test_another_models_finished_cache_is_refused_unless_overwrite(model, other_seed_model, tmp_path):
    video = write_video(tmp_path / "shot.mp4", face_like_frames(12, model.card.source_size))
    out = tmp_path / "out"
    solve_inputs(model, [video], out, batch_size=4, progress=False)
    first = np.array(read_pc2(out / "shot.pc2"))
    other = SolverModel(other_seed_model, provider="cpu")
    with pytest.raises(OutputConflict) as error:
        solve_inputs(other, [video], out, batch_size=4, progress=False)
    message = str(error.value)
    assert sha256_file(model.path)[:12] in message and sha256_file(other_seed_model)[:12] in message
    assert "--overwrite" in message
    np.testing.assert_array_equal(read_pc2(out / "shot.pc2"), first)  # untouched
    solve_inputs(other, [video], out, batch_size=4, progress=False, overwrite=True)
    replaced = np.array(read_pc2(out / "shot.pc2"))
    solve_inputs(other, [video], tmp_path / "reference_b", batch_size=4, progress=False)
    np.testing.assert_array_equal(replaced, read_pc2(tmp_path / "reference_b" / "shot.pc2"))
    assert np.abs(replaced - first).max() > 1e-3
    with pytest.raises(OutputConflict):  # and now the first model is the stranger
        solve_inputs(model, [video], out, batch_size=4, progress=False)


def test_second_writer_refused_other_model_refused_then_resume_equals_uninterrupted(
    tiny_model, model, other_seed_model, tmp_path
):
    video = write_video(tmp_path / "long.mp4", face_like_frames(1500, model.card.source_size, seed=4))
    out = tmp_path / "out"
    first = subprocess.Popen(
        batch_command(tiny_model[0], video, out),
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_until(lambda: checkpointed_frames(out, "long") > 0 or first.poll() is not None, 60, "the first checkpoint")
        first.send_signal(signal.SIGSTOP)  # paused, it still holds the folder's lock
        assert first.poll() is None, first.stderr.read().decode()[-800:]
        second = run(batch_command(tiny_model[0], video, out))
        assert second.returncode == ExitCode.CONFLICT, second.stderr[-800:]
        assert f"another run is writing here: pid {first.pid} on host" in second.stderr
        assert "Traceback" not in second.stderr
    finally:
        first.kill()
        first.wait(10)
    stopped_at = checkpointed_frames(out, "long")
    assert 0 < stopped_at < 1500 and (out / LOCK_NAME).exists()  # a dead owner's lock file stays behind

    other = run(batch_command(other_seed_model, video, out))
    assert other.returncode == ExitCode.CONFLICT, other.stderr[-800:]
    assert sha256_file(tiny_model[0])[:12] in other.stderr and sha256_file(other_seed_model)[:12] in other.stderr
    assert "--overwrite" in other.stderr and "Traceback" not in other.stderr
    assert f"taking over the lock left by pid {first.pid}" in other.stderr  # the killed run's lock, said so

    resumed = run(batch_command(tiny_model[0], video, out))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resuming after frame {stopped_at} of 1500" in resumed.stderr
    reference = solve_inputs(model, [video], tmp_path / "reference", batch_size=4, formats=["pc2"], progress=False)
    assert reference[0].frames == 1500
    np.testing.assert_array_equal(read_pc2(out / "long.pc2"), read_pc2(tmp_path / "reference" / "long.pc2"))
    assert not (out / LOCK_NAME).exists()


def test_int8_of_another_network_is_refused(tiny_model, other_seed_model, tmp_path):
    from trainer.training.quantize import quantize_model

    images = random_images(8, INPUT_HW)
    other_int8 = quantize_model(other_seed_model, tmp_path / "other_int8.onnx", images)
    with pytest.raises(ModelError) as error:
        SolverModel(tiny_model[0], provider="cpu", int8_path=other_int8)
    assert "calibrated from a float model with sha256" in str(error.value)
    assert sha256_file(other_seed_model)[:12] in str(error.value) and "trainer calibrate" in str(error.value)
    SolverModel(other_seed_model, provider="cpu", int8_path=other_int8)  # beside its own float model it runs
