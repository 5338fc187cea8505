"""The viewer's stream client: describe over the solver's control socket, latest-only vertex subscription,
f32/f16/pca decoding, optional capture preview, and the stream status a supervisor reads off the HUD.

Everything is non-blocking (`poll` returns within its timeout) so a window stays responsive while the
solver is away: describe runs on a worker thread through protocol.sockets.ControlClient (timeout and
reconnect), frames come through protocol.sockets.Subscriber. It must never block on a socket without
a timeout, never raise on a bad message (those are skipped and counted), and never render.

Latest-only: every poll drains what arrived and hands back only the newest frame. The vertex socket
keeps a short queue instead of ZMQ_CONFLATE so the two losses a supervisor must tell apart stay
separate: "dropped" (sequence gaps: lost before reaching us) and "skipped" (arrived, but a newer frame
came before the screen could show it: the viewer is the slow one). The preview socket conflates.

Status, in priority order:
    waiting    no describe answered yet (the solver is not up, or not reachable)
    restarted  the solver's stream id changed within the last `restarted_hold_ms` (re-describing)
    stale      nothing (no frame, no heartbeat) for `stale_ms`
    connected  frames or heartbeats are arriving
"""

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zmq

import protocol
from protocol.curve import CurveClient
from protocol.sockets import ControlClient, ControlTimeout, RemoteError, Subscriber
from protocol.vertices import decode_vertices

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


