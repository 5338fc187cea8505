"""The operator's REC panel: record state of a capture node, drawn on the live view, with keys to start
and stop a take and to circle the last one.

    panel = RecPanel("tcp://10.0.0.10:5553", slate="12A")   # polls req.record.state on its own thread
    panel.toggle(); panel.circle_last()                      # queued; answered on that thread
    draw_rec_panel(picture, panel.view())                    # REC, slate/take, timecode, duration, disk

The control socket is the capture node's (`capture-node run --day-dir --control`), reached directly or
through whatever forwards it. Must never block the viewer's tick: every request runs on the panel's thread.
"""

import logging
import queue
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from common.errors import PeerUnavailable
from protocol import RecordReply, Timecode
from protocol.record_client import RecordClient
from viewer.hud import BAD_RGB, FONT, GOOD_RGB, TEXT_RGB, WARN_RGB, _scale_for

log = logging.getLogger(__name__)

POLL_S = 0.5
DEFAULT_WARN_MINUTES = 20.0
REC_RGB = (230, 40, 40)


@dataclass
class RecView:
    """What the panel shows; built from the last reply, never from guesses."""

    reachable: bool
    recording: bool = False
    slate: str | None = None
    take: int | None = None
    timecode: str = ""  # the take's current (recording) or last frame's timecode
    duration_s: float | None = None
    circled: bool = False
    next_take: int = 1
    disk_free_bytes: int | None = None
    minutes_left: float | None = None
    message: str = ""  # the last refusal or failure, for the operator
    warn_minutes: float = DEFAULT_WARN_MINUTES

    frames: int = 0
    subject: str | None = None  # the capture node's actor (hdr.subj of its replies)

    def frames_ok(self, count: int) -> bool:
        return self.frames >= count

    @property
    def low_disk(self) -> bool:
        return self.minutes_left is not None and self.minutes_left < self.warn_minutes


def view_of(reply: RecordReply | None, message: str = "", warn_minutes: float = DEFAULT_WARN_MINUTES) -> RecView:
    if reply is None:
        return RecView(False, message=message, warn_minutes=warn_minutes)
    tc, duration = "", None
    start = reply.tc_start
    if start is not None:
        fps = float(start.rate)
        duration = reply.frames / fps
        if reply.recording:
            count = start.to_frame_count() + max(reply.frames - 1, 0)
            tc = str(Timecode.from_frame_count(count, start.rate_num, start.rate_den, start.drop_frame))
        else:
            tc = str(reply.tc_end or start)
    minutes = None
    if reply.disk_free_bytes is not None and reply.bytes_per_s:
        minutes = reply.disk_free_bytes / reply.bytes_per_s / 60
    return RecView(
        True,
        recording=reply.recording,
        slate=reply.slate,
        take=reply.take,
        timecode=tc,
        duration_s=duration,
        circled=reply.circled,
        frames=reply.frames,
        subject=reply.header.subject,
        next_take=reply.next_take,
        disk_free_bytes=reply.disk_free_bytes,
        minutes_left=minutes,
        message=message,
        warn_minutes=warn_minutes,
    )


