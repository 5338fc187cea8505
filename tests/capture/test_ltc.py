"""LTC from the set: libltc-encoded WAVs at 24, 25, 29.97 DF and 30 fps decode frame-exactly (the table is
printed), the capture node's clock locks to incoming code and reports drift, and a real capture node
stamps a take's frames with the code of a WAV it plays as a sync box would."""

import numpy as np
import pytest

from capture_node.ltc import LtcClock, LtcDecoder, LtcError, decode_wav, encode_ltc, read_wav, write_ltc_wav
from capture_node.takelog import read_day
from formats.take import TakeReader
from protocol import Timecode
from protocol.record_client import RecordClient
from tests.capture.test_day_takes import capture_node, control_endpoint
from tests.waiting import wait_until

SAMPLE_RATE = 48000
# (rate, start): each run crosses a boundary of its kind: midnight, a drop-frame minute, a tenth minute.
CASES = [
    ((24, 1), "00:59:59:00"),
    ((25, 1), "23:59:58:00"),
    ((30000, 1001), "00:08:59;00"),
    ((30, 1), "12:34:56:00"),
]
FRAMES = 2000  # 29.97 DF from 00:08:59;00 passes 00:09:00;02 (two dropped) and 00:10:00;00 (none dropped)


def expected(start: Timecode, n: int) -> list[Timecode]:
    first = start.to_frame_count()
    return [Timecode.from_frame_count(first + i, start.rate_num, start.rate_den, start.drop_frame) for i in range(n)]


def test_ltc_wavs_decode_frame_exactly(tmp_path):
    table = []
    for rate, text in CASES:
        start = Timecode.parse(text, *rate)
        wav = write_ltc_wav(tmp_path / f"ltc_{rate[0]}_{rate[1]}.wav", start, FRAMES, SAMPLE_RATE)
        decoded = decode_wav(wav, rate)  # drop-frame read from the code's own flag
        want = expected(start, FRAMES)
        exact = sum(got == tc for (got, _, _), tc in zip(decoded, want, strict=False))
        table.append(
            (
                f"{float(rate[0] / rate[1]):.3f}".rstrip("0").rstrip(".") + (" DF" if start.drop_frame else ""),
                FRAMES,
                len(decoded),
                exact,
            )
        )
        assert len(decoded) == FRAMES and exact == FRAMES, (rate, decoded[:3], want[:3])
        # each frame lies where it was written: samples_per_frame apart, in order
        starts = np.array([first for _, first, _ in decoded])
        spf = SAMPLE_RATE * rate[1] / rate[0]
        assert np.all(np.abs(np.diff(starts) - spf) <= 2)
    print("\nrate      frames  decoded  exact")
    for name, frames, decoded, exact in table:
        print(f"{name:8s}  {frames:6d}  {decoded:7d}  {exact:5d}")
    df = [str(tc) for (tc, _, _) in decode_wav(tmp_path / "ltc_30000_1001.wav", (30000, 1001))]
    assert df[df.index("00:08:59;29") + 1] == "00:09:00;02", "frames 00 and 01 are dropped at minute 9"
    assert df[df.index("00:09:59;29") + 1] == "00:10:00;00", "but not at minute 10"


def test_16_bit_audio_and_a_noisy_level_decode_too(tmp_path):
    start = Timecode.parse("01:00:00:00", 25, 1)
    samples = encode_ltc(start, 100, SAMPLE_RATE).astype(np.int16) - 128
    rng = np.random.default_rng(0)
    pcm = (samples * 60 + rng.normal(0, 400, samples.shape)).astype(np.int16)  # ~ -12 dBFS with hiss
    decoder = LtcDecoder(SAMPLE_RATE / 25, (25, 1), False)
    decoded = []
    for begin in range(0, len(pcm), 4800):  # the decoder queues 64 frames: read as the audio comes
        decoder.write(pcm[begin : begin + 4800])
        decoded += [tc for tc, _, _ in decoder.read()]
    assert decoded == expected(start, 100)


