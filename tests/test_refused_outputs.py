"""Every output path that a full or read-only disk refuses is one line naming the file, exit 3, no traceback.

Each case writes into a real tmpfs that is full or mounted read-only (tests/disks.py).
"""

from pathlib import Path

import pytest
from click.testing import CliRunner

from facecap.cli import main as facecap_main
from formats.pointcache import write_pc2
from solver_node.cli import main as solver_main
from tests.actordir.tiny import CROP, SOURCE_SIZE, make_tiny_actor, shot_frames, tiny_template
from tests.disks import full_disk, read_only_disk, small_disk
from trainer.cli import main as trainer_main
from trainer.training.export import make_test_model
from viewer.cli import main as viewer_main

INPUT_HW = (48, 64)


@pytest.fixture(scope="module")
def actor_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("actor") / "tiny"
    make_tiny_actor(root)
    return root


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "model.onnx"
    make_test_model(path, tiny_template(), input_hw=INPUT_HW, seed=0, source_size=SOURCE_SIZE, crop=CROP)
    return path


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cache") / "take.pc2"
    write_pc2(path, shot_frames(0, 4)[1])
    return path


def commands(actor_dir, model, cache, tmp_path):
    """(name, click group, argv with OUT for the refused folder), one per output of the issue's list."""
    video = str(actor_dir / "shots" / "rom_01" / "video.mkv")
    fit = [str(actor_dir), "--preset", "tiny", "--epochs", "1"]
    mesh = str(actor_dir / "mesh.obj")
    return {
        "check --json": (trainer_main, ["check", str(actor_dir), "--no-progress", "--json", "OUT/problems.json"]),
        "contact-sheet": (trainer_main, ["contact-sheet", str(actor_dir), "--out", "OUT/sheet.png"]),
        "fit --runs-dir": (trainer_main, ["fit", *fit, "--runs-dir", "OUT/runs", "--cache-dir", str(tmp_path / "c")]),
        "fit --cache-dir": (trainer_main, ["fit", *fit, "--runs-dir", str(tmp_path / "r"), "--cache-dir", "OUT/c"]),
        "synth": (trainer_main, ["synth", "OUT/actor", "--minutes", "0.01", "--width", "64", "--height", "64"]),
        "batch --out": (solver_main, ["batch", "--model", str(model), video, "--out", "OUT/solved", "--no-progress"]),
        "viewer strip --out": (viewer_main, ["strip", str(cache), "--mesh", mesh, "--out", "OUT/s.png"]),
        "keys": (facecap_main, ["keys", "OUT/keys"]),
    }


NAMES = [
    "check --json",
    "contact-sheet",
    "fit --runs-dir",
    "fit --cache-dir",
    "synth",
    "batch --out",
    "viewer strip --out",
    "keys",
]


def run(group, argv, out: Path):
    return CliRunner().invoke(group, [a.replace("OUT", str(out)) for a in argv])


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("disk", ["full", "read-only"])
def test_a_refused_output_is_one_line_and_exit_3(actor_dir, model, cache, tmp_path, name, disk):
    group, argv = commands(actor_dir, model, cache, tmp_path)[name]
    with (full_disk if disk == "full" else read_only_disk)(tmp_path) as out:
        result = run(group, argv, out)
    expected = "no space left on device" if disk == "full" else "Read-only file system"
    assert result.exit_code == 3, result.output[-3000:]
    assert "Traceback" not in result.output and "this is a bug" not in result.output
    (line,) = [text for text in result.output.splitlines() if text.startswith("Error: ")]
    assert line.startswith(f"Error: {out}") and line.endswith(expected), line


def test_batch_into_a_disk_that_fills_part_way(model, actor_dir, tmp_path):
    """The lock and the owner record fit, the point cache does not: one line naming the cache, exit 3."""
    video = str(actor_dir / "shots" / "scene_01" / "video.mkv")
    with small_disk(tmp_path, 12) as out:
        result = CliRunner().invoke(
            solver_main,
            [
                "batch",
                "--model",
                str(model),
                video,
                "--out",
                str(out / "solved"),
                "--no-progress",
                "--formats",
                "pc2,npy,obj",
            ],
        )
    assert result.exit_code == 3 and "Traceback" not in result.output, result.output[-3000:]
    assert "no space left on device" in result.output
