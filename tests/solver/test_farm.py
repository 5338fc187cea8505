"""`solver-node farm` on a real local Ray cluster (a head and a second node process on loopback): the same bytes
as `solver-node batch`, a worker killed mid-job, the driver killed and rerun, inputs that cannot be read."""

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from formats.preprocess import preprocess
from formats.take import TakeWriter
from solver_node.batch import solve_inputs
from solver_node.farm.chunks import Chunk, chunk_dir
from solver_node.farm.driver import farm_inputs
from solver_node.farm.worker import ChunkSolver, FarmError, WorkerSpec
from solver_node.model import SessionTuning, SolverModel
from tests.solver.helpers import face_like_frames, make_frame
from tests.solver.test_batch import write_png_sequence, write_video
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # a Ray cluster for the session: still part of `make test`
REPO = Path(__file__).resolve().parents[2]
BATCH = 4
FORMATS = ["pc2", "npy", "obj", "usd"]


@pytest.fixture(scope="module")
def cluster(ray_cluster):
    return ray_cluster


@pytest.fixture(scope="module")
def batch_model(tiny_model):
    # One intra-op thread, as each farm worker of one reserved CPU runs: onnxruntime's CPU kernels split a batch
    # of one image differently across two threads, which changes the last bits of that frame's vertices.
    return SolverModel(tiny_model[0], provider="cpu", tuning=SessionTuning(intra_op_threads=1))


def write_take(take_dir: Path, card, count: int, seed: int) -> Path:
    source = face_like_frames(count, card.source_size, seed=seed)
    writer = TakeWriter(
        take_dir,
        crop=card.crop,
        source_size=card.source_size,
        fps=30.0,
        image_hw=card.input_hw,
        raw_shape=source.shape[1:],
        frames_per_segment=8,
    )
    for seq, raw in enumerate(source):
        writer.write(make_frame(seq, preprocess(raw, card.crop, card.input_hw)), raw=raw)
    writer.close()
    return take_dir


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every output file's bytes; the ownership ledger is left out (it records when and by which process)."""
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith(".facecap")]
    assert (root / ".facecap-output.json").is_file()
    return {str(p.relative_to(root)): p.read_bytes() for p in files}


def assert_same_bytes(farm_dir: Path, batch_dir: Path):
    farm, batch = tree_bytes(farm_dir), tree_bytes(batch_dir)
    assert sorted(farm) == sorted(batch)
    different = [name for name in batch if farm[name] != batch[name]]
    assert not different, f"farm output differs from batch in {different[:5]}"


def farm_command(model: Path, inputs: list[Path], out: Path, address: str, chunk_frames: int) -> list[str]:
    command = [sys.executable, "-m", "solver_node.cli", "farm", "--model", str(model), *map(str, inputs)]
    command += ["--out", str(out), "--address", address, "--chunk-frames", str(chunk_frames)]
    return command + ["--batch", str(BATCH), "--provider", "cpu", "--formats", "pc2,npy", "--no-progress"]


