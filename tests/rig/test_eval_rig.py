"""`trainer eval` on a model with a rig: the rig floor, rig through the network, weights against the truth."""

import json

import numpy as np

from trainer.training.evaluate import evaluate_run
from trainer.training.export import export_run
from trainer.training.options import load_options
from trainer.training.runs import RunLog
from trainer.training.train import fit


def test_a_fit_on_the_synthetic_actor_reports_the_rig_figures(rig_actor_dir, tmp_path):
    options = load_options("tiny", None, {"runs_dir": str(tmp_path / "runs"), "cache_dir": str(tmp_path / "c"),
                                          "epochs": 2})  # fmt: skip
    run = fit(rig_actor_dir, options, quiet=True)
    log = RunLog(run, quiet=True)
    export_run(run, rig_actor_dir, log=log)  # the steps `trainer fit` runs after training
    evaluate_run(run, rig_actor_dir, log=log)
    figures = json.loads((run / "eval.json").read_text())
    rig = figures["rig"]
    assert rig["targets"] == 21
    # from perfect vertices the rig misses only the face's non-linear part; from a 2-epoch network far more
    assert 0 < rig["rig_floor_rmse_mm"] < rig["rig_through_network_rmse_mm"]
    assert rig["rig_floor_rmse_mm"] < figures["mean_face_rmse_mm"]
    assert 0 <= rig["weights_from_truth_rmse"] < rig["weights_rmse"] < 1
    assert set(rig["weights_rmse_per_target"]) >= {"jawOpen", "eyeBlinkLeft"}
    assert np.isfinite(list(rig["weights_rmse_per_target"].values())).all()
    assert "rig floor (best rig fit to the ground truth)" in (run / "report.md").read_text()
