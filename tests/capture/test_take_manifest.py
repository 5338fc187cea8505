"""A take whose manifest has the wrong JSON shape, or whose segment is missing, is one error naming the file."""

import json
import shutil

import pytest
from click.testing import CliRunner

from capture_node.cli import main
from formats.take import TakeError, TakeReader
from tests.capture.media import write_video


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    root = tmp_path_factory.mktemp("take")
    video = write_video(root / "a.mkv", frames=12)
    take = root / "T"
    result = CliRunner().invoke(
        main,
        ["run", "--source", str(video), "--crop", "40,20,80,60", "--input-hw", "30x40", "--fast", "--take", str(take)]
        + ["--segment-frames", "5", "--publish", "", "--preview", "", "--no-progress"],
    )
    assert result.exit_code == 0, result.output
    assert TakeReader(take).frame_count == 12
    return take


def edited(manifest: dict, change) -> object:
    return change(json.loads(json.dumps(manifest)))


def set_key(key, value):
    def change(manifest):
        manifest[key] = value
        return manifest

    return change


def first_segment(value):
    def change(manifest):
        manifest["segments"]["frames"][0] = value
        return manifest

    return change


CASES = {
    "a list": (lambda m: [m], "expected a JSON object (the take manifest), got a list"),
    "segments a list": (set_key("segments", []), "field 'segments': expected a table of segment lists"),
    "segment a string": (first_segment("frames-000000.seg"), "field 'segments.frames[0]': expected {file: NAME"),
    "segment outside": (first_segment({"file": "../x.seg", "frames": 5, "closed": True}), "segments.frames[0]"),
    "crop a string": (set_key("crop", "40,20,80,60"), "field 'crop': expected 4 non-negative integers"),
    "fps a string": (set_key("fps", "30"), "field 'fps': expected a positive number, got '30'"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_manifest_of_the_wrong_shape_names_the_field(take, tmp_path, case):
    copy = tmp_path / "T"
    shutil.copytree(take, copy)
    change, expected = CASES[case]
    manifest = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps(edited(manifest, change)))
    with pytest.raises(TakeError, match="manifest.json") as error:
        TakeReader(copy)
    assert expected in str(error.value)
    result = CliRunner().invoke(main, ["take-info", str(copy)])
    assert result.exit_code == 1 and expected in result.output and "Traceback" not in result.output


def test_a_missing_segment_names_it(take, tmp_path):
    copy = tmp_path / "T"
    shutil.copytree(take, copy)
    (copy / "frames-000001.seg").unlink()  # an incomplete copy of the take
    with pytest.raises(TakeError, match="frames-000001.seg: segment missing; manifest.json lists it with 5 frames"):
        TakeReader(copy)