class Driver:
    """A `solver-node farm` process whose output is collected while it runs."""

    def __init__(self, command: list[str], env: dict):
        self.process = subprocess.Popen(
            command, cwd=REPO, env={**env, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line.decode(errors="replace").rstrip())

    def wait(self, timeout_s: float) -> int:
        code = self.process.wait(timeout_s)
        self._reader.join(10)
        return code

    @property
    def text(self) -> str:
        return "\n".join(self.lines)


def chunk_files(out: Path, name: str) -> list[str]:
    return sorted(p.name for p in chunk_dir(out, name).glob("*.npy"))


def test_farm_writes_the_bytes_batch_writes_for_a_take_and_a_video(cluster, tiny_model, batch_model, tmp_path):
    model_path, card = tiny_model
    video = write_video(tmp_path / "shot.mp4", face_like_frames(70, card.source_size, seed=1))
    take = write_take(tmp_path / "takes" / "T001", card, 30, seed=2)
    sequence = write_png_sequence(tmp_path / "stills", face_like_frames(9, card.source_size, seed=4))
    inputs = [video, take, sequence]
    solve_inputs(batch_model, inputs, tmp_path / "batch", batch_size=BATCH, formats=FORMATS, progress=False)
    # chunks of 10 frames round up to 12 (whole batches): the video is read from 6 seek points
    report = farm_inputs(
        model_path,
        inputs,
        tmp_path / "farm",
        address=cluster.address,
        chunk_frames=10,
        batch_size=BATCH,
        formats=FORMATS,
        provider="cpu",
        progress=False,
    )
    print(report.summary())
    assert report.chunk_frames == 12 and report.chunks == 6 + 3 + 1
    assert report.frames_in == report.frames_out == 70 + 30 + 9
    assert len({w["pid"] for w in report.workers}) == 2
    assert {s["where"] for s in report.chunk_stats} == {w["where"] for w in report.workers}  # both worked
    assert_same_bytes(tmp_path / "farm", tmp_path / "batch")
    # run again: every output is complete, nothing is solved or started
    again = farm_inputs(model_path, inputs, tmp_path / "farm", address=cluster.address, formats=FORMATS)
    assert [r.skipped for r in again.results] == [True] * 3 and not again.workers


def test_a_worker_killed_mid_job_is_replaced_and_the_output_is_complete(cluster, tiny_model, batch_model, tmp_path):
    model_path, card = tiny_model
    video = write_video(tmp_path / "long.mp4", face_like_frames(480, card.source_size, seed=6))
    out = tmp_path / "farm"
    driver = Driver(farm_command(model_path, [video], out, cluster.address, 16), cluster.env())
    try:
        wait_until(lambda: len(chunk_files(out, "long")) >= 2 or driver.process.poll() is not None, 120, "2 chunks")
        assert driver.process.poll() is None, driver.text[-3000:]
        busy = wait_until(lambda: cluster.processes("ray::ChunkSolver.solve"), 30, "a worker inside a chunk")
        victim = next(iter(busy))
        os.kill(victim, signal.SIGKILL)
        assert driver.wait(180) == 0, driver.text[-3000:]
    finally:
        if driver.process.poll() is None:
            driver.process.kill()
    summary = next(line for line in driver.lines if line.startswith("farm:"))
    print(f"killed worker pid {victim} ({busy[victim]}); {summary}")
    assert "480 frames in, 480 frames out" in summary
    retried = int(summary.split(" retried")[0].rsplit(", ", 1)[1])
    assert retried >= 1, driver.text[-3000:]
    solve_inputs(batch_model, [video], tmp_path / "batch", batch_size=BATCH, progress=False)
    assert_same_bytes(out, tmp_path / "batch")


def test_a_killed_driver_is_rerun_and_solves_only_the_missing_chunks(cluster, tiny_model, batch_model, tmp_path):
    model_path, card = tiny_model
    video = write_video(tmp_path / "night.mp4", face_like_frames(400, card.source_size, seed=7))
    out = tmp_path / "farm"
    command = farm_command(model_path, [video], out, cluster.address, 16)
    first = Driver(command, cluster.env())
    try:
        wait_until(lambda: len(chunk_files(out, "night")) >= 3 or first.process.poll() is not None, 120, "3 chunks")
        assert first.process.poll() is None, first.text[-3000:]
        first.process.send_signal(signal.SIGKILL)
        first.wait(30)
    finally:
        if first.process.poll() is None:
            first.process.kill()
    # the killed job's actors go with it; once they are gone the chunk folder no longer changes
    wait_until(lambda: not cluster.processes("ray::ChunkSolver"), 60, "the killed job's workers to exit")
    finished = chunk_files(out, "night")
    assert 3 <= len(finished) < 25 and not (out / "night.pc2").exists() and not (out / "night.npy").exists()
    second = Driver(command, cluster.env())
    assert second.wait(180) == 0, second.text[-3000:]
    summary = next(line for line in second.lines if line.startswith("farm:"))
    print(f"driver killed after {len(finished)} of 25 chunks; rerun: {summary}")
    assert f"25 chunks of 16 frames ({len(finished)} already done, 0 retried)" in summary
    assert "400 frames in, 400 frames out" in summary
    solve_inputs(batch_model, [video], tmp_path / "batch", batch_size=BATCH, progress=False)
    assert_same_bytes(out, tmp_path / "batch")


def test_an_unreadable_frame_stops_the_job_naming_it_and_writes_no_output(cluster, tiny_model, tmp_path):
    model_path, card = tiny_model
    sequence = write_png_sequence(tmp_path / "damaged", face_like_frames(40, card.source_size, seed=8))
    (sequence / "000027.png").write_bytes(b"\x89PNG\r\n\x1a\n this file was cut short")
    out = tmp_path / "farm"
    with pytest.raises(FarmError, match=r"damaged, frames 24\.\.35: .*000027\.png, frame 27: unreadable"):
        farm_inputs(
            model_path, [sequence], out, address=cluster.address, chunk_frames=12, batch_size=BATCH, progress=False
        )
    # no cache and no partial one: only the chunk folder, holding the plan and the chunks that finished whole
    assert [p.name for p in out.iterdir()] == ["damaged.chunks"]
    kept = sorted(p.name for p in (out / "damaged.chunks").iterdir())
    assert kept[-1] == "plan.json" and "000000024-000000036.npy" not in kept
    assert set(kept[:-1]) <= {"000000000-000000012.npy", "000000012-000000024.npy", "000000036-000000040.npy"}


def test_a_worker_that_cannot_see_a_path_names_itself_and_the_path(cluster, tiny_model, tmp_path):
    import ray

    ray.init(address=cluster.address, logging_level="WARNING")
    try:
        actor = (
            ray.remote(ChunkSolver)
            .options(num_cpus=1)
            .remote(WorkerSpec(str(tiny_model[0]), None, "cpu", 1, False, None), 1)
        )
        missing = Chunk("/mnt/footage-not-mounted/shot.mp4", "shot", 0, 8)
        with pytest.raises(FarmError, match=r"worker \S+ pid \d+: cannot see the input /mnt/footage-not-mounted/shot"):
            ray.get(actor.solve.remote(missing, str(tmp_path / "x.npy"), BATCH), timeout=60)
        with pytest.raises(Exception, match=r"worker \S+ pid \d+: cannot see the model /mnt/models/none.onnx"):
            bad = (
                ray.remote(ChunkSolver)
                .options(num_cpus=1)
                .remote(WorkerSpec("/mnt/models/none.onnx", None, "cpu", 1, False, None), 1)
            )
            ray.get(bad.info.remote(), timeout=60)
    finally:
        ray.shutdown()
