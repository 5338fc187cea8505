import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from formats.mesh import write_obj_sequence
from formats.pointcache import write_npy, write_pc2
from tests.actordir.tiny import CROP, SHOTS, SOURCE_SIZE, make_tiny_actor, tiny_template
from trainer.actordir import ActorDirError, check_actor, load_actor
from trainer.actordir.cli import check, contact_sheet


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("actor") / "tiny"
    make_tiny_actor(root)
    return root


@pytest.fixture
def actor_dir(pristine, tmp_path):
    """A copy without the writer's checksums (as most studio exports come), so tests can edit files."""
    target = tmp_path / "tiny"
    shutil.copytree(pristine, target)
    for shot_toml in target.glob("shots/*/shot.toml"):
        text = shot_toml.read_text()
        shot_toml.write_text(text[: text.index("[sha256]")])
    return target


@pytest.fixture
def checksummed_actor_dir(pristine, tmp_path):
    target = tmp_path / "tiny"
    shutil.copytree(pristine, target)
    return target


def _codes(problems):
    return sorted(p.code for p in problems)


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new))


def test_clean_actor_loads(actor_dir):
    assert check_actor(actor_dir) == []
    actor = load_actor(actor_dir)
    assert (actor.name, actor.fps, actor.units, actor.source_size) == ("tiny", 30.0, "cm", SOURCE_SIZE)
    assert actor.crop.as_tuple() == CROP
    assert [s.name for s in actor.shots] == sorted(s[0] for s in SHOTS)
    assert [s.name for s in actor.val_shots] == ["scene_02"]
    assert len(actor.train_shots) == 4
    shot = actor.shot("rom_01")
    assert (shot.kind, shot.split, shot.frame_count) == ("rom", "train", 6)
    vertices = shot.vertices()
    assert isinstance(vertices, np.memmap) and vertices.shape == (6, tiny_template().vertex_count, 3)
    with shot.open_frames() as frames:
        assert frames.frame_count == 6 and frames.size == SOURCE_SIZE
        assert sum(1 for _ in frames.iter()) == 6
    assert np.array_equal(actor.template.mask, tiny_template().mask)


def test_frame_count_mismatch(actor_dir):
    v = np.load(actor_dir / "shots/rom_01/vertices.npy")
    write_npy(actor_dir / "shots/rom_01/vertices.npy", v[:4])
    [p] = check_actor(actor_dir)
    assert (p.code, p.file, p.shot, p.frame) == ("frame_count_mismatch", "shots/rom_01/vertices.npy", "rom_01", 4)
    assert "4 vertex frames but 6 image frames" in p.message


def test_vertex_count_and_non_finite(actor_dir):
    v = np.load(actor_dir / "shots/facs_01/vertices.npy")
    write_npy(actor_dir / "shots/facs_01/vertices.npy", v[:, :-3])
    v = np.load(actor_dir / "shots/pangram_01/vertices.npy").copy()
    v[3, 7, 1] = np.nan
    v[5, 0, 0] = np.inf
    write_npy(actor_dir / "shots/pangram_01/vertices.npy", v)
    problems = {p.code: p for p in check_actor(actor_dir)}
    assert problems.keys() == {"vertex_count_mismatch", "non_finite"}
    assert problems["vertex_count_mismatch"].shot == "facs_01"
    assert "117 vertices per frame, but the template mesh.obj has 120" in problems["vertex_count_mismatch"].message
    bad = problems["non_finite"]
    assert (bad.shot, bad.frame, bad.file) == ("pangram_01", 3, "shots/pangram_01/vertices.npy")
    assert "2 frame(s)" in bad.message


def test_noise_free_truth_is_optional_and_checked_when_present(actor_dir):
    v = np.load(actor_dir / "shots/rom_01/vertices.npy")
    write_npy(actor_dir / "shots/rom_01/vertices_clean.npy", v)
    shot = load_actor(actor_dir).shot("rom_01")
    np.testing.assert_array_equal(shot.vertices_clean(), v)
    assert load_actor(actor_dir).shot("facs_01").vertices_clean() is None  # optional
    write_npy(actor_dir / "shots/rom_01/vertices_clean.npy", v[:5])
    bad = v[:, :-1].copy()
    write_npy(actor_dir / "shots/facs_01/vertices_clean.npy", bad)
    problems = {p.shot: p for p in check_actor(actor_dir)}
    assert problems["rom_01"].code == "frame_count_mismatch"
    assert problems["rom_01"].file == "shots/rom_01/vertices_clean.npy"
    assert "5 frames of noise-free vertices but 6 tracked frames" in problems["rom_01"].message
    assert problems["facs_01"].code == "vertex_count_mismatch"


