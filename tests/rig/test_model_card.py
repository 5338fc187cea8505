"""The rig in model.onnx: `trainer export` carries it in the card, read back by formats.model_file.read_card."""

import json

import numpy as np
import onnx
import pytest

from formats.model_file import read_card
from protocol.model_card import PREFIX, ModelCardError


def test_the_card_carries_the_rig_and_its_targets(rig_model, rig_actor):
    card = read_card(rig_model)
    assert card.rig == rig_actor.rig.rig
    np.testing.assert_array_equal(card.rig_deltas, rig_actor.rig.deltas)
    assert card.rig_solve["regularization"] > 0


def _rewrite(model_path, tmp_path, key, change):
    model = onnx.load(str(model_path))
    for prop in model.metadata_props:
        if prop.key == PREFIX + key:
            prop.value = change(prop.value)
    out = tmp_path / "edited.onnx"
    onnx.save(model, str(out))
    return out


def test_a_model_whose_rig_names_clash_is_refused(rig_model, tmp_path):
    def clash(text):
        rig = json.loads(text)
        rig["targets"][1]["name"] = rig["targets"][0]["name"]
        return json.dumps(rig)

    with pytest.raises(ModelCardError, match=r"edited.onnx: metadata facecap.rig: .*targets.name.*repeats"):
        read_card(_rewrite(rig_model, tmp_path, "rig", clash))


def test_nan_targets_in_a_model_are_refused(rig_model, tmp_path, rig_actor):
    from protocol.model_card import _array_to_json

    def poison(_):
        deltas = rig_actor.rig.deltas.copy()
        deltas[2, 5, 0] = np.nan
        return json.dumps(_array_to_json(deltas))

    name = rig_actor.rig.names[2]
    with pytest.raises(ModelCardError, match=f"facecap.rig_deltas of target '{name}' is not finite"):
        read_card(_rewrite(rig_model, tmp_path, "rig_deltas", poison))
