"""Trainer outputs are owned, on a real tiny run: `trainer eval RUN OTHER_ACTOR` never replaces the run's report
with another actor's numbers, `fit --resume` refuses another actor's data, `export --out` / `contact-sheet` /
`viewer strip` keep an existing file unless --overwrite, and actor names that would escape a folder or
overflow a file name are made safe."""

import re
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from common.errors import ExitCode, OutputConflict
from common.names import MAX_NAME_BYTES
from formats.mesh import read_obj
from formats.pointcache import write_pc2
from trainer.cli import main as trainer
from trainer.training.evaluate import evaluate_run
from trainer.training.export import export_run
from trainer.training.options import load_options
from trainer.training.runs import RunLog
from trainer.training.train import fit
from viewer.cli import main as viewer


def _options(tmp_path, **overrides):
    return load_options(
        "tiny", None, {"runs_dir": str(tmp_path / "runs"), "cache_dir": str(tmp_path / "cache"), **overrides}
    )


def renamed_copy(actor_dir, target, name):
    shutil.copytree(actor_dir, target)
    toml = target / "actor.toml"
    toml.write_text(re.sub(r'(?m)^name = ".*"$', lambda _: f'name = "{name}"', toml.read_text()), encoding="utf-8")
    return target


@pytest.fixture(scope="module")
def run(small_actor, tmp_path_factory):
    run_dir = fit(small_actor, _options(tmp_path_factory.mktemp("owned"), epochs=2), quiet=True)
    log = RunLog(run_dir, quiet=True)
    export_run(run_dir, small_actor, log=log)  # the steps `trainer fit` runs after training
    evaluate_run(run_dir, small_actor, log=log)
    return run_dir


def test_eval_of_another_actor_never_replaces_the_runs_report(run, small_actor, tmp_path):
    other = renamed_copy(small_actor, tmp_path / "other", "otheractor")
    report = (run / "report.md").read_bytes()
    figures = (run / "eval.json").read_bytes()

    result = CliRunner().invoke(trainer, ["eval", str(run), str(other)])
    assert result.exit_code == 0, result.output
    assert "is actor 'otheractor', not 'testactor' this run trained on" in result.output
    assert (run / "report.md").read_bytes() == report and (run / "eval.json").read_bytes() == figures
    elsewhere = (run / "eval-otheractor" / "report.md").read_text()
    assert "evaluated on actor `otheractor`" in elsewhere
    assert (run / "eval-otheractor" / "plots" / "per_frame_rmse.png").is_file()

    into_run = CliRunner().invoke(trainer, ["eval", str(run), str(other), "--out", str(run)])
    assert into_run.exit_code == ExitCode.CONFLICT, into_run.output
    assert "actor 'testactor'" in into_run.output and "actor 'otheractor'" in into_run.output
    assert "--overwrite" in into_run.output
    assert (run / "report.md").read_bytes() == report

    own = CliRunner().invoke(trainer, ["eval", str(run)])  # the run's own actor: its report, made again
    assert own.exit_code == 0, own.output
    assert "evaluated on actor `testactor`" in (run / "report.md").read_text()


def test_resume_with_another_actors_data_is_refused(run, small_actor, tmp_path):
    other = renamed_copy(small_actor, tmp_path / "other", "otheractor")
    with pytest.raises(OutputConflict) as error:
        fit(other, resume=run, quiet=True)
    message = str(error.value)
    assert "actor 'testactor'" in message and "actor 'otheractor'" in message and "start a new run" in message


def test_existing_files_are_kept_unless_overwrite(run, small_actor, tmp_path):
    model = tmp_path / "exported.onnx"
    model.write_bytes(b"someone else's model")
    refused = CliRunner().invoke(trainer, ["export", str(run), "--out", str(model)])
    assert refused.exit_code == ExitCode.CONFLICT and "--overwrite" in refused.output, refused.output
    assert model.read_bytes() == b"someone else's model"
    replaced = CliRunner().invoke(trainer, ["export", str(run), "--out", str(model), "--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    assert model.read_bytes().startswith(b"\x08")  # an ONNX protobuf now

    sheet = tmp_path / "sheet.png"
    sheet.write_bytes(b"a picture someone kept")
    refused = CliRunner().invoke(trainer, ["contact-sheet", str(small_actor), "--out", str(sheet)])
    assert refused.exit_code == ExitCode.CONFLICT and sheet.read_bytes() == b"a picture someone kept"

    mesh = read_obj(small_actor / "mesh.obj")
    cache = tmp_path / "take.pc2"
    write_pc2(cache, np.repeat(mesh.vertices[None], 3, axis=0))
    strip = tmp_path / "strip.png"
    strip.write_bytes(b"an earlier strip")
    refused = CliRunner().invoke(
        viewer, ["strip", str(cache), "--mesh", str(small_actor / "mesh.obj"), "--out", str(strip)]
    )
    assert refused.exit_code == ExitCode.CONFLICT and strip.read_bytes() == b"an earlier strip", refused.output


@pytest.mark.parametrize("name", ["../../escaped_actor", "a" * 150 + "\u00e9" * 150])
def test_actor_names_never_escape_or_overflow_file_names(small_actor, tmp_path, name):
    actor = renamed_copy(small_actor, tmp_path / "work" / "actor", name)
    checked = CliRunner().invoke(trainer, ["check", str(actor)])
    assert checked.exit_code == 0 and "is not usable as a file name as it is" in checked.output, checked.output
    options = _options(tmp_path / "work", epochs=1, max_train_frames=8, max_val_frames=8)
    run_dir = fit(actor, options, quiet=True)
    assert run_dir.parent == tmp_path / "work" / "runs"
    assert len(run_dir.name.encode()) <= MAX_NAME_BYTES + 20
    cached = list((tmp_path / "work" / "cache").iterdir())
    assert cached and all(len(p.name.encode()) <= 255 for p in cached)
    # nothing was written beside or above the folders it was given
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]
    assert sorted(p.name for p in (tmp_path / "work").iterdir()) == ["actor", "cache", "runs"]
