"""Tiny fits on a real actor_dir (FFV1 video + vertices.npy, written by ActorWriter): seconds each."""

import json
import logging
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from click.testing import CliRunner

from formats.model_file import read_card, read_check_frames
from trainer.actordir import ActorDirError
from trainer.cli import main as trainer_main
from trainer.training import train as train_module
from trainer.training.networks import build_network
from trainer.training.options import load_options
from trainer.training.runs import load_checkpoint, read_metrics
from trainer.training.train import TrainingDiverged, fit


def _options(tmp_path, **overrides):
    return load_options(
        "tiny", None, {"runs_dir": str(tmp_path / "runs"), "cache_dir": str(tmp_path / "cache"), **overrides}
    )


def _fit_command(actor_dir, tmp_path, *flags):
    args = ["fit", str(actor_dir), "--preset", "tiny", "--runs-dir", str(tmp_path / "runs")]
    result = CliRunner().invoke(trainer_main, [*args, "--cache-dir", str(tmp_path / "cache"), *flags])
    logging.getLogger().handlers.clear()  # the command's handler wrote to the runner's stream
    return result


@pytest.fixture(scope="module")
def tiny_run(small_actor, tmp_path_factory):
    """`trainer fit` as a person runs it: train, then its two default steps, export and eval."""
    tmp = tmp_path_factory.mktemp("fit")
    result = _fit_command(small_actor, tmp, "--epochs", "6")
    assert result.exit_code == 0, result.output
    return tmp / "runs" / "00000-testactor-tiny"


def test_fit_only_trains_and_the_cli_skips_export_and_eval_when_told(small_actor, tmp_path):
    run = fit(small_actor, _options(tmp_path / "lib", epochs=1), quiet=True)
    assert (run / "checkpoint.pt").is_file() and not (run / "model.onnx").exists()
    result = _fit_command(small_actor, tmp_path / "cli", "--epochs", "1", "--no-export", "--no-eval")
    assert result.exit_code == 0, result.output
    run = tmp_path / "cli" / "runs" / "00000-testactor-tiny"
    assert (run / "checkpoint.pt").is_file()
    assert not (run / "model.onnx").exists() and not (run / "eval.json").exists()
    result = _fit_command(small_actor, tmp_path / "bad", "--no-export", "--eval")
    assert result.exit_code == 2 and "--eval evaluates the model.onnx this fit exports" in result.output
    assert not (tmp_path / "bad" / "runs").exists()  # refused before anything was written


def test_tiny_fit_loss_falls_and_exports(tiny_run, small_actor):
    records = read_metrics(tiny_run)
    assert [r["epoch"] for r in records] == list(range(1, 7))
    assert records[-1]["train_loss_cm2"] < 0.85 * records[0]["train_loss_cm2"]
    assert records[-1]["val_loss_cm2"] < records[0]["val_loss_cm2"]
    assert tiny_run.name == "00000-testactor-tiny"
    options = json.loads((tiny_run / "options.json").read_text())
    assert options["options"]["preset"] == "tiny" and options["options"]["epochs"] == 6
    assert "epoch 6/6" in (tiny_run / "log.txt").read_text()
    # the exported graph equals the checkpoint's network within 1e-4 cm
    state = load_checkpoint(tiny_run)
    net = build_network(state["network"])
    net.load_state_dict(state["model"])
    net.eval()
    model = onnx.load(str(tiny_run / "model.onnx"))
    onnx.checker.check_model(model)
    image = np.random.default_rng(0).integers(0, 256, (3, 1, 48, 64), dtype=np.uint8)
    got = ort.InferenceSession(str(tiny_run / "model.onnx")).run(["vertices"], {"image": image})[0]
    with torch.no_grad():
        want = net(torch.from_numpy(image))[0].numpy()
    assert np.abs(got - want).max() <= 1e-4
    card = read_card(tiny_run / "model.onnx")
    assert card.actor == "testactor" and card.input_hw == (48, 64) and card.crop == (0, 0, 128, 96)
    assert np.isfinite(card.val_rmse_mm) and card.coeff_cov.shape == (160, 160) and card.confidence_threshold > 0
    assert card.whitening_std == pytest.approx(float(net.whitening_std))
    # held-out check frames beside the model, for the solver's precision check (formats.model_file)
    check = read_check_frames(tiny_run / "model.onnx", card.input_hw)
    assert check is not None and 0 < len(check) <= 32 and check.std() > 0
    # eval wrote its figures and plots
    figures = json.loads((tiny_run / "eval.json").read_text())
    assert figures["rmse_mm"] == pytest.approx(card.val_rmse_mm, rel=1e-3)
    assert figures["rmse_mm"] < figures["mean_face_rmse_mm"]
    assert figures["pca_floor_rmse_mm"] < figures["rmse_mm"]
    for name in ("convergence", "per_frame_rmse", "worst_frames"):
        assert (tiny_run / "plots" / f"{name}.png").stat().st_size > 5000
    assert "mean face baseline" in (tiny_run / "report.md").read_text()


