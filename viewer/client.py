"""The viewer's stream client: describe over the solver's control socket, latest-only vertex subscription,
f32/f16/pca decoding, optional capture preview, and the stream status a supervisor reads off the HUD.

Everything is non-blocking (`poll` returns within its timeout) so a window stays responsive while the
solver is away. It must never block on a socket without a timeout, never raise on a bad message
(those are skipped and counted), and never render: it hands back vertex arrays.

Status, in priority order:
    waiting    no describe answered yet (the solver is not up, or not reachable)
    restarted  the solver's stream id changed within the last `restarted_hold_ms` (re-describing)
    stale      nothing (no frame, no heartbeat) for `stale_ms`
    connected  frames or heartbeats are arriving
"""

import logging
import random
import time
from dataclasses import dataclass, field

import numpy as np
import zmq

import protocol
from protocol.messages import topic_prefix

log = logging.getLogger(__name__)

ENCODING_PREFERENCE = ("f32", "f16", "pca")
# Plausible same-host latency; outside it the capture clock is another host's and monotonic is meaningless.
MAX_PLAUSIBLE_LATENCY_NS = 10_000_000_000


@dataclass
class StreamCounts:
    frames: int = 0  # vertex frames shown to the caller
    skipped: int = 0  # received but superseded by a newer frame before the caller polled (latest-only)
    dropped: int = 0  # sequence gaps: frames the solver published that never arrived
    decode_errors: int = 0  # messages that failed protocol.decode, or an unexpected type on a socket
    mismatched: int = 0  # valid frames that do not fit the described model (shape, topology, model id)
    restarts: int = 0  # solver stream id changes seen
    heartbeats: int = 0
    describes: int = 0  # describe replies accepted
    describe_retries: int = 0  # control requests that timed out and were re-sent on a fresh socket
    previews: int = 0

    @property
    def bad_messages(self) -> int:
        return self.decode_errors + self.mismatched


@dataclass
class SolvedFrame:
    vertices: np.ndarray  # (V, 3) f32 cm, writable, owned by the caller
    message: protocol.VertexFrame
    received_ns: int  # monotonic, this host
    latency_ms: float | None  # capture -> received, when the clocks are comparable
    model_id: str = ""
    extra: dict = field(default_factory=dict)


def latency_ms(header: protocol.Header, now_mono_ns: int, now_wall_ns: int) -> float | None:
    """End-to-end capture -> here. Same host: monotonic clocks agree exactly; else wall clocks (needs NTP/PTP)."""
    mono = now_mono_ns - header.t_capture_ns
    if 0 <= mono <= MAX_PLAUSIBLE_LATENCY_NS:
        return mono / 1e6
    if header.t_wall_ns:
        wall = now_wall_ns - header.t_wall_ns
        if -MAX_PLAUSIBLE_LATENCY_NS <= wall <= MAX_PLAUSIBLE_LATENCY_NS:
            return wall / 1e6
    return None


def decode_vertices(frame: protocol.VertexFrame, describe: protocol.DescribeReply) -> np.ndarray:
    """(V, 3) float32 cm from any of the three encodings; raises ValueError if it does not fit the model."""
    n = describe.rest.shape[0]
    if frame.encoding == "pca":
        k = describe.basis.shape[0]
        if frame.data.shape != (k,):
            raise ValueError(f"verts/pca data: expected {k} coefficients for model {describe.model_id}, "
                             f"got shape {list(frame.data.shape)}")
        flat = describe.mean + frame.data.astype(np.float32) @ describe.basis
        return flat.reshape(n, 3).astype(np.float32, copy=False)
    if frame.data.shape != (n, 3):
        raise ValueError(f"verts/{frame.encoding} data: expected ({n}, 3) for topology {describe.topology_hash}, "
                         f"got {list(frame.data.shape)}")
    return np.array(frame.data, dtype=np.float32)  # a copy: the message buffer is read-only


