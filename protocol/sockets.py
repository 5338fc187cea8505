"""ZeroMQ sockets speaking the facecap protocol (PROTOCOL.md sections 2 and 8-10).

- `Publisher` (PUB, binds): live streams. Never blocks the sender: a subscriber that cannot keep
  up loses messages at its own queue, nobody else notices.
- `Subscriber` (SUB, connects): `latest_only=True` for viewers (ZMQ_CONFLATE: only the newest
  message is kept), `latest_only=False` for recorders (large receive queue). Counts decode
  errors, version mismatches, sequence gaps and stream restarts; knows when the sender went quiet.
- `Pusher` / `Puller` (PUSH/PULL): lossless offline transport; the sender waits instead of dropping.
- `ControlServer` (REP) / `ControlClient` (REQ): describe (whole or in parts), stats, ping, and the
  record control of a capture node. The server answers every request, garbage included, with a
  reply or an ErrorReply, and serves describe's heavy parts in chunks itself from the handler's
  describe; the client times out (longer for bigger replies) and reconnects.

Every helper takes an optional `curve` (protocol.curve.CurveServer on the binding side,
CurveClient on the connecting side). Endpoints may end in ":*" to bind an ephemeral port; the
bound address is then in `.endpoint`. Nothing here may block forever or let a bad message
escape as anything but a counted error.

Zero-copy: `encode()` returns a fresh immutable bytes object per message and the helpers hand
that object to pyzmq (zero-copy from 64 KiB up, copied below, where pyzmq would copy anyway), so a
producer may overwrite its numpy arrays right after `send()`. (Sending a numpy buffer itself with
copy=False is what corrupts queued frames; see tests/protocol/test_pitfalls.py.)
"""

import secrets
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import cast

import zmq

from common.errors import FacecapError, PeerUnavailable
from protocol.curve import CurveClient, CurveServer
from protocol.errors import ProtocolError
from protocol.header import Header, subject_prefix, topic_prefix
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    REQUEST_TYPES,
    DescribeReply,
    ErrorReply,
    Heartbeat,
    Message,
    Pong,
    Request,
    StatsReply,
    decode,
    encode,
    topic_of,
)
from protocol.parts import HEAVY_PARTS, MAX_CHUNK_BYTES, DescribePart, DescribePartRequest
from protocol.record import RecordCircle, RecordReply, RecordStart

FRAMES_ENDPOINT = "tcp://127.0.0.1:5550"
PREVIEW_ENDPOINT = "tcp://127.0.0.1:5551"
LOSSLESS_FRAMES_ENDPOINT = "tcp://127.0.0.1:5552"
VERTS_ENDPOINT = "tcp://127.0.0.1:5560"
CONTROL_ENDPOINT = "tcp://127.0.0.1:5561"
CAPTURE_CONTROL_ENDPOINT = "tcp://127.0.0.1:5553"

# PUB send queue per subscriber, in messages. 256 f32 vertex frames (V=5000) are ~15 MB and ~2 s
# at 120 fps: enough for a recorder to ride out a disk hiccup, small enough that a stalled client
# costs bounded memory; past it that subscriber (only) loses messages.
PUBLISH_HWM = 256
# Lossless SUB receive queue: a recorder drains it from a thread that does nothing else.
LOSSLESS_RCVHWM = 4096
# PUSH/PULL queue: the sender blocks when it is full, so this only smooths bursts.
PUSH_HWM = 64
# libzmq drops a peer that sends more than this (before allocating it): requests are ~100 bytes.
MAX_REQUEST_BYTES = 64 * 1024
HEARTBEAT_INTERVAL_S = 1.0  # a sender with nothing to send emits a heartbeat this often
STALE_AFTER_S = 3.0  # a receiver that heard nothing (not even a heartbeat) for this long is stale
# The timeout rule of PROTOCOL.md section 8: a request waits the base timeout plus 1 s per MiB of the reply
# it expects, i.e. it assumes a link of at least 8.4 Mbit/s.
TIMEOUT_MS_PER_MIB = 1000
DESCRIBE_ATTEMPTS = 3  # a describe in parts starts over this often when the model changes under it