def test_eval_tells_network_error_from_tracking_noise(tiny_run, small_actor, tmp_path):
    """With vertices_clean.npy beside the (tracked) targets, eval scores against both."""
    from trainer.training.evaluate import evaluate_run

    actor, run = tmp_path / "actor", tmp_path / "run"
    shutil.copytree(small_actor, actor)
    shutil.copytree(tiny_run, run)
    stored = json.loads((run / "options.json").read_text())
    (run / "options.json").write_text(json.dumps({**stored, "actor_dir": str(actor)}))  # the copy is its actor
    rng = np.random.default_rng(3)
    val_noise = []
    for shot_dir in sorted((actor / "shots").iterdir()):
        targets = np.load(shot_dir / "vertices.npy")
        noise = rng.normal(0.0, 0.012, targets.shape).astype(np.float32)
        np.save(shot_dir / "vertices_clean.npy", targets - noise)
        if 'split = "val"' in (shot_dir / "shot.toml").read_text():
            val_noise.append(noise)
    figures = evaluate_run(run, log=lambda *_: None, overwrite=True)
    mask = read_card(run / "model.onnx").mask.astype(bool)
    noise = np.concatenate(val_noise)[:, mask]
    expected_mm = 10.0 * np.sqrt(np.mean(np.sum(noise.astype(np.float64) ** 2, axis=2)))
    vs_clean = figures["vs_clean"]
    assert abs(vs_clean["target_noise_rmse_mm"] - expected_mm) < 1e-3
    assert vs_clean["rmse_mm"] != figures["rmse_mm"]
    assert set(vs_clean["region_rmse_mm"]) == set(figures["region_rmse_mm"])
    assert "tracked targets vs truth (tracking noise)" in (run / "report.md").read_text()
    for clean in actor.glob("shots/*/vertices_clean.npy"):
        clean.unlink()
    assert "vs_clean" not in evaluate_run(run, log=lambda *_: None, overwrite=True)  # no truth, no such figures