class _ControlRequester:
    """One outstanding describe request on a REQ socket; a timeout throws the socket away (lazy pirate),
    because a REQ socket whose peer vanished is stuck in its send/recv state machine for good."""

    def __init__(self, zctx: zmq.Context, endpoint: str, timeout_ms: int):
        self.zctx, self.endpoint, self.timeout_ms = zctx, endpoint, timeout_ms
        self.socket: zmq.Socket | None = None
        self.sent_ns: int | None = None
        self.seq = 0
        self.stream = random.getrandbits(63)

    def send_describe(self) -> None:
        if self.socket is None:
            self.socket = self.zctx.socket(zmq.REQ)
            self.socket.setsockopt(zmq.LINGER, 0)
            self.socket.connect(self.endpoint)
        self.seq += 1
        header = protocol.Header(stream=self.stream, seq=self.seq, t_capture_ns=time.monotonic_ns(),
                                 t_wall_ns=time.time_ns())
        self.socket.send(protocol.encode(protocol.Request(header, "describe")))
        self.sent_ns = time.monotonic_ns()

    @property
    def pending(self) -> bool:
        return self.sent_ns is not None

    def expired(self, now_ns: int) -> bool:
        return self.sent_ns is not None and now_ns - self.sent_ns > self.timeout_ms * 1_000_000

    def reset(self) -> None:
        if self.socket is not None:
            self.socket.close(linger=0)
        self.socket, self.sent_ns = None, None

    def take_reply(self) -> bytes | None:
        if self.socket is None or self.sent_ns is None:
            return None
        try:
            raw = self.socket.recv(zmq.NOBLOCK)
        except zmq.Again:
            return None
        self.sent_ns = None
        return raw