def _copy(data: bytes) -> bool:
    # Below pyzmq's copy_threshold (64 KiB) copy=False copies anyway, and costs about twice as much
    # as copy=True (measured by bench/protocol.py: 7.9 vs 3.7 us at 60 KB); above it zero-copy is
    # 35x cheaper at 1 MB, and safe because `data` is a fresh immutable bytes object.
    return len(data) < zmq.COPY_THRESHOLD


def new_stream_id() -> int:
    """A random u64 for Header.stream, drawn once per node start."""
    return secrets.randbits(64)


def make_header(stream: int, seq: int, subject: str | None = None) -> Header:
    """A header stamped now (monotonic and wall clock), without timecode."""
    return Header(stream=stream, seq=seq, t_capture_ns=time.monotonic_ns(), t_wall_ns=time.time_ns(), subject=subject)


class EndpointError(FacecapError, OSError):
    """An endpoint that cannot be bound or connected (malformed, or the port is taken); names the endpoint."""


def _socket(
    kind: int, endpoint: str, bind: bool, curve, context, options: dict, subscribe: Iterable[bytes] = ()
) -> tuple[zmq.Socket, str]:
    context = context or zmq.Context.instance()
    sock = context.socket(kind)
    applied = False
    try:
        sock.linger = 0  # closing never waits for unsent messages (a dead peer must not hang shutdown)
        for option, value in options.items():
            sock.setsockopt(option, value)
        for prefix in subscribe:
            sock.setsockopt(zmq.SUBSCRIBE, prefix)
        if curve is not None:
            curve.apply(sock)
            applied = True
        try:
            if bind:
                sock.bind(endpoint)
                endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
            else:
                sock.connect(endpoint)
        except zmq.ZMQError as error:
            raise EndpointError(f"{endpoint}: cannot {'bind' if bind else 'connect'} ({error})") from None
    except Exception:
        if applied:
            curve.release(sock)
        sock.close(0)
        raise
    return sock, endpoint


class _Closing:
    _socks: list[zmq.Socket]
    _curve: CurveServer | CurveClient | None

    @property
    def _sock(self) -> zmq.Socket:
        return self._socks[0]

    @_sock.setter
    def _sock(self, sock: zmq.Socket) -> None:
        self._socks = [sock]

    def close(self) -> None:
        for sock in self._socks:
            if not sock.closed:
                sock.close(0)
                if self._curve is not None:
                    self._curve.release(sock)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- stream bookkeeping ---------------------------------------------------------------------------


@dataclass
class StreamStats:
    received: int = 0  # data messages decoded and delivered
    heartbeats: int = 0
    decode_errors: int = 0  # malformed messages (not counting version mismatches or unknown topics)
    version_mismatches: int = 0  # messages of an unsupported major version
    unknown_topics: int = 0  # well-formed messages of a topic this reader does not know (a newer minor's)
    other_subjects: int = 0  # messages of another subject than the one asked for, dropped after decoding
    sequence_gaps: int = 0  # messages known to be missing (in latest-only mode, includes conflated ones)
    gap_events: int = 0
    restarts: int = 0  # a topic's stream id changed: the sender restarted
    regressions: int = 0  # seq not above the last one on the same stream (duplicate or replay)
    last_error: str = ""