class StreamClient:
    """Connects to a solver's vertex PUB and control REP (and optionally a capture preview PUB).

    Call `poll(timeout_ms)` from the render loop; it returns the newest new frame or None.
    `curve` secures the solver sockets, `preview_curve` the capture's (protocol.curve.CurveClient).
    """

    def __init__(
        self,
        connect: str,
        control: str,
        preview: str | None = None,
        *,
        encoding: str = "auto",
        stale_ms: int = 1000,
        describe_timeout_ms: int = 1000,
        restarted_hold_ms: int = 2000,
        receive_hwm: int = 64,
        curve: CurveClient | None = None,
        preview_curve: CurveClient | None = None,
        zmq_context: zmq.Context | None = None,
    ):
        if encoding not in ("auto", *ENCODING_PREFERENCE):
            raise ValueError(f"encoding: expected auto, f32, f16 or pca, got {encoding!r}")
        self.connect_endpoint, self.control_endpoint, self.preview_endpoint = connect, control, preview
        self.encoding_choice = encoding
        self.stale_ms, self.restarted_hold_ms = stale_ms, restarted_hold_ms
        self.describe_timeout_ms, self.receive_hwm = describe_timeout_ms, receive_hwm
        self._curve = curve
        self._zctx = zmq_context or zmq.Context.instance()
        self.counts = StreamCounts()
        self.describe: protocol.DescribeReply | None = None
        self.describe_generation = 0  # +1 per accepted describe: the renderer rebuilds when this moves
        self.encoding: str | None = None
        self.latest_preview: np.ndarray | None = None
        self.latest_preview_message: protocol.Preview | None = None  # crop, source size, take, timecode
        self.latest_heartbeat: protocol.Heartbeat | None = None
        self.latest_weights: protocol.RigWeights | None = None  # of the described rig (HUD), when it has one
        self.last_error = ""
        self._stream: int | None = None
        self._last_seq: int | None = None
        self._last_activity_ns: int | None = None
        self._restarted_at_ns: int | None = None
        self._own_errors = 0  # bad describe replies and unexpected message types
        self._retired_errors = self._retired_gaps = 0  # totals of subscribers replaced on an encoding change

        self._sub: Subscriber | None = None
        self._rig_subscribed = False
        self._subscribe(None if encoding == "auto" else encoding)
        self._preview = None
        if preview:
            # Pictures are big and only the newest matters: conflate.
            self._preview = Subscriber(
                preview, [protocol.Preview.TOPIC], latest_only=True, curve=preview_curve, context=self._zctx
            )

        # Describe worker: `_wanted` moves when a (new) describe is needed; `_accepted` is the request
        # generation of the describe in use. Only the worker thread touches its ControlClient.
        self._wanted, self._accepted = 1, 0
        self._served = 0
        self._reask_at_ns: int | None = None
        self._results: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._describe_worker, name=f"describe {control}", daemon=True)
        self._worker.start()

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

    @property
    def describing(self) -> bool:
        """A describe is outstanding (first one, after a restart, or after a surprising frame)."""
        return self.describe is None or self._accepted < self._wanted

    def _ask_describe(self) -> None:
        if self._accepted >= self._wanted:
            self._wanted += 1

    # --- the describe worker ------------------------------------------------------------------------

    def _describe_worker(self) -> None:
        client = ControlClient(
            self.control_endpoint, timeout_ms=self.describe_timeout_ms, retries=0, curve=self._curve, context=self._zctx
        )
        pause_s = self.describe_timeout_ms / 1000
        try:
            while not self._stop.is_set():
                wanted = self._wanted
                if wanted <= self._served:
                    self._stop.wait(0.01)
                    continue
                try:
                    # In parts (PROTOCOL.md section 8): each reply stays small, so a slow link never
                    # times out on a describe of many megabytes.
                    reply = client.describe()
                except ControlTimeout as error:
                    self._results.put(("timeout", wanted, str(error)))
                    continue  # ControlClient already reopened its socket: ask again at once
                except protocol.ProtocolError as error:
                    self._results.put(("bad", wanted, f"bad describe reply from {self.control_endpoint}: {error}"))
                    self._stop.wait(pause_s)
                    continue
                except RemoteError as error:
                    self._results.put(("bad", wanted, f"solver refused describe: {error}"))
                    self._stop.wait(pause_s)
                    continue
                self._served = wanted
                self._results.put(("reply", wanted, reply))
        finally:
            client.close()

    def _take_describe_results(self, now_ns: int) -> None:
        if self._reask_at_ns is not None and now_ns >= self._reask_at_ns:
            self._reask_at_ns = None
            self._ask_describe()
        while True:
            try:
                kind, generation, payload = self._results.get_nowait()
            except queue.Empty:
                return
            if kind == "timeout":
                self.counts.describe_retries += 1
                self.last_error = payload
                log.info("%s; retrying on a fresh socket", payload)
            elif kind == "bad":
                self._own_errors += 1
                self.last_error = payload
                log.warning(payload)
            else:
                self._accept_describe(payload, generation, now_ns)

    def _accept_describe(self, reply, generation: int, now_ns: int) -> None:
        if not isinstance(reply, protocol.DescribeReply):
            self._own_errors += 1
            self.last_error = f"expected a describe reply from {self.control_endpoint}, got {type(reply).__name__}"
            log.warning(self.last_error)
            self._reask(now_ns)
            return
        self.describe = reply
        self.describe_generation += 1
        self.counts.describes += 1
        self._accepted = max(self._accepted, generation)
        self.last_error = ""
        self._subscribe(self._pick_encoding(reply))
        log.info(
            "described model %s: %d vertices, %d triangles, encoding %s",
            reply.model_id,
            reply.rest.shape[0],
            reply.triangles.shape[0],
            self.encoding,
        )

    def _reask(self, now_ns: int) -> None:
        # The worker considers this generation served; a new one after a pause avoids hammering a bad solver.
        self._accepted = max(self._accepted, self._served)
        self._reask_at_ns = now_ns + self.describe_timeout_ms * 1_000_000

    def _pick_encoding(self, reply: protocol.DescribeReply) -> str:
        if self.encoding_choice != "auto":
            return self.encoding_choice
        # DescribeReply.encodings lists the topics ("verts/f16"); bare names are accepted too.
        published = {e.removeprefix("verts/") for e in reply.encodings}
        offered = [e for e in ENCODING_PREFERENCE if e in published]
        return offered[0] if offered else "f32"

    def _subscribe(self, encoding: str | None) -> None:
        """(Re)open the vertex subscriber for one encoding (None: heartbeats only, until describe says)."""
        rig = self.describe is not None and self.describe.rig is not None
        if self._sub is not None and encoding == self.encoding and rig == self._rig_subscribed:
            return
        if self._sub is not None:
            self._retired_errors += self._sub.stats.decode_errors + self._sub.stats.version_mismatches
            self._retired_gaps += self._sub.stats.sequence_gaps
            self._sub.close()
        topics = [protocol.Heartbeat.TOPIC] + ([f"verts/{encoding}"] if encoding else [])
        topics += [protocol.RigWeights.TOPIC] if rig else []
        self._rig_subscribed = rig
        # Not latest_only: a short queue we drain ourselves keeps dropped and skipped apart (see top).
        self._sub = Subscriber(
            self.connect_endpoint,
            topics,
            latest_only=False,
            rcvhwm=self.receive_hwm,
            curve=self._curve,
            context=self._zctx,
        )
        self.encoding = encoding
        self._sub_errors_seen = 0

    # --- the loop -----------------------------------------------------------------------------------

    def poll(self, timeout_ms: int = 0) -> SolvedFrame | None:
        """Take describe results, drain the sockets, return the newest new vertex frame (older ones: skipped)."""
        deadline = time.monotonic_ns() + max(0, timeout_ms) * 1_000_000
        newest: SolvedFrame | None = None
        while True:
            now = time.monotonic_ns()
            self._take_describe_results(now)
            self._drain_preview()
            # Wait in short slices so a describe answer or a preview picture is picked up promptly.
            wait_ms = 0 if newest is not None else int(min(max(0, deadline - now) // 1_000_000, 10))
            message = self._sub.recv(wait_ms)
            self._note_socket_error()
            newest_message = None
            while message is not None:
                received_ns = time.monotonic_ns()
                if self._accept(message, received_ns):
                    if newest is not None or newest_message is not None:
                        self.counts.skipped += 1
                    newest_message = (message, received_ns)
                message = self._sub.recv(0)
                self._note_socket_error()
            if newest_message is not None:
                # Only the newest frame is decoded: a pca decode is a (K x 3V) product, wasted on skipped frames.
                newest = self._decode(*newest_message) or newest
            if newest is not None or time.monotonic_ns() >= deadline:
                break
        if newest is not None:
            self.counts.frames += 1
        self._refresh_counts()
        return newest

    def _refresh_counts(self) -> None:
        sub = self._sub.stats
        preview = self._preview.stats if self._preview is not None else None
        self.counts.decode_errors = (
            self._own_errors
            + self._retired_errors
            + sub.decode_errors
            + sub.version_mismatches
            + (preview.decode_errors + preview.version_mismatches if preview else 0)
        )
        self.counts.dropped = self._retired_gaps + sub.sequence_gaps

    def _note_socket_error(self) -> None:
        errors = self._sub.stats.decode_errors + self._sub.stats.version_mismatches
        if errors != self._sub_errors_seen:
            self._sub_errors_seen = errors
            self.last_error = f"bad message on {self.connect_endpoint}: {self._sub.stats.last_error}"

    def _note_stream(self, header: protocol.Header, now_ns: int) -> None:
        """Stream id bookkeeping shared by frames and heartbeats: a new id means the solver restarted."""
        if self._stream is not None and header.stream != self._stream:
            self.counts.restarts += 1
            self._restarted_at_ns = now_ns
            self._last_seq = None
            self._ask_describe()  # the new process may serve another model
            log.info("solver stream %x restarted as %x; describing again", self._stream, header.stream)
        self._stream = header.stream
        self._last_activity_ns = now_ns

    def _accept(self, msg, now_ns: int) -> bool:
        """Bookkeeping for one message; True for a vertex frame that fits the described model (cheap checks)."""
        if isinstance(msg, protocol.Heartbeat):
            self.counts.heartbeats += 1
            self.latest_heartbeat = msg
            self._note_stream(msg.header, now_ns)
            return False
        if isinstance(msg, protocol.RigWeights):
            if self.describe is not None and self.describe.rig is not None and msg.rig_hash == self.describe.rig.hash:
                self.latest_weights = msg
            return False
        if not isinstance(msg, protocol.VertexFrame):
            self._own_errors += 1
            return False
        self._note_stream(msg.header, now_ns)
        if self._last_seq is not None and msg.header.seq <= self._last_seq:
            return False  # a duplicate or a replayed old frame: never go back in time
        self._last_seq = msg.header.seq
        d = self.describe
        if d is None:
            return False
        if msg.topology_hash != d.topology_hash or (msg.encoding == "pca" and msg.model_id != d.model_id):
            if not self.describing:  # during a restart's re-describe this is expected, not an error
                self.counts.mismatched += 1
                self.last_error = (
                    f"frame topology {msg.topology_hash} / model {msg.model_id} differs from the "
                    f"described {d.topology_hash} / {d.model_id}; describing again"
                )
                self._ask_describe()
            return False
        if msg.model_id != d.model_id:
            self._ask_describe()  # same mesh, new model: still drawable, but the HUD must name it
        expected = (d.basis.shape[0],) if msg.encoding == "pca" else (d.rest.shape[0], 3)
        if msg.data.shape != expected:
            self.counts.mismatched += 1
            self.last_error = (
                f"verts/{msg.encoding} seq {msg.header.seq}: expected data of shape {list(expected)} "
                f"for model {d.model_id}, got {list(msg.data.shape)}"
            )
            return False
        return True

    def _decode(self, msg: protocol.VertexFrame, received_ns: int) -> SolvedFrame | None:
        vertices = decode_vertices(msg, self.describe)
        if not np.isfinite(vertices).all():
            self.counts.mismatched += 1
            self.last_error = f"verts/{msg.encoding} seq {msg.header.seq}: non-finite vertex positions"
            return None
        return SolvedFrame(
            vertices, msg, received_ns, latency_ms(msg.header, received_ns, time.time_ns()), msg.model_id
        )

    def _drain_preview(self) -> None:
        if self._preview is None:
            return
        while (msg := self._preview.recv(0)) is not None:
            if isinstance(msg, protocol.Preview):
                self.latest_preview, self.latest_preview_message = msg.image, msg
                self.counts.previews += 1

    def close(self) -> None:
        self._stop.set()
        self._worker.join(timeout=self.describe_timeout_ms / 1000 + 1)
        self._sub.close()
        if self._preview is not None:
            self._preview.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