class StreamClient:
    """Connects to a solver's vertex PUB and control REP (and optionally a capture preview PUB).

    Call `poll(timeout_ms)` from the render loop; it returns the newest new frame or None.
    """

    def __init__(self, connect: str, control: str, preview: str | None = None, *, encoding: str = "auto",
                 stale_ms: int = 1000, describe_timeout_ms: int = 1000, restarted_hold_ms: int = 2000,
                 receive_hwm: int = 64, zmq_context: zmq.Context | None = None):
        if encoding not in ("auto", *ENCODING_PREFERENCE):
            raise ValueError(f"encoding: expected auto, f32, f16 or pca, got {encoding!r}")
        self.connect_endpoint, self.control_endpoint, self.preview_endpoint = connect, control, preview
        self.encoding_choice = encoding
        self.stale_ms, self.restarted_hold_ms = stale_ms, restarted_hold_ms
        self._zctx = zmq_context or zmq.Context.instance()
        self.counts = StreamCounts()
        self.describe: protocol.DescribeReply | None = None
        self.describe_generation = 0  # +1 per accepted describe: the renderer rebuilds when this moves
        self.encoding: str | None = None
        self.latest_preview: np.ndarray | None = None
        self.latest_heartbeat: protocol.Heartbeat | None = None
        self.last_error = ""
        self._stream: int | None = None
        self._last_seq: int | None = None
        self._last_activity_ns: int | None = None
        self._restarted_at_ns: int | None = None
        self._need_describe = True

        self._sub = self._zctx.socket(zmq.SUB)
        self._sub.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.RCVHWM, receive_hwm)
        self._sub.setsockopt(zmq.SUBSCRIBE, topic_prefix(protocol.Heartbeat.TOPIC))
        self._sub.connect(connect)
        self._subscribed: set[str] = set()
        self._preview = None
        if preview:
            self._preview = self._zctx.socket(zmq.SUB)
            self._preview.setsockopt(zmq.LINGER, 0)
            self._preview.setsockopt(zmq.RCVHWM, 4)  # pictures are big and only the newest matters
            self._preview.setsockopt(zmq.SUBSCRIBE, topic_prefix(protocol.Preview.TOPIC))
            self._preview.connect(preview)
        self._control = _ControlRequester(self._zctx, control, describe_timeout_ms)

    # --- status -------------------------------------------------------------------------------------

    def status(self, now_ns: int | None = None) -> str:
        now = time.monotonic_ns() if now_ns is None else now_ns
        if self.describe is None:
            return "waiting"
        if self._restarted_at_ns is not None and now - self._restarted_at_ns < self.restarted_hold_ms * 1_000_000:
            return "restarted"
        if self._last_activity_ns is None or now - self._last_activity_ns > self.stale_ms * 1_000_000:
            return "stale"
        return "connected"

    @property
    def model_id(self) -> str:
        return "" if self.describe is None else self.describe.model_id

    # --- the loop -----------------------------------------------------------------------------------

    def poll(self, timeout_ms: int = 0) -> SolvedFrame | None:
        """Advance describe, drain every socket, return the newest new vertex frame (older ones count as skipped)."""
        self._drive_describe()
        deadline = time.monotonic_ns() + max(0, timeout_ms) * 1_000_000
        newest: SolvedFrame | None = None
        while True:
            wait_ms = max(0, (deadline - time.monotonic_ns()) // 1_000_000)
            poller = zmq.Poller()
            poller.register(self._sub, zmq.POLLIN)
            if self._preview is not None:
                poller.register(self._preview, zmq.POLLIN)
            control = self._control.socket if self._control.pending else None
            if control is not None:
                poller.register(control, zmq.POLLIN)  # a describe answer ends the wait early
            ready = dict(poller.poll(min(wait_ms, self._control.timeout_ms) if newest is None else 0))
            if control is not None and control in ready or self._control.expired(time.monotonic_ns()):
                self._drive_describe()
            if self._preview is not None and self._preview in ready:
                self._drain_preview()
            if self._sub in ready:
                frame = self._drain_vertices()
                if frame is not None:
                    if newest is not None:
                        self.counts.skipped += 1
                    newest = frame
            if newest is not None or time.monotonic_ns() >= deadline:
                break
        if newest is not None:
            self.counts.frames += 1
        return newest

    def _drive_describe(self) -> None:
        now = time.monotonic_ns()
        raw = self._control.take_reply()
        if raw is not None:
            self._accept_describe(raw)
        elif self._control.expired(now):
            self.counts.describe_retries += 1
            self.last_error = f"no describe answer from {self.control_endpoint} within {self._control.timeout_ms} ms"
            log.info("%s; retrying on a fresh socket", self.last_error)
            self._control.reset()
        if self._need_describe and not self._control.pending:
            self._control.send_describe()

    def _accept_describe(self, raw: bytes) -> None:
        try:
            reply = protocol.decode(raw)
        except protocol.ProtocolError as error:
            self.counts.decode_errors += 1
            self.last_error = f"bad describe reply from {self.control_endpoint}: {error}"
            log.warning(self.last_error)
            return
        if isinstance(reply, protocol.ErrorReply):
            self.last_error = f"solver refused describe: {reply.code}: {reply.message}"
            log.warning(self.last_error)
            return
        if not isinstance(reply, protocol.DescribeReply):
            self.counts.decode_errors += 1
            self.last_error = f"expected a describe reply from {self.control_endpoint}, got {type(reply).__name__}"
            log.warning(self.last_error)
            return
        actual = protocol.topology_hash(reply.rest.shape[0], reply.triangles)
        if actual != reply.topology_hash:
            self.counts.mismatched += 1
            self.last_error = (f"describe reply: topology_hash {reply.topology_hash} does not match its triangles "
                               f"({actual}); asking again")
            log.warning(self.last_error)
            return
        self.describe = reply
        self.describe_generation += 1
        self.counts.describes += 1
        self._need_describe = False
        self.last_error = ""
        self._subscribe(self._pick_encoding(reply))
        log.info("described model %s: %d vertices, %d triangles, encoding %s", reply.model_id,
                 reply.rest.shape[0], reply.triangles.shape[0], self.encoding)

    def _pick_encoding(self, reply: protocol.DescribeReply) -> str:
        if self.encoding_choice != "auto":
            return self.encoding_choice
        offered = [e for e in ENCODING_PREFERENCE if e in reply.encodings]
        return offered[0] if offered else "f32"

    def _subscribe(self, encoding: str) -> None:
        self.encoding = encoding
        topic = f"verts/{encoding}"
        for old in self._subscribed - {topic}:
            self._sub.setsockopt(zmq.UNSUBSCRIBE, topic_prefix(old))
        if topic not in self._subscribed:
            self._sub.setsockopt(zmq.SUBSCRIBE, topic_prefix(topic))
        self._subscribed = {topic}

    def _note_stream(self, header: protocol.Header, now_ns: int) -> None:
        """Stream id bookkeeping shared by frames and heartbeats: a new id means the solver restarted."""
        if self._stream is not None and header.stream != self._stream:
            self.counts.restarts += 1
            self._restarted_at_ns = now_ns
            self._last_seq = None
            self._need_describe = True  # the new process may serve another model
            self._control.reset()  # a request to the dead process will never be answered
            log.info("solver stream %x restarted as %x; describing again", self._stream, header.stream)
        self._stream = header.stream
        self._last_activity_ns = now_ns

    def _drain_vertices(self) -> SolvedFrame | None:
        newest = None
        while True:
            try:
                raw = self._sub.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return newest
            now = time.monotonic_ns()
            try:
                msg = protocol.decode(raw.buffer)
            except protocol.ProtocolError as error:
                self.counts.decode_errors += 1
                self.last_error = f"bad message on {self.connect_endpoint}: {error}"
                log.debug(self.last_error)
                continue
            if isinstance(msg, protocol.Heartbeat):
                self.counts.heartbeats += 1
                self.latest_heartbeat = msg
                self._note_stream(msg.header, now)
                continue
            if not isinstance(msg, protocol.VertexFrame):
                self.counts.decode_errors += 1
                continue
            self._note_stream(msg.header, now)
            if self._last_seq is not None:
                if msg.header.seq <= self._last_seq:
                    continue  # duplicate (another encoding of the same frame) or reordered: never go back
                self.counts.dropped += msg.header.seq - self._last_seq - 1
            self._last_seq = msg.header.seq
            frame = self._solve(msg, now)
            if frame is not None:
                if newest is not None:
                    self.counts.skipped += 1
                newest = frame

    def _solve(self, msg: protocol.VertexFrame, now_ns: int) -> SolvedFrame | None:
        d = self.describe
        if d is None:
            return None
        if msg.topology_hash != d.topology_hash or (msg.encoding == "pca" and msg.model_id != d.model_id):
            if not self._need_describe:  # during a restart's re-describe this is expected, not an error
                self.counts.mismatched += 1
                self.last_error = (f"frame topology {msg.topology_hash} / model {msg.model_id} differs from the "
                                   f"described {d.topology_hash} / {d.model_id}; describing again")
                self._need_describe = True
            return None
        if msg.model_id != d.model_id:
            self._need_describe = True  # same mesh, new model: still drawable, but the HUD must name it
        try:
            vertices = decode_vertices(msg, d)
        except ValueError as error:
            self.counts.mismatched += 1
            self.last_error = str(error)
            return None
        if not np.isfinite(vertices).all():
            self.counts.mismatched += 1
            self.last_error = f"frame seq {msg.header.seq}: non-finite vertex positions"
            return None
        return SolvedFrame(vertices, msg, now_ns, latency_ms(msg.header, now_ns, time.time_ns()), msg.model_id)

    def _drain_preview(self) -> None:
        while True:
            try:
                raw = self._preview.recv(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            try:
                msg = protocol.decode(raw.buffer)
            except protocol.ProtocolError as error:
                self.counts.decode_errors += 1
                self.last_error = f"bad message on {self.preview_endpoint}: {error}"
                continue
            if isinstance(msg, protocol.Preview):
                self.latest_preview = msg.image
                self.counts.previews += 1
            elif not isinstance(msg, protocol.Heartbeat):
                self.counts.decode_errors += 1

    def close(self) -> None:
        self._control.reset()
        self._sub.close(linger=0)
        if self._preview is not None:
            self._preview.close(linger=0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