@dataclass
class StreamTracker:
    """Sequence, restart and liveness bookkeeping per topic for one receiving socket."""

    stale_after_s: float = STALE_AFTER_S
    # Heartbeats may reveal frames lost before a pause only when they share the data's socket (and so
    # its ordering); a latest-only subscriber reads them from a socket of their own.
    heartbeat_gaps: bool = True
    stats: StreamStats = field(default_factory=StreamStats)
    last: dict[str, tuple[int, int]] = field(default_factory=dict)  # topic -> (stream, seq)
    last_message_s: float | None = None
    last_data_s: float | None = None
    last_heartbeat: Heartbeat | None = None

    def error(self, error: ProtocolError) -> None:
        if error.field == "hdr.ver":
            self.stats.version_mismatches += 1
        elif error.field == "topic" and error.problem.startswith("unknown topic"):
            self.stats.unknown_topics += 1
        else:
            self.stats.decode_errors += 1
        self.stats.last_error = str(error)

    def observe(self, message: Message, now_s: float) -> None:
        self.last_message_s = now_s
        header = message.header
        if isinstance(message, Heartbeat):
            self.stats.heartbeats += 1
            self.last_heartbeat = message
            # The heartbeat repeats the sender's last data seq: data lost just before a pause shows here.
            for topic, (stream, seq) in self.last.items() if self.heartbeat_gaps else ():
                if stream == header.stream and header.seq > seq:
                    self._gap(header.seq - seq)
                    self.last[topic] = (stream, header.seq)
            return
        self.last_data_s = now_s
        self.stats.received += 1
        topic = topic_of(message)
        previous = self.last.get(topic)
        self.last[topic] = (header.stream, header.seq)
        if previous is None:
            return
        stream, seq = previous
        if stream != header.stream:
            self.stats.restarts += 1
        elif header.seq > seq + 1:
            self._gap(header.seq - seq - 1)
        elif header.seq <= seq:
            self.stats.regressions += 1

    def _gap(self, missing: int) -> None:
        self.stats.sequence_gaps += missing
        self.stats.gap_events += 1

    def stale(self, now_s: float) -> bool:
        """Nothing at all (not even a heartbeat) for stale_after_s: the sender is gone or the link is down."""
        return self.last_message_s is None or now_s - self.last_message_s > self.stale_after_s

    def idle(self, now_s: float) -> bool:
        """The sender is alive (heartbeats) but has sent no data for stale_after_s."""
        return not self.stale(now_s) and (self.last_data_s is None or now_s - self.last_data_s > self.stale_after_s)


class _Receiving(_Closing):
    tracker: StreamTracker
    _deliver_heartbeats: bool
    subject: str | None = None  # deliver only this subject's messages (Subscriber)

    def _recv_decoded(self, timeout_ms: int | None) -> tuple[Message, bytes, int] | None:
        """Next message to deliver with its raw bytes and receive time (monotonic ns), or None at the timeout."""
        deadline = None if timeout_ms is None else time.monotonic() + timeout_ms / 1000
        poller = getattr(self, "_poller", None)
        if poller is None:
            poller = self._poller = zmq.Poller()
            for sock in self._socks:
                poller.register(sock, zmq.POLLIN)
        while True:
            wait_ms = None if deadline is None else max(0, round((deadline - time.monotonic()) * 1000))
            ready = dict(poller.poll(wait_ms))
            if not ready:
                return None
            # Rotate the starting socket so one busy topic cannot starve the others.
            self._turn = (getattr(self, "_turn", 0) + 1) % len(self._socks)
            for sock in self._socks[self._turn :] + self._socks[: self._turn]:
                if sock not in ready:
                    continue
                data = sock.recv()
                t_recv_ns = time.monotonic_ns()
                try:
                    message = decode(data)
                except ProtocolError as error:
                    self.tracker.error(error)
                    continue
                if self.subject is not None and message.header.subject != self.subject:
                    self.tracker.stats.other_subjects += 1  # a 1.0 sender, or an empty-prefix subscription
                    continue
                self.tracker.observe(message, t_recv_ns / 1e9)
                if self._deliver_heartbeats or not isinstance(message, Heartbeat):
                    return message, data, t_recv_ns
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def recv(self, timeout_ms: int | None = 100) -> Message | None:
        """Next valid message, or None if none came within timeout_ms (None: wait forever)."""
        got = self._recv_decoded(timeout_ms)
        return None if got is None else got[0]

    def recv_with_bytes(self, timeout_ms: int | None = 100) -> tuple[Message, bytes, int] | None:
        """(message, its exact bytes, receive monotonic ns): for recorders that store what arrived."""
        return self._recv_decoded(timeout_ms)

    @property
    def stats(self) -> StreamStats:
        return self.tracker.stats

    @property
    def stale(self) -> bool:
        return self.tracker.stale(time.monotonic())

    @property
    def idle(self) -> bool:
        return self.tracker.idle(time.monotonic())


# --- live streams ---------------------------------------------------------------------------------


