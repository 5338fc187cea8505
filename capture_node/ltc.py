"""Timecode from the set: SMPTE LTC (linear timecode, the audio signal of a sync box or the audio recorder)
decoded by libltc (Debian's libltc11, through ctypes), from a WAV file or a live audio input.

    frames = decode_wav("ltc.wav")                       # [(Timecode, first sample, last sample), ...]
    write_ltc_wav("ltc.wav", Timecode.parse("01:00:00;00", 30000, 1001), seconds=10)   # a generator for tests
    clock = LtcClock((30000, 1001), drop_frame=True)     # the capture node's lock to incoming code
    reader = LtcReader(clock, "ltc.wav")                 # or "audio:" / "audio:DEVICE" (sounddevice)
    clock.timecode(t_capture_ns)                         # a frame's timecode from the last code heard

The capture node's frames are timed by the host's monotonic clock; LTC arrives as audio. LtcClock keeps
the last decoded frame and the host time its last sample arrived, and counts on from it at the nominal
rate, so every video frame gets the code the sync box was showing when it was captured, re-locked on every
LTC frame. It also compares how fast the code advances against the host clock: the drift (ppm) says
whether the head-cam and the sync box agree on what a second is (a camera not genlocked drifts).
Must never block the capture loop: decoding runs on the reader's thread, timecode() only reads.
"""

import ctypes
import ctypes.util
import threading
import time
import wave
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from common.errors import FacecapError
from protocol import Timecode
from protocol.errors import ProtocolError

LIBRARY_NAMES = ("ltc", "libltc.so.11")
LTC_TV_525_60, LTC_TV_625_50, LTC_TV_1125_60, LTC_TV_FILM_24 = range(4)
LTC_SYNC_WORD = 0xBFFC
RESYNC_AFTER_S = 2.0  # a gap in the code longer than this is not counted across: the clock waits to re-lock


class LtcError(FacecapError):
    """LTC cannot be read: the library is missing, the input is not audio, or no code was found in it."""


class _SMPTETimecode(ctypes.Structure):
    _fields_ = [
        ("timezone", ctypes.c_char * 6),
        ("years", ctypes.c_ubyte),
        ("months", ctypes.c_ubyte),
        ("days", ctypes.c_ubyte),
        ("hours", ctypes.c_ubyte),
        ("mins", ctypes.c_ubyte),
        ("secs", ctypes.c_ubyte),
        ("frame", ctypes.c_ubyte),
    ]


class _LTCFrameExt(ctypes.Structure):
    # LTCFrame is 80 bits of unsigned-int bit fields (12 bytes with padding), bits in transmission order.
    _fields_ = [
        ("ltc", ctypes.c_ubyte * 12),
        ("off_start", ctypes.c_longlong),
        ("off_end", ctypes.c_longlong),
        ("reverse", ctypes.c_int),
        ("biphase_tics", ctypes.c_float * 80),
        ("sample_min", ctypes.c_ubyte),
        ("sample_max", ctypes.c_ubyte),
        ("volume", ctypes.c_double),
    ]


_lib = None


def library() -> ctypes.CDLL:
    global _lib
    if _lib is None:
        path = ctypes.util.find_library("ltc")
        for name in (path, *LIBRARY_NAMES):
            if not name:
                continue
            try:
                lib = ctypes.CDLL(name)
                break
            except OSError:
                continue
        else:
            raise LtcError("libltc not found: install Debian's libltc11 (scripts/setup.sh does) to read LTC")
        vp, size, off = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_longlong
        lib.ltc_decoder_create.restype = vp
        lib.ltc_decoder_create.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.ltc_decoder_free.argtypes = [vp]
        lib.ltc_decoder_write.argtypes = [vp, ctypes.POINTER(ctypes.c_ubyte), size, off]
        lib.ltc_decoder_write_s16.argtypes = [vp, ctypes.POINTER(ctypes.c_short), size, off]
        lib.ltc_decoder_write_float.argtypes = [vp, ctypes.POINTER(ctypes.c_float), size, off]
        lib.ltc_decoder_read.argtypes = [vp, ctypes.POINTER(_LTCFrameExt)]
        lib.ltc_frame_to_time.argtypes = [ctypes.POINTER(_SMPTETimecode), ctypes.c_void_p, ctypes.c_int]
        lib.ltc_encoder_create.restype = vp
        lib.ltc_encoder_create.argtypes = [ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_int]
        lib.ltc_encoder_free.argtypes = [vp]
        lib.ltc_encoder_set_timecode.argtypes = [vp, ctypes.POINTER(_SMPTETimecode)]
        lib.ltc_encoder_set_volume.argtypes = [vp, ctypes.c_double]
        lib.ltc_encoder_encode_frame.argtypes = [vp]
        lib.ltc_encoder_inc_timecode.argtypes = [vp]
        lib.ltc_encoder_get_buffersize.restype = size
        lib.ltc_encoder_get_buffersize.argtypes = [vp]
        lib.ltc_encoder_copy_buffer.argtypes = [vp, ctypes.POINTER(ctypes.c_ubyte)]
        _lib = lib
    return _lib


