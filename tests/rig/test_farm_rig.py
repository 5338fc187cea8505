"""solver-node farm with a rig model: the weights CSVs, the UsdSkel USD and vertex-filtered caches come out as
solver-node batch writes them, though the frames were solved in chunks on two Ray nodes."""

import pytest

from solver_node.batch import solve_inputs
from solver_node.farm.driver import farm_inputs
from solver_node.model import SessionTuning, SolverModel
from tests.solver.test_farm import assert_same_bytes

pytestmark = pytest.mark.slow
FORMATS = ["pc2", "usd", "weights-csv"]


def test_farm_rig_outputs_and_filtered_vertices_are_batch_bytes(ray_cluster, rig_model, rig_actor, tmp_path):
    pytest.importorskip("pxr", reason="usd-core (the `usd` extra) is not installed")
    video = max(rig_actor.shots, key=lambda s: s.frame_count).frames_path
    model = SolverModel(rig_model, provider="cpu", tuning=SessionTuning(intra_op_threads=1))
    options = {"formats": FORMATS, "vertex_filter": "default", "batch_size": 4}
    solve_inputs(model, [video], tmp_path / "batch", progress=False, **options)
    report = farm_inputs(
        rig_model,
        [video],
        tmp_path / "farm",
        address=ray_cluster.address,
        chunk_frames=8,
        provider="cpu",
        progress=False,
        **options,
    )
    print(report.summary())
    assert report.chunks > 1 and report.frames_in == report.frames_out
    assert (tmp_path / "farm" / f"{video.stem}_weights.csv").is_file()
    assert_same_bytes(tmp_path / "farm", tmp_path / "batch")