class Publisher(_Closing):
    """PUB socket for a live stream. `send` never blocks: past PUBLISH_HWM queued messages for a
    subscriber, ZeroMQ drops that subscriber's messages (silently; receivers see the seq gap)."""

    def __init__(
        self,
        endpoint: str = VERTS_ENDPOINT,
        bind: bool = True,
        curve: CurveServer | None = None,
        sndhwm: int = PUBLISH_HWM,
        context: zmq.Context | None = None,
        stream: int | None = None,
        subject: str | None = None,
    ):
        self._curve = curve
        self._sock, self.endpoint = _socket(zmq.PUB, endpoint, bind, curve, context, {zmq.SNDHWM: sndhwm})
        self.stream = new_stream_id() if stream is None else stream  # used by heartbeats before any data
        self.subject = subject  # put in heartbeats; data messages carry their own header
        self.sent = 0
        self.last_data_header: Header | None = None
        self._last_send_s = time.monotonic()

    def send(self, message: Message) -> int:
        """Encode and publish; returns the byte count. Heartbeats go through `heartbeat()` normally."""
        size = self.send_bytes(encode(message))
        if not isinstance(message, Heartbeat):
            self.last_data_header = message.header
        return size

    def send_bytes(self, data: bytes) -> int:
        """Publish an already-encoded message (a replayed recording): it must be one whole valid message."""
        self.sent += 1  # before the send: a peer that has the message and asks for stats finds it counted
        try:
            self._sock.send(data, zmq.NOBLOCK, copy=_copy(data))
        except zmq.Again:  # only with XPUB_NODROP, which we never set; keep the never-block promise anyway
            self.sent -= 1
            return 0
        self._last_send_s = time.monotonic()
        return len(data)

    def heartbeat(self, node: str, state: str) -> int:
        """Send a Heartbeat whose seq repeats the last data seq (0 before any data), so it is never a gap."""
        last = self.last_data_header
        header = make_header(
            self.stream if last is None else last.stream, 0 if last is None else last.seq, self.subject
        )
        if last is not None:
            header.timecode = last.timecode
        return self.send(Heartbeat(header, node, state))

    def heartbeat_if_idle(self, node: str, state: str, interval_s: float = HEARTBEAT_INTERVAL_S) -> bool:
        """Call from the sender's loop: emits a heartbeat when nothing went out for interval_s."""
        if time.monotonic() - self._last_send_s < interval_s:
            return False
        self.heartbeat(node, state)
        return True


