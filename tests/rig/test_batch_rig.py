"""solver-node batch with a rig: the Live Link Face take CSV, the rig's own CSV and UsdSkel blend shapes."""

import numpy as np
import pytest
from click.testing import CliRunner

from common.errors import OutputError
from formats.model_file import read_card
from formats.pointcache import read_pc2
from formats.usd import read_usd_blend_shapes
from formats.weights_csv import livelink_columns, read_weights_csv, write_livelink_csv
from protocol.livelink import CURVES
from solver_node.batch import BatchError, solve_inputs
from solver_node.cli import main as solver_main
from solver_node.model import SolverModel
from solver_node.rig import RigOutput, parse_weight_filter, timecodes


@pytest.fixture(scope="module")
def video(rig_actor):
    return max(rig_actor.shots, key=lambda s: s.frame_count).frames_path


@pytest.fixture(scope="module")
def solved(rig_model, video, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch")
    result = CliRunner().invoke(
        solver_main,
        ["batch", "--model", str(rig_model), str(video), "--out", str(out), "--formats", "pc2,usd,weights-csv",
         "--batch", "4", "--no-progress", "--provider", "cpu"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return out, video.stem


def test_the_take_csv_has_the_live_link_face_layout_and_the_solved_weights(solved, rig_model):
    out, name = solved
    card = read_card(rig_model)
    columns, codes, values = read_weights_csv(out / f"{name}_weights.csv")
    assert ["Timecode", *columns] == livelink_columns() and len(columns) == 62
    vertices = read_pc2(out / f"{name}.pc2")
    assert codes[:2] == ["00:00:00:00.000", "00:00:00:01.000"] and len(codes) == len(vertices)
    assert np.all(values[:, 0] == 61)
    rig = RigOutput.from_card(card, parse_weight_filter("default"))
    expected = rig.weights_many(vertices, np.arange(len(vertices)) / 30.0)
    for index, target in enumerate(card.rig.targets):
        if target.arkit:
            column = 1 + CURVES.index(target.arkit)
            np.testing.assert_allclose(values[:, column], expected[:, index], atol=1e-5, err_msg=target.name)
    driven = {1 + CURVES.index(t.arkit) for t in card.rig.targets if t.arkit}
    others = [c for c in range(1, 62) if c not in driven]
    assert np.all(values[:, others] == 0)  # curves the rig lacks, and the head/eye rotations


def test_the_rig_csv_keeps_the_rigs_own_names(solved, rig_model):
    out, name = solved
    card = read_card(rig_model)
    columns, _, rig_values = read_weights_csv(out / f"{name}_rig.csv")
    assert columns == card.rig.names  # squint, sneer and the gaze have no ARKit curve
    _, _, take_values = read_weights_csv(out / f"{name}_weights.csv")
    jaw = card.rig.names.index("jawOpen")
    np.testing.assert_array_equal(rig_values[:, jaw], take_values[:, 1 + CURVES.index("jawOpen")])


def test_usd_holds_the_blend_shapes_and_their_weights_at_the_footage_rate(solved, rig_model):
    out, name = solved
    card = read_card(rig_model)
    names, offsets, weights, fps = read_usd_blend_shapes(out / f"{name}.usdc")
    assert names == card.rig.names and fps == 30.0
    np.testing.assert_allclose(offsets, card.rig_deltas, atol=1e-6)
    _, _, rig_values = read_weights_csv(out / f"{name}_rig.csv")
    np.testing.assert_allclose(weights, rig_values, atol=1e-5)


def test_an_unwritable_weights_csv_path_is_refused_and_nothing_is_half_written(rig_model, tmp_path):
    card = read_card(rig_model)
    not_a_folder = tmp_path / "notes.txt"
    not_a_folder.write_text("a file where a folder should be")
    path = not_a_folder / "take_weights.csv"
    weights = np.zeros((3, len(card.rig.targets)), np.float32)
    with pytest.raises(OutputError, match=f"{path}: cannot write the weights CSV"):
        write_livelink_csv(path, card.rig, weights, timecodes(3, 30.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_weights_csv_needs_a_rig(rig_model, video, tmp_path):
    model = SolverModel(rig_model, provider="cpu")
    with pytest.raises(BatchError, match="weights-csv needs the model's rig, but --no-rig was given"):
        solve_inputs(model, [video], tmp_path, formats=["weights-csv"], rig=False, progress=False)
