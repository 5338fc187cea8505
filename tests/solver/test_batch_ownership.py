"""Batch caches are owned: a damaged cache is never "already solved", a second writer into the folder is refused
(two real processes), another model's cache (the same actor's other seed) is refused unless --overwrite, and a
resume of the same model continues to the result an uninterrupted run gives. An int8 model calibrated from
another network is refused even though topology and sizes agree."""

import json
import os
import signal
import subprocess
import sys
import time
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
FRAMES = 3000  # long enough that the run is still solving when the test kills it after its first checkpoint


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
        # one backend for every run compared bit for bit, whatever a measured (cached) auto choice would pick
        "--provider",
        "cpu",
        "--precision",
        "fp32",
        *extra,
    ]


def run(command, timeout=300):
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


def lock_owner_pid(out: Path) -> int | None:
    try:
        return json.loads((out / LOCK_NAME).read_text())["pid"]
    except (FileNotFoundError, ValueError, KeyError):
        return None


def test_second_writer_refused_other_model_refused_then_resume_equals_uninterrupted(
    tiny_model, model, other_seed_model, tmp_path
):
    video = write_video(tmp_path / "long.mp4", face_like_frames(FRAMES, model.card.source_size, seed=4))
    out = tmp_path / "out"
    first = subprocess.Popen(
        batch_command(tiny_model[0], video, out),
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_until(lambda: lock_owner_pid(out) == first.pid or first.poll() is not None, 60, "the first run's lock")
        first.send_signal(signal.SIGSTOP)  # paused, it still holds the folder's lock
        second = run(batch_command(tiny_model[0], video, out))
        assert second.returncode == ExitCode.CONFLICT, second.stderr[-800:]
        assert f"another run is writing here: pid {first.pid} on host" in second.stderr, second.stderr[-800:]
        assert "Traceback" not in second.stderr, second.stderr[-2000:]
        # Let it run in short slices (the tiny network solves thousands of frames a second) until its first
        # checkpoint is on disk, then kill it while it is stopped: it cannot race to the end meanwhile.
        deadline = time.monotonic() + 120
        while checkpointed_frames(out, "long") == 0 and time.monotonic() < deadline:
            first.send_signal(signal.SIGCONT)
            time.sleep(0.02)
            first.send_signal(signal.SIGSTOP)
        assert checkpointed_frames(out, "long") > 0, "no checkpoint within 120 s"
        first.kill()  # like a power cut: no goodbye, the lock file stays
        assert first.wait(10) == -signal.SIGKILL, "the first run finished before it could be killed"
    finally:
        first.kill()
        first.wait(10)
    stopped_at = checkpointed_frames(out, "long")
    assert 0 < stopped_at < FRAMES and (out / LOCK_NAME).exists()

    other = run(batch_command(other_seed_model, video, out))
    assert other.returncode == ExitCode.CONFLICT, other.stderr[-800:]
    assert sha256_file(tiny_model[0])[:12] in other.stderr and sha256_file(other_seed_model)[:12] in other.stderr
    assert "--overwrite" in other.stderr and "Traceback" not in other.stderr, other.stderr[-2000:]
    assert f"taking over the lock left by pid {first.pid}" in other.stderr  # the killed run's lock, said so

    resumed = run(batch_command(tiny_model[0], video, out))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resuming after frame {stopped_at} of {FRAMES}" in resumed.stderr, resumed.stderr[-2000:]
    uninterrupted = run(batch_command(tiny_model[0], video, tmp_path / "reference"))  # the same command, never killed
    assert uninterrupted.returncode == 0, uninterrupted.stderr[-2000:]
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
