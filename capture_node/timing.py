"""Frame stamping: sequence numbers, monotonic capture time and SMPTE timecode for each captured frame.

Three timecode modes, chosen once per run:
- "clock": the time of day of the capture host's wall clock (what a slate or jam-synced box shows when the
  host is NTP/PTP-synced), counted in frames of the given rate;
- "start": a given start timecode plus the source's own frame index (a file plays from its first frame
  at the start timecode; a live camera counts frames as they arrive, so a dropped frame leaves a gap);
- "ltc": the code a sync box sends as audio (capture_node.ltc.LtcClock, fed by an LtcReader), counted on
  from the last LTC frame heard to each frame's capture time; the host clock's time of day until the first
  LTC frame arrives.
Must never touch a source, a socket or the disk; it only turns numbers into a protocol.Header.
"""

import datetime as dt
import random
from dataclasses import dataclass
from fractions import Fraction

from protocol import Header, Timecode


def parse_rate(text: str | float | int) -> tuple[int, int]:
    """ "30", "29.97", "30000/1001", "25" -> (num, den). 29.97 and 59.94 mean the NTSC rationals."""
    if isinstance(text, int | float):
        text = repr(text)
    text = str(text).strip()
    try:
        if "/" in text:
            num, den = (int(p) for p in text.split("/"))
            return num, den
        value = Fraction(text)
    except ValueError:
        raise ValueError(f"timecode rate {text!r}: expected a number such as 30, 29.97 or 30000/1001") from None
    for ntsc in (Fraction(24000, 1001), Fraction(30000, 1001), Fraction(60000, 1001)):
        if abs(float(value) - float(ntsc)) < 0.006:
            return ntsc.numerator, ntsc.denominator
    value = value.limit_denominator(1001)
    return value.numerator, value.denominator


@dataclass
class TimecodeSettings:
    mode: str = "clock"  # "clock" | "start"
    rate: tuple[int, int] | None = None  # None: the source's frame rate, known once it is open
    start: str | None = None  # "HH:MM:SS:FF" (";" before FF for drop-frame), mode "start" only
    drop_frame: bool = False
    ltc: object = None  # capture_node.ltc.LtcClock, mode "ltc" only

    def __post_init__(self):
        if self.mode not in ("clock", "start", "ltc"):
            raise ValueError(f"timecode mode {self.mode!r}: expected 'clock', 'start' or 'ltc'")
        if self.mode == "ltc" and (self.ltc is None or self.rate is None):
            raise ValueError("timecode mode 'ltc' needs an LTC input and its rate (--ltc, --tc-rate)")
        if self.mode == "start" and not self.start:
            raise ValueError("timecode mode 'start' needs a start timecode such as 01:00:00:00")
        if self.start and ";" in self.start:
            self.drop_frame = True
        if self.rate is not None:
            self.validate()

    def validate(self) -> None:
        """Rate, drop-frame and start timecode checked once, at configuration time, not per frame."""
        Timecode.from_frame_count(0, *self.rate, self.drop_frame)
        if self.start:
            Timecode.parse(self.start, *self.rate)


class FrameStamper:
    """Gives every frame of one capture stream its Header: seq +1 per frame, never reused in a run."""

    def __init__(self, settings: TimecodeSettings | None = None, stream: int | None = None, subject: str | None = None):
        self.settings = settings or TimecodeSettings()
        self.subject = subject  # hdr.subj of every frame (several head-cams on one shoot)
        # A fresh random stream id per run lets a receiver tell a restart from a sequence gap.
        self.stream = stream if stream is not None else random.getrandbits(64)
        self.next_seq = 0
        self.unlocked_frames = 0  # mode "ltc": frames stamped from the host clock before the code arrived
        self._start_count = 0
        if self.settings.rate is not None:
            self._resolved()

    def use_source_rate(self, fps: float) -> None:
        """Take the source's frame rate as the timecode rate, unless one was configured."""
        if self.settings.rate is None:
            self.settings.rate = parse_rate(fps)
            self.settings.validate()
            self._resolved()

    def _resolved(self) -> None:
        if self.settings.mode == "start":
            self._start_count = Timecode.parse(self.settings.start, *self.settings.rate).to_frame_count()

    @property
    def last_seq(self) -> int:
        return max(self.next_seq - 1, 0)

    def timecode(self, t_wall_ns: int, source_index: int, t_capture_ns: int | None = None) -> Timecode:
        s = self.settings
        if s.rate is None:
            raise RuntimeError("timecode rate unknown: call use_source_rate(fps) once the source is open")
        if s.mode == "ltc" and t_capture_ns is not None:
            locked = s.ltc.timecode(t_capture_ns)
            if locked is not None:
                return locked
            self.unlocked_frames += 1
        if s.mode == "start":
            return Timecode.from_frame_count(self._start_count + source_index, *s.rate, s.drop_frame)
        local = dt.datetime.fromtimestamp(t_wall_ns / 1e9).astimezone()
        midnight = local.replace(hour=0, minute=0, second=0, microsecond=0)
        seconds_today = Fraction((local - midnight) // dt.timedelta(microseconds=1), 1_000_000)
        # Frames actually elapsed since midnight at the real rate; from_frame_count applies drop-frame.
        count = int(seconds_today * Fraction(*s.rate))
        return Timecode.from_frame_count(count, *s.rate, s.drop_frame)

    def stamp(self, t_capture_ns: int, t_wall_ns: int, source_index: int) -> Header:
        header = Header(
            stream=self.stream,
            seq=self.next_seq,
            t_capture_ns=t_capture_ns,
            t_wall_ns=t_wall_ns,
            timecode=self.timecode(t_wall_ns, source_index, t_capture_ns),
            subject=self.subject,
        )
        self.next_seq += 1
        return header