class Subscriber(_Receiving):
    """SUB socket(s). `topics`: topic strings to receive (None: all). Heartbeats are always subscribed
    and tracked, but only returned by recv() if "heartbeat" is in `topics` (or topics is None).

    latest_only=True keeps only the newest message of each topic (ZMQ_CONFLATE), which a viewer
    wants. libzmq's CONFLATE conflates the outgoing subscriptions too, so a conflating socket with
    two subscriptions may end up with neither (measured with libzmq 4.3.5; see the tests): hence one
    conflating socket per topic, plus a small plain socket for heartbeats. With topics=None one
    conflating socket takes everything (a heartbeat then replaces data only while the sender is idle).
    A binding latest-only subscriber takes exactly one data topic and no heartbeats (two sockets
    cannot bind one endpoint), so its staleness follows data alone.
    latest_only=False: one socket keeping up to `rcvhwm` messages (LOSSLESS_RCVHWM by default, 0 =
    unbounded as in ZeroMQ), for a recorder; lossless only while the reader keeps up and the publisher's
    queue (PUBLISH_HWM) holds.
    `subject`: only that subject's messages. With topics given the socket filters by subject_prefix
    (messages from 1.0 senders, which name no subject, then never arrive); with topics=None it takes
    everything and drops other subjects after decoding (counted in stats.other_subjects).
    """

    def __init__(
        self,
        endpoint: str = VERTS_ENDPOINT,
        topics: Iterable[str] | None = None,
        latest_only: bool = True,
        curve: CurveClient | None = None,
        bind: bool = False,
        rcvhwm: int | None = None,
        context: zmq.Context | None = None,
        stale_after_s: float = STALE_AFTER_S,
        subject: str | None = None,
    ):
        data_topics = None if topics is None else sorted(set(topics) - {Heartbeat.TOPIC})
        if bind and latest_only and data_topics is not None and len(data_topics) != 1:
            raise ValueError(
                "a binding latest-only Subscriber takes exactly one data topic (its sockets cannot "
                "share one bound endpoint); connect instead, or use latest_only=False"
            )
        self._curve = curve
        self.topics = None if topics is None else sorted(set(topics))
        self.latest_only = latest_only
        self._deliver_heartbeats = self.topics is None or Heartbeat.TOPIC in self.topics
        self.tracker = StreamTracker(stale_after_s, heartbeat_gaps=not latest_only)
        self.subject = subject

        def prefix(topic):
            return topic_prefix(topic) if subject is None else subject_prefix(topic, subject)

        if self.topics is None or data_topics is None:
            groups = [[b""]]
        elif latest_only and bind:
            groups = [[prefix(data_topics[0])]]  # no heartbeat socket: staleness then follows data only
        elif latest_only:
            groups = [[prefix(t)] for t in data_topics] + [[prefix(Heartbeat.TOPIC)]]
        else:
            groups = [[prefix(t) for t in sorted(set(self.topics) | {Heartbeat.TOPIC})]]
        self._socks = []
        try:
            for prefixes in groups:
                conflate = latest_only and prefixes != [prefix(Heartbeat.TOPIC)]
                queue = LOSSLESS_RCVHWM if rcvhwm is None else rcvhwm
                options = {zmq.CONFLATE: 1} if conflate else {zmq.RCVHWM: queue}
                options[zmq.MAXMSGSIZE] = MAX_MESSAGE_BYTES
                sock, self.endpoint = _socket(zmq.SUB, endpoint, bind, curve, context, options, prefixes)
                self._socks.append(sock)
        except Exception:
            self.close()
            raise


# --- lossless offline transport -------------------------------------------------------------------


class SendTimeout(PeerUnavailable, TimeoutError):
    """A lossless send could not be queued in time: no receiver, or it stopped reading."""


class Pusher(_Closing):
    """PUSH socket (binds by default): every message reaches a puller or send() waits for one."""

    def __init__(
        self,
        endpoint: str = LOSSLESS_FRAMES_ENDPOINT,
        bind: bool = True,
        curve: CurveServer | None = None,
        sndhwm: int = PUSH_HWM,
        context: zmq.Context | None = None,
    ):
        self._curve = curve
        self._sock, self.endpoint = _socket(zmq.PUSH, endpoint, bind, curve, context, {zmq.SNDHWM: sndhwm})
        self.sent = 0

    def send(self, message: Message, timeout_ms: int | None = 10_000) -> int:
        """Queue one message, waiting up to timeout_ms (None: forever) for room; raises SendTimeout."""
        data = encode(message)
        if not self._sock.poll(timeout_ms, zmq.POLLOUT):
            raise SendTimeout(
                f"{self.endpoint}: no puller took a message for {timeout_ms} ms "
                f"(is the receiving node running and connected?)"
            )
        self.sent += 1  # counted before it leaves, as in Publisher.send_bytes
        try:
            self._sock.send(data, copy=_copy(data))  # type: ignore[call-overload]  # pyzmq's stubs want a literal
        except BaseException:
            self.sent -= 1
            raise
        return len(data)


class Puller(_Receiving):
    """PULL socket (connects by default) with the same bookkeeping as Subscriber."""

    def __init__(
        self,
        endpoint: str = LOSSLESS_FRAMES_ENDPOINT,
        bind: bool = False,
        curve: CurveClient | None = None,
        rcvhwm: int = PUSH_HWM,
        context: zmq.Context | None = None,
        stale_after_s: float = STALE_AFTER_S,
        deliver_heartbeats: bool = False,
    ):
        self._curve = curve
        self._sock, self.endpoint = _socket(
            zmq.PULL, endpoint, bind, curve, context, {zmq.RCVHWM: rcvhwm, zmq.MAXMSGSIZE: MAX_MESSAGE_BYTES}
        )
        self._deliver_heartbeats = deliver_heartbeats
        self.tracker = StreamTracker(stale_after_s)