def _standard(rate: Fraction) -> int:
    nominal = round(rate)
    if nominal == 25:
        return LTC_TV_625_50
    if nominal == 24:
        return LTC_TV_FILM_24
    return LTC_TV_525_60 if rate.denominator == 1001 else LTC_TV_1125_60


# --- decoding --------------------------------------------------------------------------------------


class LtcDecoder:
    """libltc's decoder: feed audio samples (u8, s16 or float mono) in order, read the frames found."""

    def __init__(self, samples_per_frame: float, rate: tuple[int, int] | None = None, drop_frame: bool | None = None):
        self.lib = library()
        self.rate = rate  # the timecode rate frames are reported at (LTC itself carries only the df bit)
        self.drop_frame = drop_frame  # None: from the frames' drop-frame bit
        self._decoder = self.lib.ltc_decoder_create(int(round(samples_per_frame)), 64)
        self.position = 0  # samples written so far
        self.invalid = 0  # frames whose code does not exist at the rate given

    def write(self, samples: np.ndarray) -> None:
        samples = np.ascontiguousarray(samples)
        n = len(samples)
        if samples.dtype == np.uint8:
            self.lib.ltc_decoder_write(
                self._decoder, samples.ctypes.data_as(ctypes.POINTER(ctypes.c_ubyte)), n, self.position
            )
        elif samples.dtype == np.int16:
            self.lib.ltc_decoder_write_s16(
                self._decoder, samples.ctypes.data_as(ctypes.POINTER(ctypes.c_short)), n, self.position
            )
        else:
            samples = samples.astype(np.float32)
            self.lib.ltc_decoder_write_float(
                self._decoder, samples.ctypes.data_as(ctypes.POINTER(ctypes.c_float)), n, self.position
            )
        self.position += n

    def read(self) -> list[tuple[Timecode, int, int]]:
        """Frames decoded so far: (timecode, first sample, last sample) in stream order."""
        found = []
        frame = _LTCFrameExt()
        stime = _SMPTETimecode()
        while self.lib.ltc_decoder_read(self._decoder, ctypes.byref(frame)):
            bits = bytes(frame.ltc[:10])
            if int.from_bytes(bits[8:10], "little") != LTC_SYNC_WORD:
                continue
            self.lib.ltc_frame_to_time(ctypes.byref(stime), ctypes.addressof(frame), 0)
            drop = bool(bits[1] & 0x04) if self.drop_frame is None else self.drop_frame  # bit 10: drop-frame flag
            rate = self.rate or ((30000, 1001) if drop else (30, 1))
            try:
                tc = Timecode(stime.hours, stime.mins, stime.secs, stime.frame, *rate, drop)
            except ProtocolError:  # a code that cannot exist at this rate (a garbled frame): not a frame
                self.invalid += 1
                continue
            found.append((tc, int(frame.off_start), int(frame.off_end)))
        return found

    def close(self) -> None:
        if self._decoder:
            self.lib.ltc_decoder_free(self._decoder)
            self._decoder = None

    def __del__(self):
        self.close()


def read_wav(path) -> tuple[np.ndarray, int]:
    """(mono samples as uint8 or int16, sample rate) of a PCM WAV; the first channel of a multichannel one."""
    path = Path(path)
    try:
        with wave.open(str(path), "rb") as wav:
            width, channels, sample_rate = wav.getsampwidth(), wav.getnchannels(), wav.getframerate()
            data = wav.readframes(wav.getnframes())
    except (wave.Error, EOFError) as error:
        raise LtcError(f"{path}: not a PCM WAV file ({error})") from None
    except FileNotFoundError:
        raise LtcError(f"{path}: no such file") from None
    if width not in (1, 2):
        raise LtcError(f"{path}: {8 * width}-bit samples; expected 8- or 16-bit PCM")
    samples = np.frombuffer(data, np.uint8 if width == 1 else "<i2").reshape(-1, channels)[:, 0]
    return samples, sample_rate


