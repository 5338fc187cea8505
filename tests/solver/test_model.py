"""Model loading and checking: every wrong or missing part of model.onnx gives an error naming file and key."""

import numpy as np
import onnx
import pytest

from common.ownership import sha256_file
from protocol.model_card import PREFIX
from solver_node.model import ModelError, SessionTuning, SolverModel, physical_core_count, resolve_providers


def edited_copy(source, target, changes: dict[str, str | None]):
    """model.onnx with metadata keys replaced (value) or removed (None)."""
    model = onnx.load(str(source))
    meta = {p.key: p.value for p in model.metadata_props}
    for key, value in changes.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    del model.metadata_props[:]
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(target))
    return target


def test_loads_and_solves(tiny_model):
    path, card = tiny_model
    model = SolverModel(
        path, provider="cpu", expected_topology=card.topology_hash, expected_vertex_count=card.vertex_count
    )
    assert model.provider == "CPUExecutionProvider" and model.quantization == "fp32"
    images = np.random.default_rng(0).integers(0, 256, (3, *card.input_hw), dtype=np.uint8)
    vertices, coeffs = model.solve(images)
    assert vertices.shape == (3, card.vertex_count, 3) and coeffs.shape == (3, 160)
    # the card's basis and mean are the output layer: coefficients decode to the same vertices
    np.testing.assert_allclose(vertices.reshape(3, -1), card.mean + coeffs @ card.basis, atol=1e-4)
    single, _ = model.solve(images[:1, None])
    np.testing.assert_allclose(single[0], vertices[0], atol=1e-5)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("topology_hash", "0123456789abcdef", "topology_hash"),
        ("input_hw", "240,320", "input 'image'.*240, 320"),
        ("vertex_count", "999", r"facecap.rest has shape \(432, 3\), expected \(999, 3\)"),
        ("format_version", "7", "format version 7"),
        ("crop", "1,2,3", "crop"),
        ("basis", None, "basis' missing"),
        ("format_version", None, "not a facecap model"),
    ],
)
def test_bad_metadata_is_named(tiny_model, tmp_path, key, value, message):
    bad = edited_copy(tiny_model[0], tmp_path / "bad.onnx", {PREFIX + key: value})
    with pytest.raises(ModelError, match=message) as caught:
        SolverModel(bad, provider="cpu")
    assert "bad.onnx" in str(caught.value)


def test_expected_topology_and_vertex_count(tiny_model):
    with pytest.raises(ModelError, match="different mesh"):
        SolverModel(tiny_model[0], expected_topology="ffffffffffffffff")
    with pytest.raises(ModelError, match="expected 5000"):
        SolverModel(tiny_model[0], expected_vertex_count=5000)


