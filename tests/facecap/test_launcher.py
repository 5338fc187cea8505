"""`facecap run shoot.toml`: the launcher starts each role's real node from one config and stops them
capture-first; `facecap keys` makes the key files the nodes' CURVE options read."""

import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from facecap.processes import Node, NodeNotReady
from tests.ports import port_block

FACECAP = str(Path(sys.executable).with_name("facecap"))


def test_launcher_runs_solver_recorder_and_capture_from_one_config(tiny_actor, tmp_path):
    from formats.pointcache import read_pc2
    from trainer.actordir import load_actor
    from trainer.training.export import make_test_model

    actor = load_actor(tiny_actor)
    shot = max(actor.shots, key=lambda s: s.frame_count)
    model = tmp_path / "model.onnx"
    make_test_model(
        model,
        actor.template,
        input_hw=(48, 64),
        seed=0,
        actor="launch",
        source_size=actor.source_size,
        crop=actor.crop.as_tuple(),
    )
    base = port_block(4)
    frames_ep, verts_ep, control_ep = (f"tcp://127.0.0.1:{base + i}" for i in range(3))
    config = tmp_path / "shoot.toml"
    config.write_text(f'''
[shoot]
name = "launcher-test"

[solver]
model = "{model}"
connect = "{frames_ep}"
publish = "{verts_ep}"
control = "{control_ep}"
# forced: a measured backend choice takes seconds at a model's first start, and this shot lasts 0.6 s
precision = "fp32"
provider = "cpu"
threads = 1

[recorder]
connect = "{verts_ep}"
control = "{control_ep}"
out = "{tmp_path / "cache"}"

[capture]
source = "synth:{tiny_actor}:{shot.name}"
model = "{model}"
publish = "{frames_ep}"
preview = ""
take = "{tmp_path / "take"}"
realtime = true
no_progress = true
''')
    result = subprocess.run(
        [FACECAP, "run", str(config), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=180
    )
    assert result.returncode == 0, result.stdout + result.stderr
    # capture started only once the solver served and the recorder's subscription had reached it
    assert f"solver ready: frames={frames_ep} publish={verts_ep} control={control_ep}" in result.stderr
    assert f"recorder ready: connect={verts_ep}" in result.stderr
    for role in ("solver", "recorder", "capture"):
        assert (tmp_path / "logs" / f"{role}.log").exists()
        # Each node got its own table as its --config file, read by the node's own config mechanism.
        handed = tomllib.loads((tmp_path / "logs" / f"{role}.toml").read_text())
        assert handed == tomllib.loads(config.read_text())[role]
        assert f"--config {tmp_path / 'logs' / f'{role}.toml'}" in (tmp_path / "logs" / f"{role}.log").read_text()
    # The capture node ended with its shot; the launcher then stopped the recorder, which closed its cache.
    from formats.take import TakeReader

    assert TakeReader(tmp_path / "take").frame_count == shot.frame_count
    cache = read_pc2(tmp_path / "cache" / "vertices.pc2")
    assert 0 < len(cache) <= shot.frame_count and cache.shape[1:] == (len(actor.template.vertices), 3)
    assert np.isfinite(cache).all()


def test_a_node_that_exits_before_it_is_ready_is_reported_with_its_log(tmp_path):
    script = "import sys; print('model.onnx: not an ONNX file'); sys.exit(1)"
    node = Node("solver", [sys.executable, "-c", script], tmp_path / "solver.log").start()
    with pytest.raises(NodeNotReady, match=r"(?s)solver exited \(1\) before it was ready.*not an ONNX file"):
        node.wait_ready(60)


def test_launcher_refuses_an_unknown_section_and_names_the_file(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text("[solvr]\nmodel = 'm.onnx'\n")
    result = subprocess.run([FACECAP, "run", str(config)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "bad.toml" in result.stderr and "solvr" in result.stderr


def test_launcher_checks_every_role_before_starting_any_and_names_file_table_key(tmp_path):
    config = tmp_path / "shoot.toml"
    config.write_text(
        "[solver]\nmodel = 'm.onnx'\nconnect = 'tcp://127.0.0.1:5550'\n[capture]\nsource = 'cam:0'\nprogres = false\n"
    )
    result = subprocess.run(
        [FACECAP, "run", str(config), "--logs", str(tmp_path / "logs")], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2, result.stderr
    assert f"{config}: [capture] unknown key 'progres'" in result.stderr
    assert not (tmp_path / "logs").exists()  # the solver, first in line, was never started


def test_keys_writes_a_pair_per_role_with_private_secrets_and_refuses_to_overwrite(tmp_path):
    from protocol.curve import load_keypair, load_public_key

    result = subprocess.run([FACECAP, "keys", str(tmp_path / "keys")], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    for role in ("capture", "solver", "viewer", "recorder", "engine"):
        public, secret = load_keypair(tmp_path / "keys" / f"{role}.key_secret")
        assert load_public_key(tmp_path / "keys" / f"{role}.key") == public and len(secret) == 40
        assert stat.S_IMODE((tmp_path / "keys" / f"{role}.key_secret").stat().st_mode) == 0o600
    again = subprocess.run([FACECAP, "keys", str(tmp_path / "keys")], capture_output=True, text=True, timeout=30)
    assert again.returncode != 0 and "already exists" in again.stderr


def test_the_shipped_example_config_names_only_real_options():
    """Every key of facecap/shoot.example.toml must be an option of its node, or a user copies a typo."""
    import click

    from capture_node.cli import main as capture_main
    from facecap.cli import record
    from solver_node.cli import main as solver_main
    from viewer.cli import main as viewer_main

    example = tomllib.loads((Path(__file__).parents[2] / "facecap" / "shoot.example.toml").read_text())
    commands = {
        "capture": capture_main.commands["run"],
        "solver": solver_main.commands["online"],
        "viewer": viewer_main,
        "recorder": record,
    }
    for role, command in commands.items():
        flags = {
            opt[2:].replace("-", "_")
            for p in command.params
            if isinstance(p, click.Option)
            for opt in [*p.opts, *p.secondary_opts]
            if opt.startswith("--")
        }
        unknown = set(example[role]) - flags
        assert not unknown, f"[{role}] has keys that are not options: {unknown}"