def decode_wav(path, rate: tuple[int, int], drop_frame: bool | None = None) -> list[tuple[Timecode, int, int]]:
    """Every LTC frame of a WAV file: (timecode, first sample, last sample)."""
    samples, sample_rate = read_wav(path)
    decoder = LtcDecoder(sample_rate * Fraction(*rate).denominator / Fraction(*rate).numerator, rate, drop_frame)
    try:
        found = []
        for start in range(0, len(samples), 4096):
            decoder.write(samples[start : start + 4096])
            found += decoder.read()
    finally:
        decoder.close()
    if not found:
        raise LtcError(f"{path}: no LTC found in {len(samples) / sample_rate:.1f} s of audio")
    return found


# --- encoding (test signals, a sync box for rehearsals) --------------------------------------------


def encode_ltc(start: Timecode, frames: int, sample_rate: int = 48000, volume_dbfs: float = -6.0) -> np.ndarray:
    """`frames` LTC frames from `start` as 8-bit unsigned mono samples (libltc's encoder)."""
    lib = library()
    rate = start.rate
    encoder = lib.ltc_encoder_create(float(sample_rate), float(rate), _standard(rate), 0)
    if not encoder:
        raise LtcError(f"libltc cannot encode {float(rate):g} fps at {sample_rate} Hz")
    try:
        lib.ltc_encoder_set_volume(encoder, volume_dbfs)
        stime = _SMPTETimecode(b"+0000", 0, 1, 1, start.hours, start.minutes, start.seconds, start.frames)
        lib.ltc_encoder_set_timecode(encoder, ctypes.byref(stime))
        buffer = (ctypes.c_ubyte * lib.ltc_encoder_get_buffersize(encoder))()
        chunks = []
        for _ in range(frames):
            lib.ltc_encoder_encode_frame(encoder)
            n = lib.ltc_encoder_copy_buffer(encoder, buffer)
            chunks.append(np.frombuffer(buffer, np.uint8, n).copy())
            lib.ltc_encoder_inc_timecode(encoder)
        # A decoder sees a bit end at the next edge: close the last frame's last bit with one more edge.
        last = chunks[-1][-1]
        chunks.append(np.full(sample_rate // 1000, 255 - last, np.uint8))
    finally:
        lib.ltc_encoder_free(encoder)
    return np.concatenate(chunks)


def write_ltc_wav(path, start: Timecode, frames: int, sample_rate: int = 48000) -> Path:
    """A mono 8-bit WAV of LTC: what a sync box's timecode output records as."""
    samples = encode_ltc(start, frames, sample_rate)
    path = Path(path)
    with wave.open(str(path), "wb") as wav:
        wav.setnchannels(1)
        wav.setsampwidth(1)
        wav.setframerate(sample_rate)
        wav.writeframes(samples.tobytes())
    return path


# --- the capture node's lock to incoming code ------------------------------------------------------


@dataclass
class LtcLock:
    count: int  # frame count (Timecode.to_frame_count) of the last LTC frame heard
    t_ns: int  # host monotonic time at which that frame's last sample arrived
    first_count: int
    first_t_ns: int
    frames_heard: int = 1


class LtcClock:
    """Timecode for host timestamps, locked to the last LTC frame heard; thread-safe."""

    def __init__(self, rate: tuple[int, int], drop_frame: bool = False):
        self.rate = tuple(rate)
        self.drop_frame = drop_frame
        self.fps = Fraction(*rate)
        self.lock: LtcLock | None = None
        self.discontinuities = 0  # jumps in the incoming code (a new start on the sync box, a cut)
        self._mutex = threading.Lock()

    def heard(self, tc: Timecode, t_end_ns: int) -> None:
        """An LTC frame whose last sample arrived at host time t_end_ns (its code names the frame it ends)."""
        count = tc.to_frame_count()
        with self._mutex:
            lock = self.lock
            expected = None if lock is None else lock.count + round((t_end_ns - lock.t_ns) * self.fps / 10**9)
            if lock is None or t_end_ns - lock.t_ns > RESYNC_AFTER_S * 1e9 or abs(count - expected) > 1:
                if lock is not None:
                    self.discontinuities += 1
                self.lock = LtcLock(count, t_end_ns, count, t_end_ns)
                return
            lock.count, lock.t_ns, lock.frames_heard = count, t_end_ns, lock.frames_heard + 1

    @property
    def locked(self) -> bool:
        return self.lock is not None

    def timecode(self, t_ns: int) -> Timecode | None:
        """The code the sync box showed at host time t_ns; None before the first LTC frame."""
        lock = self.lock
        if lock is None:
            return None
        # The LTC frame that ended at lock.t_ns carried the code of the period that ended then: the period
        # running at t_ns is the next one, plus every whole period since.
        count = lock.count + 1 + int((t_ns - lock.t_ns) * self.fps // 10**9)
        return Timecode.from_frame_count(count, *self.rate, self.drop_frame)

    def drift_ppm(self) -> float | None:
        """How much faster the incoming code runs than the host clock, in parts per million."""
        lock = self.lock
        if lock is None or lock.t_ns - lock.first_t_ns < 10**9:
            return None
        code_s = (lock.count - lock.first_count) / self.fps
        host_s = Fraction(lock.t_ns - lock.first_t_ns, 10**9)
        return float((code_s - host_s) / host_s * 1_000_000)


class LtcReader:
    """Feeds an LtcClock from a WAV file (played in real time, as a sync box would) or an audio input.

    Input "audio:" is the default input device and "audio:NAME" a named one (sounddevice/PortAudio);
    anything else is a WAV file path. Runs on its own thread until close().
    """

    def __init__(
        self, clock: LtcClock, source: str, chunk_s: float = 0.01, on_event=None, report_every_s: float = 30.0
    ):
        self.clock = clock
        self.source = source
        self.chunk_s = chunk_s
        self.on_event = on_event or (lambda text: None)
        self.report_every_s = report_every_s
        self._last_report_ns = 0
        self._discontinuities = 0
        self.error: Exception | None = None
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"ltc {source}", daemon=True)

    def start(self) -> "LtcReader":
        library()  # a machine without libltc is told so at start, not on the thread
        if not self.source.startswith("audio:"):
            read_wav(self.source)  # a missing or wrong file is reported at start, not on the thread
        self._thread.start()
        return self

    def _feed(self, decoder: LtcDecoder, samples: np.ndarray, t_end_ns: int, sample_rate: int) -> None:
        decoder.write(samples)
        for tc, _, last in decoder.read():
            # Host time of the frame's last sample: the chunk's arrival time, less the samples after it.
            behind = decoder.position - 1 - last
            self.clock.heard(tc, t_end_ns - int(behind * 1e9 / sample_rate))
            self.frames += 1
            self._report(tc, t_end_ns)

    def _report(self, tc: Timecode, now_ns: int) -> None:
        """Say when the code locks, jumps, and every report_every_s how far it drifts from the host clock."""
        if self.frames == 1:
            self.on_event(f"LTC locked: {tc} from {self.source}")
        elif self.clock.discontinuities != self._discontinuities:
            self._discontinuities = self.clock.discontinuities
            self.on_event(f"LTC jumped to {tc} (discontinuity {self._discontinuities}); re-locked")
        elif now_ns - self._last_report_ns >= self.report_every_s * 1e9:
            drift = self.clock.drift_ppm()
            if drift is not None:
                self.on_event(f"LTC {tc}: drift {drift:+.0f} ppm against the host clock ({self.frames} LTC frames)")
        else:
            return
        self._last_report_ns = now_ns

    def _run(self) -> None:
        try:
            if self.source.startswith("audio:"):
                self._run_audio(self.source[len("audio:") :] or None)
            else:
                self._run_wav(self.source)
        except Exception as error:  # reported by the node; frames keep their previous timecode source
            self.error = error
            self.on_event(f"LTC reader {self.source} stopped: {error}")

    def _decoder(self, sample_rate: int) -> LtcDecoder:
        return LtcDecoder(sample_rate / self.clock.fps, self.clock.rate, self.clock.drop_frame)

    def _run_wav(self, path: str) -> None:
        samples, sample_rate = read_wav(path)
        decoder = self._decoder(sample_rate)
        chunk = max(1, int(sample_rate * self.chunk_s))
        t0 = time.monotonic_ns()
        try:
            for start in range(0, len(samples), chunk):
                if self._stop.is_set():
                    return
                end = min(start + chunk, len(samples))
                due_ns = t0 + int(end * 1e9 / sample_rate)
                self._stop.wait(max(0.0, (due_ns - time.monotonic_ns()) / 1e9))
                self._feed(decoder, samples[start:end], due_ns, sample_rate)
        finally:
            decoder.close()
        self.on_event(f"LTC file {path} ended after {self.frames} frames")

    def _run_audio(self, device: str | None) -> None:
        try:
            import sounddevice
        except (ImportError, OSError) as error:
            raise LtcError(f"audio input for LTC needs sounddevice and PortAudio ({error})") from None
        info = sounddevice.query_devices(device, "input")
        sample_rate = int(info["default_samplerate"])
        decoder = self._decoder(sample_rate)
        try:
            with sounddevice.InputStream(device=device, channels=1, samplerate=sample_rate, dtype="int16") as stream:
                while not self._stop.is_set():
                    data, _ = stream.read(max(1, int(sample_rate * self.chunk_s)))
                    self._feed(decoder, data[:, 0], time.monotonic_ns(), sample_rate)
        finally:
            decoder.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
