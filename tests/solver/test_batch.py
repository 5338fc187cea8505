"""Batch mode on real footage files: exactness against online mode, resume after a kill, atomic outputs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq

from common.ownership import LEDGER_NAME
from formats.media import open_frames
from formats.mesh import read_obj_sequence
from formats.pointcache import read_npy, read_pc2, read_pc2_header
from formats.preprocess import preprocess
from formats.usd import read_usd
from protocol import encode
from solver_node.batch import BatchError, solve_inputs
from solver_node.model import SolverModel
from solver_node.online import OnlineConfig, OnlineSolver
from tests.solver.helpers import bound_socket, face_like_frames, make_frame, receive, subscriber

REPO = Path(__file__).resolve().parents[2]


def write_png_sequence(directory: Path, frames: np.ndarray) -> Path:
    directory.mkdir(parents=True)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(directory / f"{i:06d}.png"), frame)
    return directory


def write_video(path: Path, frames: np.ndarray, fps: float = 30.0) -> Path:
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture(scope="module")
def model(tiny_model):
    return SolverModel(tiny_model[0], provider="cpu")


def reference_images(path: Path, model) -> np.ndarray:
    with open_frames(path) as source:
        return np.stack([preprocess(f, model.card.crop, model.input_hw) for f in source])


def online_lossless(model, images: np.ndarray) -> np.ndarray:
    """The same frames through the online node (lossless PUSH/PULL), as the published f32 vertices."""
    context = zmq.Context()
    try:
        push, endpoint = bound_socket(context, zmq.PUSH)
        node = OnlineSolver(
            model,
            OnlineConfig(
                frames=endpoint,
                publish="tcp://127.0.0.1:*",
                control="tcp://127.0.0.1:*",
                frames_pattern="pull",
                lossless=True,
                heartbeat_s=0.05,
            ),
            context,
        ).start()
        try:
            sub = subscriber(context, node.endpoints["publish"], ["verts/f32", "heartbeat"])
            while receive(sub, 2).__class__.__name__ != "Heartbeat":
                pass
            for seq, image in enumerate(images):
                push.send(encode(make_frame(seq, image)))
            out = {}
            deadline = time.monotonic() + 10
            while len(out) < len(images) and time.monotonic() < deadline:
                message = receive(sub, 0.5)
                if message is not None and message.__class__.__name__ == "VertexFrame":
                    out[message.source_seq] = np.array(message.data)
            assert sorted(out) == list(range(len(images)))
            return np.stack([out[i] for i in range(len(images))])
        finally:
            node.stop()
    finally:
        context.destroy(linger=0)


def test_batch_equals_online_for_video_and_image_sequence(model, tmp_path):
    frames = face_like_frames(37, model.card.source_size)
    video = write_video(tmp_path / "shot_a.mp4", frames)
    sequence = write_png_sequence(tmp_path / "shot_b", frames[:23])
    results = solve_inputs(
        model, [video, sequence], tmp_path / "out", batch_size=8, formats=["pc2", "npy", "obj"], progress=False
    )
    assert [r.frames for r in results] == [37, 23]
    for path, result in ((video, results[0]), (sequence, results[1])):
        name = result.outputs[0].stem
        pc2 = read_pc2(tmp_path / "out" / f"{name}.pc2")
        npy = read_npy(tmp_path / "out" / f"{name}.npy")
        objs = read_obj_sequence(tmp_path / "out" / f"{name}_obj")
        images = reference_images(path, model)
        assert len(pc2) == len(npy) == len(objs) == len(images) == result.frames
        np.testing.assert_array_equal(np.asarray(pc2), np.asarray(npy))
        np.testing.assert_allclose(objs, pc2, atol=1e-4)  # OBJ text keeps 6 decimals
        np.testing.assert_allclose(pc2, online_lossless(model, images), atol=1e-5)
    assert not list((tmp_path / "out").glob("*.partial"))
    # a second run finds the work done and leaves it alone
    again = solve_inputs(model, [video], tmp_path / "out", batch_size=8, progress=False)
    assert again[0].skipped


def test_bad_inputs_name_the_file(model, tmp_path):
    bad_video = tmp_path / "broken.mp4"
    bad_video.write_bytes(b"\x00\x00\x00\x18ftypmp42 this is not a video")
    with pytest.raises(BatchError, match="broken.mp4"):
        solve_inputs(model, [bad_video], tmp_path / "out", batch_size=4, progress=False)
    wrong_size = write_png_sequence(tmp_path / "small", face_like_frames(3, (100, 80)))
    with pytest.raises(BatchError, match=r"small.*100x80.*--crop"):
        solve_inputs(model, [wrong_size], tmp_path / "out", batch_size=4, progress=False)
    with pytest.raises(BatchError, match="does not fit"):
        solve_inputs(model, [wrong_size], tmp_path / "out", batch_size=4, progress=False, crop=(50, 0, 80, 60))
    # with an explicit crop that fits, other footage works
    result = solve_inputs(model, [wrong_size], tmp_path / "out", batch_size=4, progress=False, crop=(10, 10, 80, 60))
    assert result[0].frames == 3 and read_pc2_header(tmp_path / "out" / "small.pc2")["sample_count"] == 3


def checkpointed_frames(out: Path, name: str) -> int:
    """Frames the batch's ledger says are safely on disk (0 before its first checkpoint)."""
    try:
        entry = json.loads((out / LEDGER_NAME).read_text())["outputs"][name]
    except (FileNotFoundError, KeyError):
        return 0
    return entry["frames"] if entry["state"] == "partial" else 0