def test_resume_after_a_crash_repeats_the_uninterrupted_run(small_actor, tmp_path, monkeypatch):
    straight = fit(small_actor, _options(tmp_path / "a", epochs=4), quiet=True)
    real_predict = train_module.predict
    calls = {"n": 0}

    def crash_in_epoch_three(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_predict(*args, **kwargs)

    monkeypatch.setattr(train_module, "predict", crash_in_epoch_three)
    with pytest.raises(KeyboardInterrupt):
        fit(small_actor, _options(tmp_path / "b", epochs=4), quiet=True)
    monkeypatch.setattr(train_module, "predict", real_predict)
    crashed = tmp_path / "b" / "runs" / "00000-testactor-tiny"
    assert load_checkpoint(crashed)["epoch"] == 1  # epochs 1-2 kept, epoch 3 lost
    fit(resume=crashed, quiet=True)
    a, b = load_checkpoint(straight), load_checkpoint(crashed)
    assert b["epoch"] == 3 and [r["epoch"] for r in read_metrics(crashed)] == [1, 2, 3, 4]
    for key in a["model"]:
        torch.testing.assert_close(a["model"][key], b["model"][key], rtol=0, atol=0)  # deterministic on the CPU


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(small_actor, tmp_path, monkeypatch):
    real_mse, calls = train_module.masked_mse, {"n": 0}

    def nan_in_epoch_two(pred, target, animated):
        calls["n"] += 1
        loss = real_mse(pred, target, animated)
        return loss * float("nan") if calls["n"] > 7 else loss  # tiny: 6 steps per epoch

    monkeypatch.setattr(train_module, "masked_mse", nan_in_epoch_two)
    with pytest.raises(
        TrainingDiverged, match=r"nan at epoch 2.*last good checkpoint .*checkpoint.pt \(end of epoch 1\)"
    ):
        fit(small_actor, _options(tmp_path, epochs=3), quiet=True)
    run = tmp_path / "runs" / "00000-testactor-tiny"
    state = load_checkpoint(run)
    assert state["epoch"] == 0 and all(torch.isfinite(v).all() for v in state["model"].values())
    assert not (run / "model.onnx").exists()


def test_a_broken_actor_dir_stops_before_training_with_every_problem(small_actor, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(small_actor, broken)
    (broken / "shots" / "talk2" / "vertices.npy").unlink()
    (broken / "shots" / "rom1" / "shot.toml").write_text('kind = "nonsense"\nsplit = "train"\n')
    with pytest.raises(ActorDirError) as error:
        fit(broken, _options(tmp_path), quiet=True)
    text = str(error.value)
    assert "talk2" in text and "rom1" in text and len(error.value.problems) >= 2
    assert not (tmp_path / "runs").exists()


def test_calibrate_makes_an_int8_qdq_model(tiny_run):
    from trainer.training.quantize import calibrate_run

    result = calibrate_run(tiny_run, frames=32, log=lambda *_: None)
    path = tiny_run / "model_int8.onnx"
    model = onnx.load(str(path))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    conv_weight_scales = [
        n for n in model.graph.node if n.op_type == "DequantizeLinear" and "conv1b.weight" in n.input[0]
    ]
    assert conv_weight_scales and conv_weight_scales[0].attribute[0].i == 0  # per-channel along output channels
    card = read_card(path)
    assert card.quantization == "int8-qdq" and card.model_id.endswith("-int8")
    assert np.isfinite(result["added_rmse_mm"]) and result["int8_vs_fp32_rmse_mm"] < result["fp32_rmse_mm"]
    assert json.loads((tiny_run / "calibrate.json").read_text())["calibration_frames"] == 32
    from trainer.training.evaluate import evaluate_run

    before = (tiny_run / "plots" / "worst_frames.png").stat().st_mtime_ns
    figures = evaluate_run(tiny_run, model="model_int8.onnx", log=lambda *_: None)
    assert figures["quantization"] == "int8-qdq" and figures["rmse_mm"] == pytest.approx(
        result["int8_rmse_mm"], rel=1e-4
    )
    assert (tiny_run / "plots-model_int8" / "worst_frames.png").is_file()
    assert (tiny_run / "plots" / "worst_frames.png").stat().st_mtime_ns == before


def test_cli_fit_eval_export(small_actor, tmp_path, tiny_run):
    from click.testing import CliRunner

    from trainer.cli import main

    config = tmp_path / "fit.toml"
    config.write_text(f'epochs = 5\nbatch_size = 8\nruns_dir = "{tmp_path / "runs"}"\ncache_dir = "{tmp_path / "c"}"\n')
    runner = CliRunner()
    result = runner.invoke(
        main,
        [
            "fit",
            str(small_actor),
            "--preset",
            "tiny",
            "--config",
            str(config),
            "--epochs",
            "2",
            "--max-train-frames",
            "40",
            "--workers",
            "1",
            "--set",
            "dropout=0.1",
            "--set",
            "augment.rotate_deg=2.5",
        ],
    )
    assert result.exit_code == 0, result.output
    run = tmp_path / "runs" / "00000-testactor-tiny"
    options = json.loads((run / "options.json").read_text())["options"]
    assert options["epochs"] == 2 and options["batch_size"] == 8 and options["max_train_frames"] == 40
    assert (
        options["dropout"] == 0.1
        and options["augment"]["rotate_deg"] == 2.5
        and options["augment"]["zoom_frac"] == 0.04
    )
    assert runner.invoke(main, ["export", str(run)]).exit_code == 0
    result = runner.invoke(main, ["eval", str(run)])
    assert result.exit_code == 0 and "val RMSE" in result.output
    bad = runner.invoke(main, ["fit", str(small_actor), "--preset", "nope"])
    assert bad.exit_code == 1 and "unknown preset 'nope'" in bad.output
    assert "--batch-size" in runner.invoke(main, ["fit", "--help"]).output
