"""The live nodes install and run on set machines that have no torch: with torch (and Ray, the farm extra) made
unimportable, every live module imports, every live command's help (which loads its subcommands) works, and the
paths that load modules late (a `synth:` source, USD output of `solver-node batch`) run end to end."""

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

LIVE_MODULES = [
    "protocol",
    "protocol.sockets",
    "protocol.recording",
    "protocol.curve",
    "capture_node.cli",
    "capture_node.node",
    "capture_node.sources",
    "formats.take",
    "solver_node.cli",
    "solver_node.online",
    "solver_node.batch",
    "solver_node.model",
    "solver_node.farm.driver",
    "viewer.cli",
    "viewer.live",
    "viewer.window",
    "viewer.strip",
    "facecap.recorder",
]
LIVE_COMMANDS = [
    ("capture_node.cli", ["run", "--help"]),
    ("capture_node.cli", ["check-crop", "--help"]),
    ("solver_node.cli", ["online", "--help"]),
    ("solver_node.cli", ["batch", "--help"]),
    ("solver_node.cli", ["farm", "--help"]),
    ("viewer.cli", ["--help"]),
    ("viewer.cli", ["strip", "--help"]),
]


def test_live_modules_and_commands_work_with_torch_unimportable():
    code = "\n".join(
        [
            "import importlib, sys",
            "sys.modules['torch'] = None  # any `import torch` now raises ImportError",
            "sys.modules['ray'] = None  # the farm extra: only `solver-node farm` itself may need it",
            f"for name in {LIVE_MODULES!r}:",
            "    importlib.import_module(name)",
            f"for module, args in {LIVE_COMMANDS!r}:",
            "    try:",
            "        importlib.import_module(module).main(args, standalone_mode=False)",
            "    except SystemExit as done:",
            "        assert not done.code, (module, args, done.code)",
            "print('ok')",
        ]
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-3000:]


def test_a_synthetic_shot_captured_and_batch_solved_to_usd_with_torch_unimportable(tmp_path):
    pytest.importorskip("pxr", reason="usd-core (the `usd` extra) is not installed")
    from tests.capture.media import write_actor
    from tests.solver.conftest import grid_mesh
    from trainer.training.export import make_test_model

    frames = 5
    actor = write_actor(tmp_path / "actor", frames=frames, size=(200, 150), crop=(40, 15, 120, 90))
    model = tmp_path / "model.onnx"
    make_test_model(model, grid_mesh(), input_hw=(60, 80), source_size=(200, 150), crop=(40, 15, 120, 90))
    take, out = tmp_path / "T001", tmp_path / "out"
    capture = ["run", "--source", f"synth:{actor}:pangram_01", "--fast", "--take", str(take)]
    capture += ["--publish", "", "--preview", "", "--input-hw", "60x80", "--no-progress"]
    batch = ["batch", str(take), "--model", str(model), "--out", str(out), "--formats", "pc2,usd"]
    batch += ["--batch", "2", "--provider", "cpu", "--no-progress"]
    code = "\n".join(
        [
            "import sys",
            "sys.modules['torch'] = None  # any `import torch` now raises ImportError",
            "import capture_node.cli, solver_node.cli",
            f"for main, args in ((capture_node.cli.main, {capture!r}), (solver_node.cli.main, {batch!r})):",
            "    try:",
            "        main(args, standalone_mode=False)",
            "    except SystemExit as done:",
            "        assert not done.code, (args, done.code)",
            "from formats.usd import usd_sample_count",
            f"print('samples', usd_sample_count({str(out / 'T001.usdc')!r}))",
            "print('pxr', 'pxr' in sys.modules)",
            "print('trainer', sorted(m for m in sys.modules if m.split('.')[0] == 'trainer'))",
        ]
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.splitlines()
    assert f"samples {frames}" in lines and "pxr True" in lines, result.stdout[-2000:]
    assert "trainer []" in lines, result.stdout[-2000:]  # a live node never imports the trainer