def test_batch_resumes_after_kill(tiny_model, model, tmp_path):
    frames = face_like_frames(900, model.card.source_size, seed=3)
    video = write_video(tmp_path / "long.mp4", frames)
    out = tmp_path / "out"
    command = [
        sys.executable,
        "-m",
        "solver_node.cli",
        "batch",
        "--model",
        str(tiny_model[0]),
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
        # the reference below is onnxruntime fp32, compared bit for bit
        "--provider",
        "cpu",
        "--precision",
        "fp32",
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    partial = out / "long.pc2.partial"
    deadline = time.monotonic() + 60
    killed_at = 0
    while time.monotonic() < deadline and process.poll() is None:
        if checkpointed_frames(out, "long") >= 40:  # a resume starts from the last checkpoint
            process.send_signal(signal.SIGKILL)
            killed_at = checkpointed_frames(out, "long")
            break
        time.sleep(0.005)
    process.wait(10)
    assert killed_at, f"the batch finished before it could be killed: {process.stderr.read().decode()[-500:]}"
    assert killed_at < 900 and partial.exists()
    assert not (out / "long.pc2").exists() and not (out / "long.npy").exists()
    completed = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert "long.mp4: 900 frames" in completed.stdout
    assert f"resuming after frame {killed_at} of 900" in completed.stderr, completed.stderr[-1000:]
    pc2 = read_pc2(out / "long.pc2")
    assert len(pc2) == 900 and not partial.exists()
    reference = solve_inputs(model, [video], tmp_path / "reference", batch_size=4, formats=["pc2"], progress=False)
    assert reference[0].frames == 900
    np.testing.assert_array_equal(np.asarray(pc2), np.asarray(read_pc2(tmp_path / "reference" / "long.pc2")))
    np.testing.assert_array_equal(np.asarray(read_npy(out / "long.npy")), np.asarray(pc2))


def test_batch_solves_a_recorded_take(model, tmp_path):
    """A capture take holds preprocessed frames (and raw ones): solved through TakeReader, in order."""
    from formats.take import TakeWriter

    source = face_like_frames(30, model.card.source_size, seed=5)
    images = np.stack([preprocess(f, model.card.crop, model.input_hw) for f in source])
    take_dir = tmp_path / "takes" / "T001"
    writer = TakeWriter(
        take_dir,
        crop=model.card.crop,
        source_size=model.card.source_size,
        fps=30.0,
        image_hw=model.input_hw,
        raw_shape=source.shape[1:],
        frames_per_segment=8,
    )
    for seq, (image, raw) in enumerate(zip(images, source, strict=True)):
        writer.write(make_frame(seq, image), raw=raw)
    writer.close()
    result = solve_inputs(model, [take_dir], tmp_path / "out", batch_size=4, formats=["npy", "usd"], progress=False)
    assert result[0].frames == 30
    assert not (tmp_path / "out" / "T001.pc2").exists()  # pc2 not asked for: only the journal, then removed
    npy = read_npy(tmp_path / "out" / "T001.npy")
    np.testing.assert_allclose(npy, model.solve(images)[0], atol=1e-5)
    usd_points, usd_fps = read_usd(tmp_path / "out" / "T001.usdc")  # at the take's rate, equal to the .npy
    assert usd_fps == 30.0
    np.testing.assert_array_equal(usd_points, npy)
    assert solve_inputs(model, [take_dir], tmp_path / "out", formats=["npy", "usd"], progress=False)[0].skipped


def test_usd_output_too_large_for_memory_is_refused_before_solving(model, tmp_path, monkeypatch):
    import formats.usd as usd

    video = write_video(tmp_path / "long.mp4", face_like_frames(12, model.card.source_size))
    monkeypatch.setattr(usd, "MAX_IN_MEMORY_BYTES", 11 * model.card.vertex_count * 12)
    with pytest.raises(BatchError, match=r"long.mp4: a USD cache of 12 frames .* use pc2 or npy"):
        solve_inputs(model, [video], tmp_path / "out", batch_size=4, formats=["pc2", "usd"], progress=False)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