def test_not_a_model(tmp_path):
    with pytest.raises(ModelError, match="no such model file"):
        SolverModel(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not protobuf at all")
    with pytest.raises(ModelError, match="junk.onnx.*cannot load"):
        SolverModel(junk)


def test_int8_model_must_match_the_fp32_card(tiny_model, tmp_path):
    other = edited_copy(tiny_model[0], tmp_path / "other_int8.onnx", {PREFIX + "topology_hash": "0123456789abcdef"})
    with pytest.raises(ModelError, match="other_int8.onnx: int8 model does not match"):
        SolverModel(tiny_model[0], int8_path=other)
    unrecorded = edited_copy(tiny_model[0], tmp_path / "unrecorded_int8.onnx", {PREFIX + "quantization": "int8-qdq"})
    with pytest.raises(ModelError, match="unrecorded_int8.onnx: calibrated from an unrecorded model"):
        SolverModel(tiny_model[0], int8_path=unrecorded)  # same sizes, but nothing says which network it came from
    same = edited_copy(
        tiny_model[0],
        tmp_path / "same_int8.onnx",
        {PREFIX + "quantization": "int8-qdq", PREFIX + "extra.float_model_sha256": sha256_file(tiny_model[0])},
    )
    model = SolverModel(tiny_model[0], int8_path=same)
    assert model.quantization == "int8-qdq" and model.run_path == same and model.path == tiny_model[0]


def test_wrong_input_images_are_refused(tiny_model):
    model = SolverModel(tiny_model[0])
    with pytest.raises(ModelError, match="uint8"):
        model.solve(np.zeros((1, *model.input_hw), np.float32))
    with pytest.raises(ModelError, match=r"\(N, 60, 80\)"):
        model.solve(np.zeros((1, 61, 80), np.uint8))


def test_providers_and_tuning():
    assert resolve_providers("cpu") == ["CPUExecutionProvider"]
    assert resolve_providers("auto")[-1] == "CPUExecutionProvider"
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(ModelError, match="not available"):
            resolve_providers("cuda")
    with pytest.raises(ModelError, match="unknown execution provider"):
        resolve_providers("npu")
    options = SessionTuning().session_options()
    assert options.intra_op_num_threads == physical_core_count() >= 1
    assert options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert SessionTuning(spin=True).session_options().get_session_config_entry("session.intra_op.allow_spinning") == "1"


def test_choose_batch_size_and_warm_up(tiny_model):
    model = SolverModel(tiny_model[0])
    model.warm_up([1, 4])
    assert model.warmed_batches == {1, 4}
    assert model.choose_batch_size((1, 4), seconds=0.05) in (1, 4)
    assert model.frames_per_second(2, seconds=0.05) > 0


def test_int8_choice(tiny_model, tmp_path):
    import shutil

    from solver_node.model import choose_int8_model, int8_sibling

    model = tmp_path / "model.onnx"
    shutil.copy(tiny_model[0], model)
    assert int8_sibling(model) == tmp_path / "model_int8.onnx"
    assert choose_int8_model(model, None, "auto", "cpu") is None  # nothing calibrated yet: fp32
    with pytest.raises(ModelError, match="trainer calibrate"):
        choose_int8_model(model, None, "int8", "cpu")
    shutil.copy(tiny_model[0], tmp_path / "model_int8.onnx")  # stands in for a calibrated model
    assert choose_int8_model(model, None, "auto", "cpu") == tmp_path / "model_int8.onnx"
    assert choose_int8_model(model, None, "fp32", "cpu") is None
    with pytest.raises(ModelError, match="fp32"):
        choose_int8_model(model, tmp_path / "model_int8.onnx", "fp32", "cpu")


def test_gpu_provider_options_are_complete(tiny_model):
    from solver_node.model import PROVIDER_NAMES, provider_entries

    entries = provider_entries(
        [PROVIDER_NAMES["tensorrt"], PROVIDER_NAMES["cuda"], PROVIDER_NAMES["cpu"]], tiny_model[0], max_batch=64
    )
    (trt, trt_options), (cuda, _), cpu = entries
    assert (trt, cuda, cpu) == ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
    assert trt_options["trt_profile_min_shapes"] == "image:1x1x60x80"
    assert trt_options["trt_profile_max_shapes"] == "image:64x1x60x80"
    assert trt_options["trt_engine_cache_path"].endswith("model.onnx.trt-cache")


def test_real_int8_qdq_model_runs_and_tracks_fp32(tiny_model, tmp_path):
    from tests.solver.helpers import face_like_frames
    from trainer.training.quantize import quantize_model

    path, card = tiny_model
    fp32 = SolverModel(path)
    from formats.preprocess import preprocess

    frames = face_like_frames(24, card.source_size)
    images = np.stack([preprocess(f, card.crop, card.input_hw) for f in frames])
    int8_path = quantize_model(path, tmp_path / "model_int8.onnx", images[:16])
    int8 = SolverModel(path, int8_path=int8_path)
    assert int8.quantization == "int8-qdq"
    want, _ = fp32.solve(images[16:])
    got, _ = int8.solve(images[16:])
    # int8 must follow the frame-to-frame motion fp32 sees: its per-frame deviations from the mean face
    # correlate strongly with fp32's, and its error stays below that motion.
    want_motion, got_motion = want - want.mean(axis=0), got - got.mean(axis=0)
    correlation = np.corrcoef(want_motion.ravel(), got_motion.ravel())[0, 1]
    error, spread = np.abs(got - want).mean(), np.abs(want_motion).mean()
    print(f"int8 error {error:.5f} spread {spread:.5f} correlation {correlation:.3f}")
    assert correlation > 0.8 and error < spread, (correlation, error, spread)