class RecPanel:
    """Talks to one capture node's record control from a thread of its own."""

    def __init__(
        self,
        endpoint: str,
        slate: str = "A",
        curve=None,
        warn_minutes: float = DEFAULT_WARN_MINUTES,
        timeout_ms: int = 30_000,
        poll_s: float = POLL_S,
    ):
        self.endpoint = endpoint
        self.slate = slate
        self.curve = curve
        self.warn_minutes = warn_minutes
        self.timeout_ms = timeout_ms
        self.poll_s = poll_s
        self.last: RecordReply | None = None
        self.message = ""
        self.replies = 0
        self._actions: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"rec {endpoint}", daemon=True)
        self._thread.start()

    def view(self) -> RecView:
        return view_of(self.last, self.message, self.warn_minutes)

    def toggle(self) -> None:
        """Start a take (this slate, the node's next number) when idle; stop the take when recording."""
        self._actions.put("toggle")

    def circle_last(self) -> None:
        self._actions.put("circle")

    def _act(self, client: RecordClient, action: str) -> RecordReply:
        if action == "toggle":
            if self.last is not None and self.last.recording:
                return client.stop()
            slate = self.last.slate if self.last is not None and self.last.slate else self.slate
            return client.start(slate)
        if action == "circle":
            if self.last is None or self.last.slate is None:
                self.message = "no take to circle yet"
                return client.state()
            return client.circle(self.last.slate, self.last.take, not self.last.circled)
        return client.state()

    def _run(self) -> None:
        client = RecordClient(self.endpoint, timeout_ms=self.timeout_ms, curve=self.curve)
        try:
            while not self._stop.is_set():
                try:
                    action = self._actions.get(timeout=self.poll_s)
                except queue.Empty:
                    action = "state"
                try:
                    reply = self._act(client, action)
                except PeerUnavailable as error:
                    self.last, self.message = None, str(error)
                    continue
                except Exception as error:  # a bad reply costs one poll, never the viewer
                    self.message = f"{type(error).__name__}: {error}"
                    log.warning("record control %s: %s", self.endpoint, self.message)
                    continue
                if action != "state":
                    self.message = "" if reply.accepted else f"{reply.code}: {reply.reason}"
                self.last = reply
                self.replies += 1
        finally:
            client.close()

    def wait_replies(self, count: int, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.replies < count and time.monotonic() < deadline:
            self._stop.wait(0.02)
        return self.replies >= count

    def close(self) -> None:
        self._stop.set()
        self._thread.join(self.timeout_ms / 1000 + 2)


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "--:--"
    minutes, rest = divmod(seconds, 60)
    return f"{int(minutes):02d}:{rest:04.1f}"


def draw_rec_panel(picture: np.ndarray, view: RecView) -> np.ndarray:
    """The REC strip along the bottom of the picture (RGB, in place): state, take, timecode, duration, disk."""
    h, w = picture.shape[:2]
    scale = _scale_for(picture) * 1.15
    line_h = int(cv2.getTextSize("Ag", FONT, scale, 1)[0][1] * 2.1) + 6
    rows = 2 + bool(view.message)
    y0 = h - line_h * rows - 6
    region = picture[y0:h]
    region[:] = (region.astype(np.uint16) // 4).astype(np.uint8)
    x, y = 10, y0 + line_h - 6
    if not view.reachable:
        cv2.putText(picture, "REC control unreachable", (x, y), FONT, scale, WARN_RGB, 1, cv2.LINE_AA)
        state_rgb, label = WARN_RGB, "--"
    elif view.recording:
        radius = max(5, line_h // 4)
        cv2.circle(picture, (x + radius, y - radius), radius, REC_RGB, -1, cv2.LINE_AA)
        cv2.putText(picture, "REC", (x + 2 * radius + 6, y), FONT, scale, REC_RGB, 2, cv2.LINE_AA)
        state_rgb, label = REC_RGB, "REC"
    else:
        cv2.putText(picture, "STOPPED", (x, y), FONT, scale, GOOD_RGB, 1, cv2.LINE_AA)
        state_rgb, label = GOOD_RGB, "STOPPED"
    if view.reachable:
        take = f"{view.slate} take {view.take}" if view.slate else "no take yet"
        if view.subject:
            take = f"{view.subject}: {take}"
        circled = "  (circled)" if view.circled else ""
        first = f"{take}{circled}   TC {view.timecode or '--:--:--:--'}   {_clock(view.duration_s)}"
        offset = int(cv2.getTextSize(label + "   ", FONT, scale, 2)[0][0]) + 30
        cv2.putText(picture, first, (x + offset, y), FONT, scale, TEXT_RGB, 1, cv2.LINE_AA)
        if view.disk_free_bytes is None:
            disk, disk_rgb = "disk: not reported", TEXT_RGB
        else:
            disk = f"disk {view.disk_free_bytes / 2**30:.1f} GiB free"
            if view.minutes_left is not None:
                disk += f", {view.minutes_left:.0f} min of takes left"
            disk_rgb = BAD_RGB if view.low_disk else TEXT_RGB
            if view.low_disk:
                disk = f"LOW DISK: {disk} (under {view.warn_minutes:.0f} min)"
        keys = f"next {view.slate or '-'} take {view.next_take}   T start/stop   C circle"
        cv2.putText(picture, f"{disk}   {keys}", (x, y + line_h), FONT, scale * 0.85, disk_rgb, 1, cv2.LINE_AA)
    if view.message:
        cv2.putText(picture, view.message[:100], (x, y + 2 * line_h), FONT, scale * 0.85, WARN_RGB, 1, cv2.LINE_AA)
    cv2.rectangle(picture, (0, y0), (w - 1, h - 1), state_rgb, 2)
    return picture