# --- control --------------------------------------------------------------------------------------


@dataclass
class ControlCounters:
    requests: int = 0
    bad_requests: int = 0  # undecodable, not a request, or unknown kind: answered with ErrorReply
    handler_errors: int = 0  # the handler raised: answered with ErrorReply "internal"
    parts_served: int = 0  # req.describe.part chunks answered
    largest_reply_bytes: int = 0  # what the timeout rule of PROTOCOL.md section 8 has to cover
    last_error: str = ""


class ControlServer(_Closing):
    """REP socket. `handler(request) -> reply message` answers the requests of its node (describe,
    stats, ping on a solver; the record requests on a capture node); a handler returning None means
    "not supported here" (ErrorReply unknown-request; ping is answered by the server itself). Every
    request gets exactly one reply, so a bad client can never wedge the REP state machine.

    Describe in parts is the server's own work: for `req.describe` with `omit` it strips the named
    parts from the handler's reply, and it answers `req.describe.part` from the handler's current
    describe (the part bytes cached per model and topology), so a handler only ever builds a whole
    DescribeReply. Use it from one thread: call poll() in your loop, or serve()/start() in a thread.
    """

    def __init__(
        self,
        handler: Callable[[Message], Message | None],
        endpoint: str = CONTROL_ENDPOINT,
        bind: bool = True,
        curve: CurveServer | None = None,
        context: zmq.Context | None = None,
        stream: int | None = None,
        node: str = "solver",
        subject: str | None = None,
    ):
        self._curve = curve
        self._sock, self.endpoint = _socket(
            zmq.REP, endpoint, bind, curve, context, {zmq.MAXMSGSIZE: MAX_REQUEST_BYTES}
        )
        self.handler = handler
        self.stream = new_stream_id() if stream is None else stream
        self.node = node
        self.subject = subject
        self.counters = ControlCounters()
        self._part_cache: tuple[tuple[str, str], dict[str, bytes]] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def header(self) -> Header:
        """A reply header: this server's stream id, its request count as seq, its subject."""
        return make_header(self.stream, self.counters.requests, self.subject)

    def poll(self, timeout_ms: int = 100) -> bool:
        """Answer at most one request; returns whether one came."""
        if not self._sock.poll(timeout_ms, zmq.POLLIN):
            return False
        parts = self._sock.recv_multipart()
        self.counters.requests += 1
        reply = self._answer(parts)
        try:
            data = encode(reply)
        except Exception as error:  # the handler returned something that cannot travel
            self.counters.handler_errors += 1
            self.counters.last_error = f"reply not encodable: {type(error).__name__}: {error}"
            data = encode(ErrorReply(self.header(), "internal", self.counters.last_error))
        self.counters.largest_reply_bytes = max(self.counters.largest_reply_bytes, len(data))
        self._sock.send(data)
        return True

    def _answer(self, parts: list[bytes]) -> Message:
        if len(parts) != 1:
            return self._bad("bad-request", f"expected a single-part message, got {len(parts)} parts")
        try:
            request = decode(parts[0])
        except ProtocolError as error:
            if error.field == "hdr.ver":
                return self._bad("unsupported-version", str(error))
            if error.field == "topic":
                return self._bad("unknown-request", str(error))
            return self._bad("bad-request", str(error))
        if not isinstance(request, REQUEST_TYPES):
            return self._bad("bad-request", f"topic {topic_of(request)!r} is not a request (req.*)")
        try:
            if isinstance(request, DescribePartRequest):
                return self._describe_part(request)
            reply = self.handler(request)
        except Exception as error:  # a handler bug must cost one request, not the control socket
            self.counters.handler_errors += 1
            self.counters.last_error = f"{type(error).__name__}: {error}"
            return ErrorReply(self.header(), "internal", f"{request.kind} failed: {type(error).__name__}: {error}")
        if reply is None:
            if request.kind == "ping":
                return Pong(self.header(), self.node)
            return self._bad("unknown-request", f"{request.kind!r} is not supported by this {self.node}")
        if isinstance(request, Request) and request.omit and isinstance(reply, DescribeReply):
            reply = reply.without(request.omit)
        return reply

    def _describe_part(self, request: DescribePartRequest) -> Message:
        describe = cast(DescribeReply | None, self.handler(Request(request.header, "describe")))
        if describe is None:
            return self._bad("unknown-request", f"describe is not supported by this {self.node}")
        if request.name not in HEAVY_PARTS:
            return self._bad("bad-request", f"no part {request.name!r}: the parts are {', '.join(HEAVY_PARTS)}")
        key = (describe.model_id, describe.topology_hash)
        if self._part_cache is None or self._part_cache[0] != key:
            self._part_cache = (key, {})  # one model at a time: a solver serves one
        cache = self._part_cache[1]
        if request.name not in cache:
            cache[request.name] = describe.part_bytes(request.name)
        data = cache[request.name]
        if request.offset > len(data):
            return self._bad(
                "bad-request", f"offset {request.offset} is past the end of {request.name} ({len(data)} bytes)"
            )
        self.counters.parts_served += 1
        chunk = data[request.offset : request.offset + request.count]
        return DescribePart(self.header(), *key, request.name, request.offset, len(data), chunk)

    def _bad(self, code: str, message: str) -> ErrorReply:
        self.counters.bad_requests += 1
        self.counters.last_error = message
        return ErrorReply(self.header(), code, message)

    def serve(self, poll_ms: int = 100) -> None:
        """Answer requests until stop() (from any thread); the socket is used only by this thread."""
        while not self._stop.is_set():
            self.poll(poll_ms)

    def start(self) -> "ControlServer":
        self._thread = threading.Thread(target=self.serve, name=f"control {self.endpoint}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def close(self) -> None:
        self.stop()
        super().close()


class ControlTimeout(PeerUnavailable, TimeoutError):
    """The control server did not answer within the timeout, after every retry."""


class RemoteError(FacecapError, RuntimeError):
    """The control server answered with an ErrorReply."""

    def __init__(self, reply: ErrorReply):
        self.reply = reply
        super().__init__(f"{reply.code}: {reply.message}")


class _ModelChanged(Exception):
    """A describe.part reply belongs to another model than the describe being assembled."""


class ControlClient(_Closing):
    """REQ socket with a timeout. A REQ socket that sent and never got a reply is stuck (it refuses
    to send again), so on a timeout the client closes it, opens a fresh one and retries.
    One request is in flight at a time (REQ allows no other); use one client per thread."""

    def __init__(
        self,
        endpoint: str = CONTROL_ENDPOINT,
        timeout_ms: int = 1000,
        retries: int = 2,
        curve: CurveClient | None = None,
        context: zmq.Context | None = None,
        subject: str | None = None,
    ):
        self.target = endpoint
        self.timeout_ms = timeout_ms
        self.retries = retries
        self._curve = curve
        self._context = context
        self.stream = new_stream_id()
        self.subject = subject
        self.seq = 0
        self.reconnects = 0
        self._sock, self.endpoint = self._open()

    def _open(self) -> tuple[zmq.Socket, str]:
        return _socket(zmq.REQ, self.target, False, self._curve, self._context, {zmq.MAXMSGSIZE: MAX_MESSAGE_BYTES})

    def header(self) -> Header:
        """The next request's header; each call uses up one request seq."""
        header = make_header(self.stream, self.seq, self.subject)
        self.seq += 1
        return header

    def request(self, request: str | Message, expect_bytes: int = 0) -> Message:
        """Send a request (a kind such as "stats", or a request message) and return the decoded reply,
        ErrorReply included. Waits timeout_ms plus 1 s per MiB of `expect_bytes`; raises ControlTimeout."""
        if isinstance(request, str):
            request = Request(self.header(), request)
        data = encode(request)
        wait_ms = self.timeout_ms + round(expect_bytes * TIMEOUT_MS_PER_MIB / 2**20)
        for attempt in range(self.retries + 1):
            if attempt:
                self._reconnect()
            self._sock.send(data)
            if self._sock.poll(wait_ms, zmq.POLLIN):
                return decode(self._sock.recv())
        self._reconnect()  # leave a usable socket behind for the next call
        raise ControlTimeout(
            f"{self.target}: no reply to {topic_of(request)} within {wait_ms} ms after "
            f"{self.retries + 1} tries (is the node running? right endpoint and CURVE keys?)"
        )

    def _reconnect(self) -> None:
        self._sock.close(0)
        self._sock, self.endpoint = self._open()
        self.reconnects += 1

    def _expect(self, request: str | Message, reply_type, expect_bytes: int = 0):
        reply = self.request(request, expect_bytes)
        if isinstance(reply, ErrorReply):
            raise RemoteError(reply)
        if not isinstance(reply, reply_type):
            asked = request if isinstance(request, str) else cast(Request, request).kind
            raise ProtocolError(
                "topic", f"expected a {reply_type.TOPIC!r} reply to req.{asked}, got {topic_of(reply)!r}"
            )
        return reply

    def describe(self, parts: bool = True, chunk_bytes: int = MAX_CHUNK_BYTES) -> DescribeReply:
        """The solver's describe. The heavy parts are left out of the first reply and fetched in chunks of
        `chunk_bytes` (PROTOCOL.md section 8), so each reply stays small on any link; parts=False returns
        without them (triangles, rest, basis, mean None; their dtype and shape in `.parts`). A 1.0 server
        ignores the omission and sends everything at once. The assembled reply is decoded again, so it
        passes every reader check (shapes, topology hash) a whole describe would."""
        if not 1 <= chunk_bytes <= MAX_CHUNK_BYTES:
            raise ValueError(f"chunk_bytes must be in [1, {MAX_CHUNK_BYTES}], got {chunk_bytes}")
        for _ in range(DESCRIBE_ATTEMPTS):
            lite = self._expect(Request(self.header(), "describe", HEAVY_PARTS), DescribeReply)
            if not parts:
                return lite
            try:
                whole = lite
                for name in HEAVY_PARTS:
                    if getattr(whole, name) is None:
                        whole = whole.with_part(name, self._fetch_part(whole, name, chunk_bytes))
            except _ModelChanged:
                continue  # the solver loaded another model meanwhile: start over with its describe
            return cast(DescribeReply, decode(encode(whole)))
        raise ControlTimeout(f"{self.target}: the model changed during {DESCRIBE_ATTEMPTS} describes in a row")

    def _fetch_part(self, describe: DescribeReply, name: str, chunk_bytes: int) -> bytes:
        total = describe.parts[name].nbytes
        data = bytearray()
        while len(data) < total:
            count = min(chunk_bytes, total - len(data))
            request = DescribePartRequest(self.header(), name, len(data), count)
            chunk = self._expect(request, DescribePart, expect_bytes=count)
            if (chunk.model_id, chunk.topology_hash) != (describe.model_id, describe.topology_hash):
                raise _ModelChanged
            if chunk.name != name or chunk.offset != len(data) or chunk.total != total or len(chunk.data) != count:
                raise ProtocolError(
                    "body.data",
                    f"asked {count} bytes of {name} at {len(data)} of {total}, got {len(chunk.data)} of "
                    f"{chunk.name} at {chunk.offset} of {chunk.total}",
                )
            data += chunk.data
        return bytes(data)

    def stats(self) -> StatsReply:
        return self._expect("stats", StatsReply)

    def ping(self) -> Pong:
        return self._expect("ping", Pong)

    # Record control, on a capture node's control socket (CAPTURE_CONTROL_ENDPOINT). A refusal is a
    # RecordReply with accepted=False, not an exception: it says why and which take is concerned.
    def record_start(self, slate: str, take: int | None = None, description: str | None = None) -> RecordReply:
        return self._expect(RecordStart(self.header(), slate, take, description), RecordReply)

    def record_stop(self) -> RecordReply:
        return self._expect("record.stop", RecordReply)

    def record_state(self) -> RecordReply:
        return self._expect("record.state", RecordReply)

    def record_circle(self, slate: str, take: int, circled: bool = True) -> RecordReply:
        return self._expect(RecordCircle(self.header(), slate, take, circled), RecordReply)