@pytest.mark.parametrize("decode", ["all", "ends"])
def test_truncated_and_unreadable_video(actor_dir, decode):
    data = (actor_dir / "shots/scene_01/video.mkv").read_bytes()
    (actor_dir / "shots/scene_01/video.mkv").write_bytes(data[: len(data) * 2 // 3])
    (actor_dir / "shots/rom_01/video.mkv").write_bytes(b"\x00garbage" * 64)
    problems = {p.code: p for p in check_actor(actor_dir, decode=decode)}
    assert problems.keys() == {"truncated_video", "unreadable_video"}
    cut = problems["truncated_video"]
    assert (cut.file, cut.shot) == ("shots/scene_01/video.mkv", "scene_01")
    assert 0 < cut.frame < 8
    assert problems["unreadable_video"].file == "shots/rom_01/video.mkv"


def test_actor_toml_problems(actor_dir):
    toml = actor_dir / "actor.toml"
    _edit(toml, 'units = "cm"\n', "")
    _edit(toml, "crop = [8, 4, 48, 36]", "crop = [30, 4, 48, 36]")
    problems = check_actor(actor_dir)
    assert _codes(problems) == ["crop_outside", "units_missing"]
    crop = next(p for p in problems if p.code == "crop_outside")
    assert (crop.file, crop.field) == ("actor.toml", "crop")
    assert "outside the 64x48 source frame" in crop.message
    _edit(toml, "name =", 'units = "mm"\nname =')
    assert "bad_units" in _codes(check_actor(actor_dir))


def test_shot_toml_problems_and_no_val(actor_dir):
    _edit(actor_dir / "shots/scene_02/shot.toml", 'kind = "in_character"', 'kind = "dialogue"')
    _edit(actor_dir / "shots/rom_01/shot.toml", 'split = "train"', 'split = "test"')
    problems = check_actor(actor_dir)
    # the only val shot is now invalid, so no validation shot remains
    assert _codes(problems) == ["no_val_shot", "unknown_kind", "unknown_split"]
    kind = next(p for p in problems if p.code == "unknown_kind")
    assert (kind.file, kind.shot, kind.field) == ("shots/scene_02/shot.toml", "scene_02", "kind")
    assert "expected one of rom, facs, pangram, in_character" in kind.message


def test_declared_frame_count_disagrees(actor_dir):
    _edit(actor_dir / "shots/scene_01/shot.toml", "frame_count = 8", "frame_count = 9")
    [p] = check_actor(actor_dir)
    assert (p.code, p.file, p.field) == ("frame_count_mismatch", "shots/scene_01/shot.toml", "frame_count")
    assert "says 9 frames but shots/scene_01/video.mkv holds 8" in p.message


def test_duplicate_shot_names(actor_dir):
    _edit(actor_dir / "shots/scene_01/shot.toml", "kind =", 'name = "Facs_01"\nkind =')
    [p] = check_actor(actor_dir)
    assert (p.code, p.file, p.field) == ("duplicate_shot", "shots/scene_01/shot.toml", "name")
    assert "also used by shots/facs_01/" in p.message
    (actor_dir / "shots/facs_01/vertices.npy").unlink()  # a broken shot still claims its name
    assert _codes(check_actor(actor_dir)) == ["duplicate_shot", "missing_file"]


def test_missing_files_and_bad_toml(actor_dir):
    (actor_dir / "mesh.obj").unlink()
    (actor_dir / "shots/rom_01/video.mkv").unlink()
    (actor_dir / "shots/facs_01/vertices.npy").unlink()
    (actor_dir / "shots/pangram_01/shot.toml").write_text("kind = 'rom\n")
    (actor_dir / "shots/scene_01/shot.toml").unlink()
    problems = check_actor(actor_dir)
    # every training shot is broken, so none usable remains: reported too
    assert _codes(problems) == [
        "bad_toml",
        "missing_file",
        "missing_file",
        "missing_file",
        "missing_file",
        "no_train_shot",
    ]
    files = {p.file for p in problems if p.code != "no_train_shot"}
    assert files == {
        "mesh.obj",
        "shots/rom_01/",
        "shots/facs_01/",
        "shots/pangram_01/shot.toml",
        "shots/scene_01/shot.toml",
    }
    (actor_dir / "actor.toml").write_text("name = \n")
    assert any(p.file == "actor.toml" and p.code == "bad_toml" for p in check_actor(actor_dir))
    (actor_dir / "actor.toml").unlink()
    assert any(p.file == "actor.toml" and p.code == "missing_file" for p in check_actor(actor_dir))


def test_every_problem_at_once_and_load_actor_lists_them(actor_dir):
    _edit(actor_dir / "actor.toml", 'units = "cm"\n', "")
    _edit(actor_dir / "shots/scene_02/shot.toml", 'split = "val"', 'split = "train"')
    write_npy(actor_dir / "shots/rom_01/vertices.npy", np.load(actor_dir / "shots/rom_01/vertices.npy")[:2])
    (actor_dir / "shots/facs_01/vertices.npy").unlink()
    problems = check_actor(actor_dir, decode="ends")
    assert _codes(problems) == ["frame_count_mismatch", "missing_file", "no_val_shot", "units_missing"]
    with pytest.raises(ActorDirError) as info:
        load_actor(actor_dir)
    assert info.value.problems == problems
    text = str(info.value)
    assert "4 problem(s)" in text
    assert "shots/rom_01/vertices.npy, shot rom_01, frame 2:" in text
    assert "actor.toml, field units: units missing" in text


def test_template_and_leftover_partial_shot(actor_dir):
    mesh = (actor_dir / "mesh.obj").read_text()
    (actor_dir / "mesh.obj").write_text(mesh.replace("v ", "v 0.001*", 1))
    (actor_dir / "shots/rom_01.partial").mkdir()
    problems = check_actor(actor_dir)
    assert "incomplete_shot" in _codes(problems) and "bad_mesh" in _codes(problems)
    assert any(p.file == "mesh.obj" and "line" in p.message for p in problems)


def test_template_in_metres_is_flagged(actor_dir):
    mesh = tiny_template()
    mesh.vertices[:] /= 100.0
    from formats.mesh import write_obj

    write_obj(actor_dir / "mesh.obj", mesh)
    for name, *_ in SHOTS:  # keep the shots consistent so only the unit problem remains
        v = np.load(actor_dir / f"shots/{name}/vertices.npy") / 100.0
        write_npy(actor_dir / f"shots/{name}/vertices.npy", v.astype(np.float32))
    [p] = check_actor(actor_dir)
    assert (p.code, p.file) == ("bad_units", "mesh.obj")


def test_alternative_formats_pc2_obj_sequence_and_image_frames(actor_dir):
    template = tiny_template()
    rom = actor_dir / "shots/rom_01"
    v = np.load(rom / "vertices.npy")
    (rom / "vertices.npy").unlink()
    write_pc2(rom / "vertices.pc2", v, sample_rate=1.0)
    with load_actor(actor_dir).shot("rom_01").open_frames() as src:
        images = list(src.iter())
    (rom / "video.mkv").unlink()
    (rom / "frames").mkdir()
    for i, image in enumerate(images):
        cv2.imwrite(str(rom / "frames" / f"{i + 1:06d}.png"), image)  # numbered from 1, as many studios do
    facs = actor_dir / "shots/facs_01"
    fv = np.load(facs / "vertices.npy")
    (facs / "vertices.npy").unlink()
    write_obj_sequence(facs / "meshes", fv, template)
    assert check_actor(actor_dir) == []
    actor = load_actor(actor_dir)
    assert np.array_equal(actor.shot("rom_01").vertices(), v)
    assert np.array_equal(actor.shot("facs_01").vertices(), fv)
    with actor.shot("rom_01").open_frames() as src:
        assert all(np.array_equal(a, b) for a, b in zip(src.iter(), images, strict=True))
    (rom / "frames" / "000003.png").unlink()
    [p] = check_actor(actor_dir)
    assert p.code == "frame_numbering" and "first missing 000003" in p.message
    (rom / "frames" / "000003.png").write_bytes(b"")
    write_npy(rom / "vertices.npy", v)
    problems = {p.code: p for p in check_actor(actor_dir)}
    assert problems.keys() == {"ambiguous", "unreadable_frame"}
    assert (problems["unreadable_frame"].file, problems["unreadable_frame"].frame) == (
        "shots/rom_01/frames/000003.png",
        2,
    )


def test_cli_check_exit_status_and_report(actor_dir, tmp_path):
    runner = CliRunner()
    ok = runner.invoke(check, [str(actor_dir), "--no-progress"])
    assert ok.exit_code == 0, ok.output
    assert "OK, actor 'tiny'" in ok.output and "4 train (26 frames), 1 val (6 frames)" in ok.output
    _edit(actor_dir / "actor.toml", 'units = "cm"\n', "")
    (actor_dir / "shots/rom_01/vertices.npy").unlink()
    bad = runner.invoke(check, [str(actor_dir), "--no-progress"])
    assert bad.exit_code == 1
    assert "2 problem(s)" in bad.output
    assert (
        "actor.toml, field units" in bad.output and "shots/rom_01/, shot rom_01: missing tracked vertices" in bad.output
    )
    import json

    as_json = runner.invoke(check, [str(actor_dir), "--no-progress", "--json", "-"])
    assert as_json.exit_code == 1
    report = json.loads(as_json.output)
    assert report["ok"] is False
    assert {(p["code"], p["file"], p["field"]) for p in report["problems"]} == {
        ("units_missing", "actor.toml", "units"),
        ("missing_file", "shots/rom_01/", None),
    }
    config = tmp_path / "check.toml"
    config.write_text('decode = "none"\nprogress = false\n')
    assert runner.invoke(check, [str(actor_dir), "--config", str(config)]).exit_code == 1
    config.write_text("colour = 1\n")
    assert "unknown key 'colour'" in runner.invoke(check, [str(actor_dir), "--config", str(config)]).output


def test_cli_contact_sheet(actor_dir, tmp_path):
    out = tmp_path / "sheet.png"
    result = CliRunner().invoke(
        contact_sheet,
        [str(actor_dir), "--out", str(out), "--per-kind", "2", "--input-hw", "24x32", "--thumb-height", "96"],
    )
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(out))
    assert sheet is not None
    # four kinds, each a labelled row of 96 px thumbnails
    assert sheet.shape[0] >= 4 * 96 and sheet.shape[1] >= 2 * (128 + 128)
    assert sheet.std() > 20  # noise frames are shown, not a blank canvas


def test_vertex_notes_find_pops_and_drift(actor_dir):
    from trainer.actordir.sanity import vertex_notes

    assert vertex_notes(load_actor(actor_dir)) == []
    v = np.load(actor_dir / "shots/scene_01/vertices.npy").copy()
    v[5, 17] += np.float32([0, 3.0, 0])  # one vertex pops 3 cm for one frame
    write_npy(actor_dir / "shots/scene_01/vertices.npy", v)
    v = np.load(actor_dir / "shots/facs_01/vertices.npy") + np.float32([0, 0, 10.0])  # not stabilised / other origin
    write_npy(actor_dir / "shots/facs_01/vertices.npy", v)
    notes = {n.code: n for n in vertex_notes(load_actor(actor_dir))}
    assert notes.keys() == {"note_pop", "note_drift"}
    assert (notes["note_pop"].shot, notes["note_pop"].frame) == ("scene_01", 5)
    assert "2 tracking pop(s)" in notes["note_pop"].message  # into the pop and back out of it
    assert notes["note_drift"].shot == "facs_01" and "is 10." in notes["note_drift"].message
    result = CliRunner().invoke(check, [str(actor_dir), "--no-progress"])
    assert result.exit_code == 0 and "2 note(s)" in result.output


def test_checksums_catch_damage_that_decoders_accept(checksummed_actor_dir):
    import tomllib

    actor_dir = checksummed_actor_dir
    assert check_actor(actor_dir) == []
    shot_toml = tomllib.loads((actor_dir / "shots/scene_01/shot.toml").read_text())
    assert set(shot_toml["sha256"]) == {"video.mkv", "vertices.npy"}
    video = actor_dir / "shots/scene_01/video.mkv"
    data = bytearray(video.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside the coded frames
    video.write_bytes(bytes(data))
    problems = check_actor(actor_dir)
    # the decoder's own report (a slice CRC mismatch, formats.media.verify_decoding) and the digest both see it
    assert [(p.code, p.file, p.field) for p in problems] == [
        ("truncated_video", "shots/scene_01/video.mkv", None),
        ("checksum_mismatch", "shots/scene_01/video.mkv", "sha256.video.mkv"),
    ]
    assert check_actor(actor_dir, decode="ends") == []  # hashing is part of the thorough check only