def test_clock_locks_to_the_code_and_reports_drift(tmp_path):
    """The audio arrives 500 ppm faster than the host clock thinks a second is: timecodes follow the code."""
    rate = (25, 1)
    start = Timecode.parse("10:00:00:00", *rate)
    samples = encode_ltc(start, 500, SAMPLE_RATE)
    clock = LtcClock(rate)
    decoder = LtcDecoder(SAMPLE_RATE / 25, rate, False)
    host_per_sample_ns = 1e9 / SAMPLE_RATE / (1 + 500e-6)
    t0 = 5_000_000_000
    assert clock.timecode(t0) is None  # nothing heard yet
    for begin in range(0, len(samples), 480):
        chunk = samples[begin : begin + 480]
        decoder.write(chunk)
        for tc, _, last in decoder.read():
            clock.heard(tc, t0 + int((last + 1) * host_per_sample_ns))
        end_ns = t0 + int((begin + len(chunk)) * host_per_sample_ns)
        # a video frame captured now carries the code of the LTC frame being sent now
        heard = clock.timecode(end_ns)
        if heard is not None:
            sent = start.to_frame_count() + int((begin + len(chunk)) / (SAMPLE_RATE / 25))
            assert abs(heard.to_frame_count() - sent) <= 1
    assert 450 <= clock.drift_ppm() <= 550
    assert clock.discontinuities == 0
    later = Timecode.parse("11:00:00:00", *rate)  # the sync box was reset: a jump, re-locked at once
    clock.heard(later, end_ns + 40_000_000)
    after = Timecode.from_frame_count(later.to_frame_count() + 1, *rate)  # the period after the one just heard
    assert clock.discontinuities == 1 and clock.timecode(end_ns + 40_000_000) == after


def test_bad_ltc_inputs_are_named(tmp_path):
    not_wav = tmp_path / "notes.txt"
    not_wav.write_text("hello")
    with pytest.raises(LtcError, match="notes.txt: not a PCM WAV"):
        read_wav(not_wav)
    silence = tmp_path / "silence.wav"
    import wave

    with wave.open(str(silence), "wb") as wav:
        wav.setnchannels(1)
        wav.setsampwidth(2)
        wav.setframerate(SAMPLE_RATE)
        wav.writeframes(b"\0\0" * SAMPLE_RATE)
    with pytest.raises(LtcError, match="silence.wav: no LTC found in 1.0 s"):
        decode_wav(silence, (25, 1))


def test_a_capture_node_stamps_a_take_with_the_sync_box_code(tmp_path):
    rate = (30, 1)
    start = Timecode.parse("14:00:00:00", *rate)
    wav = write_ltc_wav(tmp_path / "syncbox.wav", start, 30 * 40, SAMPLE_RATE)
    day = tmp_path / "day"
    node = capture_node(tmp_path, day, timecode=["--timecode", "ltc", "--ltc", str(wav), "--tc-rate", "30"])
    client = RecordClient(control_endpoint(node), timeout_ms=20_000)
    try:
        wait_until(lambda: "LTC locked" in node.log_path.read_text(), 30, what="the LTC lock")
        wait_until(lambda: client.start("LTC").accepted, 30, what="a take to start")
        wait_until(lambda: client.state().frames >= 30, 30, what="30 frames")
        reply = client.stop()
    finally:
        client.close()
        node.stop()
    frames = [f.header.timecode for f in TakeReader(day / reply.directory)]
    counts = [tc.to_frame_count() for tc in frames]
    first = start.to_frame_count()
    assert first <= counts[0] < first + 30 * 40, "stamped with the code, not the host's time of day"
    steps = np.diff(counts)
    assert np.all(steps >= 0) and np.all(steps <= 2) and abs((counts[-1] - counts[0]) - (len(counts) - 1)) <= 2
    (row,) = read_day(day)
    assert row.tc_start == str(frames[0]) and row.tc_end == str(frames[-1])
