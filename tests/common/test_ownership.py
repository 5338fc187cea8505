"""Owned outputs: the ledger's claims, whole-file and prefix checks, input identity, and the lock between real
processes; names from files made safe as path parts."""

import json
import os
import select
import subprocess
import sys
from pathlib import Path

import pytest

from common.errors import ExitCode, OutputConflict
from common.names import MAX_NAME_BYTES, safe_name
from common.ownership import (
    LEDGER_NAME,
    LOCK_NAME,
    FileRecord,
    LedgerError,
    OutputLock,
    OutputRecord,
    claim_output,
    input_identity,
)

REPO = Path(__file__).resolve().parents[2]


def record(model="a" * 64, **options):
    return OutputRecord("solver-node batch", model_sha256=model, actor="tiny", input_digest="b" * 64, options=options)


def test_claim_new_resume_complete_and_conflict(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    claim = claim_output(out, "shot", record(batch=4))
    assert claim.status == "new"
    claim.begin()
    data = out / "shot.bin"
    data.write_bytes(b"H" * 8 + b"x" * 30)
    import hashlib

    claim.checkpoint(3, hashlib.sha256(b"x" * 30).hexdigest())
    again = claim_output(out, "shot", record(batch=4))
    assert again.status == "resume" and again.previous.frames == 3
    assert again.verify_prefix(data, 8, 10)
    data.write_bytes(b"H" * 8 + b"x" * 15 + b"y" * 15)  # a frame inside the checkpoint changed
    assert not again.verify_prefix(data, 8, 10)
    data.write_bytes(b"H" * 8 + b"x" * 25)  # shorter than the checkpoint
    assert not again.verify_prefix(data, 8, 10)

    data.write_bytes(b"H" * 8 + b"x" * 30)
    again.complete([FileRecord.of(out, data, frames=3)], frames=3)
    done = claim_output(out, "shot", record(batch=4))
    assert done.status == "complete" and done.verify_complete(lambda p: (p.stat().st_size - 8) // 10) == []
    with open(data, "r+b") as fh:
        fh.truncate(28)
    problems = done.verify_complete(lambda p: (p.stat().st_size - 8) // 10)
    assert problems and "28 bytes, 38 when it was finished" in problems[0]
    data.write_bytes(b"H" * 8 + b"x" * 29 + b"z")  # same size, one byte flipped
    assert "sha256" in done.verify_complete()[0]

    with pytest.raises(OutputConflict) as error:
        claim_output(out, "shot", record(model="c" * 64, batch=4))
    message = str(error.value)
    assert "aaaaaaaaaaaa" in message and "cccccccccccc" in message and "--overwrite" in message
    assert error.value.exit_code == ExitCode.CONFLICT
    with pytest.raises(OutputConflict, match=r"options \{batch=4\} vs \{batch=8\}"):
        claim_output(out, "shot", record(batch=8))
    assert claim_output(out, "shot", record(model="c" * 64), overwrite=True).status == "new"


def test_files_without_a_record_are_not_trusted_nor_replaced(tmp_path):
    (tmp_path / "shot.pc2").write_bytes(b"old")
    with pytest.raises(OutputConflict, match=r"shot.pc2 already there with no record .* --overwrite"):
        claim_output(tmp_path, "shot", record(), paths=[tmp_path / "shot.pc2"])
    assert claim_output(tmp_path, "shot", record(), paths=[tmp_path / "shot.pc2"], overwrite=True).status == "new"


def test_a_damaged_ledger_is_named(tmp_path):
    (tmp_path / LEDGER_NAME).write_text('{"version": 1, "outputs": {"x": {"record": 5}}}')
    with pytest.raises(LedgerError, match=LEDGER_NAME):
        claim_output(tmp_path, "x", record())


def test_input_identity_changes_with_content_and_samples_large_files(tmp_path):
    big = tmp_path / "take.mov"
    big.write_bytes(os.urandom(5 << 20))
    first = input_identity(big)
    assert input_identity(big) == first
    with open(big, "r+b") as fh:  # the last block is always sampled
        fh.seek(-1, os.SEEK_END)
        fh.write(b"\0" if fh.read(1) != b"\0" else b"\1")
    assert input_identity(big) != first
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(5):
        (frames / f"{i:06d}.png").write_bytes(bytes([i]) * 100)
    seq = input_identity(frames)
    (frames / "000002.png").write_bytes(b"\7" * 100)
    assert input_identity(frames) != seq


HOLDER = """
import sys
from common.ownership import OutputLock
lock = OutputLock(sys.argv[1], "holder test").acquire()
print("locked", flush=True)
sys.stdin.readline()
{release}
"""


def start_holder(directory, release=True):
    code = HOLDER.format(release="lock.release()" if release else "import os; os._exit(0)")
    process = subprocess.Popen(
        [sys.executable, "-c", code, str(directory)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready, _, _ = select.select([process.stdout], [], [], 30)
    assert ready and process.stdout.readline().strip() == "locked", process.stderr.read()
    return process


def test_a_second_writer_process_is_refused_naming_the_owner(tmp_path):
    holder = start_holder(tmp_path / "out")
    try:
        with pytest.raises(OutputConflict) as error:
            OutputLock(tmp_path / "out", "test").acquire()
        assert f"pid {holder.pid} on host" in str(error.value) and "holder test" in str(error.value)
    finally:
        holder.communicate("\n", timeout=30)
    assert not (tmp_path / "out" / LOCK_NAME).exists()  # released cleanly: nothing left behind
    with OutputLock(tmp_path / "out", "test"):
        pass


def test_a_lock_left_by_a_dead_process_is_taken_over(tmp_path, caplog):
    holder = start_holder(tmp_path / "out", release=False)  # exits without releasing: the file stays
    holder.communicate("\n", timeout=30)
    assert (tmp_path / "out" / LOCK_NAME).exists()
    with OutputLock(tmp_path / "out", "test") as lock:
        assert lock.took_over["pid"] == holder.pid
        assert json.loads((tmp_path / "out" / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert f"taking over the lock left by pid {holder.pid}" in caplog.text and "not running any more" in caplog.text


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("Anna Lee", "Anna Lee"),
        ("../../escaped_actor", "escaped_actor"),
        ("a/b\\c", "a_b_c"),
        ("..", None),
        ("line\nbreak\x1b[31m", "line_break_[31m"),
        ("CON", "CON_"),
        ("akt\u00f6r-\u9854", "akt\u00f6r-\u9854"),
    ],
)
def test_safe_names(name, expected):
    safe = safe_name(name)
    if expected is not None:
        assert safe == expected
    assert safe and "/" not in safe and "\\" not in safe and not safe.startswith(".") and ".." not in safe


def test_long_names_are_cut_by_bytes_and_stay_distinct():
    long_a, long_b = "\u00e9" * 300, "\u00e9" * 299 + "x"
    a, b = safe_name(long_a), safe_name(long_b)
    assert len(a.encode()) <= MAX_NAME_BYTES and len(b.encode()) <= MAX_NAME_BYTES
    assert a != b and a.startswith("\u00e9" * 40)
