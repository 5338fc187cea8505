"""Online mode: receive frames, solve the newest one, publish vertex frames, answer the control socket.

Three threads, each owning its protocol.sockets helper (ZeroMQ sockets are not thread-safe):
- receive: drains the frame socket, decodes and checks each message, and drops it into a one-slot
  "latest" holder (a newer frame replaces an unsolved one, which is counted as skipped), or, in
  lossless mode, into a bounded FIFO that is solved completely and in order;
- solve: takes from the holder, runs the model, publishes every requested encoding, sends heartbeats
  when idle;
- control: REP socket answering describe / stats / ping without ever waiting on the solve loop.
This module must never queue stale work in latest mode, and never let one bad message stop the node.
"""

import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zmq

from protocol import DescribeReply, Frame, Header, Pong, Request, RigWeights, StatsReply
from protocol.curve import CurveClient, CurveServer
from protocol.sockets import (
    CONTROL_ENDPOINT,
    FRAMES_ENDPOINT,
    VERTS_ENDPOINT,
    ControlServer,
    EndpointError,
    Publisher,
    Puller,
    Subscriber,
    new_stream_id,
)
from solver_node.confidence import ConfidenceScorer
from solver_node.frames import vertex_frames
from solver_node.model import SolverModel
from solver_node.rig import RigOutput, frame_time_s, parse_vertex_filter, parse_weight_filter, vertex_filter
from solver_node.stats import NodeStats

log = logging.getLogger("solver_node.online")

POLL_MS = 100  # how often idle threads look at the stop flag
SAME_HOST_LATENCY_LIMIT_NS = 3600 * 10**9  # a larger capture-to-publish gap means clocks of different hosts


# Lossless mode queues this many vertex frames per subscriber (~170 MB at 7k vertices f32, about a
# minute at 30 fps) before ZeroMQ drops for that subscriber alone: a stalled client then shows
# sequence gaps instead of growing the solver's memory without bound (measured: +240 MB per 3000 frames).
LOSSLESS_PUBLISH_HWM = 2048


@dataclass
class OnlineConfig:
    frames: str = FRAMES_ENDPOINT
    publish: str = VERTS_ENDPOINT
    control: str = CONTROL_ENDPOINT
    encodings: list[str] = field(default_factory=lambda: ["f32"])
    lossless: bool = False  # solve every frame in order instead of only the newest
    frames_pattern: str = "sub"  # "sub" (capture PUB) or "pull" (capture PUSH, lossless offline)
    frames_bind: bool = False  # capture normally binds; bind here when the sender connects
    heartbeat_s: float = 1.0
    max_batch: int = 1  # lossless mode: solve up to this many queued frames in one run
    lossless_queue: int = 64  # frames held before the receiver pushes back on the socket
    # CURVE: the server config secures the sockets we bind (vertex stream, control); the client config
    # the frame socket when we connect to the capture node (a server config when --connect-bind).
    server_curve: CurveServer | None = None
    frames_curve: CurveClient | CurveServer | None = None
    # The rig (when the model has one): rig/weights per solved frame, One Euro filtered per region group.
    rig: bool = True
    rig_filter: str = "default"  # solver_node.filtering.FilterSettings.parse: off | default | eyes=4:1,...
    vertex_filter: str = "off"  # the same on vertices (f32/f16 frames); off: per-frame solves are stable


class LatestSlot:
    """Holds at most one item; put() returns the item it displaced (a frame that will now never be solved)."""

    def __init__(self):
        self._item = None
        self._cond = threading.Condition()

    def put(self, item):
        with self._cond:
            displaced, self._item = self._item, item
            self._cond.notify()
        return displaced

    def take(self, timeout_s: float):
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout_s)
            item, self._item = self._item, None
        return item


class OnlineSolver:
    """Start with start(); actual endpoints (after binding "tcp://127.0.0.1:*") are in .endpoints."""

    node_name = "solver"

    def __init__(self, model: SolverModel, config: OnlineConfig, context: zmq.Context | None = None):
        if config.frames_pattern not in ("sub", "pull"):
            raise ValueError(f"frames_pattern {config.frames_pattern!r}: expected 'sub' or 'pull'")
        self.model = model
        self.card = model.card
        self.config = config
        self.scorer = ConfidenceScorer.from_card(self.card)
        self.rig = RigOutput.from_card(self.card, parse_weight_filter(config.rig_filter)) if config.rig else None
        self.vertex_filter_settings = parse_vertex_filter(config.vertex_filter)
        self._vertex_filter = vertex_filter(self.card, self.vertex_filter_settings)
        self._rig_ms: deque[float] = deque(maxlen=1000)  # the rig solve's share of solve_ms
        self.stats = NodeStats()
        self.stream_id = new_stream_id()
        self.seq = 0
        self.endpoints: dict[str, str] = {}
        self._context = context or zmq.Context.instance()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._slot = LatestSlot()
        self._fifo: queue.Queue = queue.Queue(maxsize=max(1, config.lossless_queue))
        self._expected_hw = tuple(self.card.input_hw)
        self._errors_logged: dict[str, int] = {}
        self._frames = self._publisher = self._control = None

    # --- lifecycle ---------------------------------------------------------------------------------

    def start(self) -> "OnlineSolver":
        cfg = self.config
        self.model.warm_up(sorted({1} | ({cfg.max_batch} if cfg.lossless else set())))
        try:
            if cfg.frames_pattern == "sub":
                # The receive thread keeps only the newest frame itself (and counts what it replaces), so
                # the socket is not conflated: latest mode gets a short queue, so that a starved receiver
                # loses old frames (seen as sequence gaps) rather than handing stale ones on; lossless a
                # deep one.
                self._frames = Subscriber(
                    cfg.frames,
                    [Frame.TOPIC],
                    latest_only=False,
                    curve=cfg.frames_curve,
                    bind=cfg.frames_bind,
                    rcvhwm=0 if cfg.lossless else 4,
                    context=self._context,
                )
            else:
                self._frames = Puller(
                    cfg.frames,
                    bind=cfg.frames_bind,
                    curve=cfg.frames_curve,
                    rcvhwm=max(1, cfg.lossless_queue),
                    context=self._context,
                )
            self._publisher = Publisher(
                cfg.publish,
                curve=cfg.server_curve,
                context=self._context,
                stream=self.stream_id,
                sndhwm=LOSSLESS_PUBLISH_HWM if cfg.lossless else 256,
            )
            self._control = ControlServer(
                self._handle_request,
                cfg.control,
                curve=cfg.server_curve,
                context=self._context,
                stream=self.stream_id,
                node=self.node_name,
            )
        except (EndpointError, zmq.ZMQError) as error:
            self._close_sockets()
            raise EndpointError(
                f"cannot open solver sockets (frames {cfg.frames}, publish {cfg.publish}, "
                f"control {cfg.control}): {error}"
            ) from None
        self.endpoints = {
            "frames": self._frames.endpoint,
            "publish": self._publisher.endpoint,
            "control": self._control.endpoint,
        }
        for target, name in (
            (self._receive_loop, "receive"),
            (self._solve_loop, "solve"),
            (self._control_loop, "control"),
        ):
            thread = threading.Thread(target=self._guard, args=(target,), name=f"solver-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        log.info(
            "solver online: %s; frames %s (%s%s), vertices %s %s, control %s",
            self.model.describe(),
            self.endpoints["frames"],
            cfg.frames_pattern,
            ", lossless" if cfg.lossless else ", latest-only",
            self.endpoints["publish"],
            cfg.encodings,
            self.endpoints["control"],
        )
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout_s)
        self._close_sockets()

    def wait(self, stop: threading.Event) -> bool:
        """Block until `stop` is set (the CLI's signal handler sets it) or a thread died; False if one died."""
        clean = True
        while not stop.wait(0.2):
            if not all(t.is_alive() for t in self._threads):
                clean = False
                break
        self.stop()
        return clean

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _close_sockets(self):
        for helper in (self._frames, self._publisher, self._control):
            if helper is not None:
                helper.close()

    def _guard(self, target):
        try:
            target()
        except Exception:
            log.exception("solver thread %s failed; stopping the node", threading.current_thread().name)
            self._stop.set()

    def _warn(self, kind: str, message: str) -> None:
        # First occurrence and then every hundredth: a flood of garbage must not flood the log too.
        n = self._errors_logged.get(kind, 0)
        self._errors_logged[kind] = n + 1
        if n % 100 == 0:
            log.warning("%s (%d so far)", message, n + 1)

    # --- receive -----------------------------------------------------------------------------------

    def _receive_loop(self):
        lossless = self.config.lossless
        seen_errors = 0
        while not self._stop.is_set():
            message = self._frames.recv(POLL_MS)
            tracked = self._frames.stats
            if tracked.decode_errors + tracked.version_mismatches != seen_errors:
                seen_errors = tracked.decode_errors + tracked.version_mismatches
                self._warn("bad", f"dropped a bad message on the frame socket: {tracked.last_error}")
            if message is None:
                continue
            frame = self._check_frame(message)
            if frame is None:
                continue
            self.stats.received()
            if lossless:
                while not self._stop.is_set():
                    try:
                        self._fifo.put(frame, timeout=POLL_MS / 1000)
                        break
                    except queue.Full:
                        continue
            elif self._slot.put(frame) is not None:
                self.stats.count("frames_skipped")

    def _check_frame(self, message) -> Frame | None:
        if type(message) is not Frame:
            self.stats.count("drops_wrong_topic")
            self._warn("topic", f"dropped a {type(message).__name__} on the frame socket; expected frame")
            return None
        image = message.image
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        if image.shape != self._expected_hw:
            self.stats.count("drops_wrong_size")
            self._warn(
                "size",
                f"dropped frame seq {message.header.seq}: image {list(message.image.shape)}, this "
                f"model takes {self._expected_hw[0]}x{self._expected_hw[1]} gray (card input_hw); "
                f"set the capture node's output size to match",
            )
            return None
        message.image = image
        return message

    # --- solve and publish -------------------------------------------------------------------------

    def _next_batch(self, timeout_s: float) -> list[Frame]:
        if not self.config.lossless:
            frame = self._slot.take(timeout_s)
            return [] if frame is None else [frame]
        try:
            batch = [self._fifo.get(timeout=timeout_s)]
        except queue.Empty:
            return []
        while len(batch) < self.config.max_batch:
            try:
                batch.append(self._fifo.get_nowait())
            except queue.Empty:
                break
        return batch

    def _solve_loop(self):
        heartbeat_s = self.config.heartbeat_s
        while not self._stop.is_set():
            batch = self._next_batch(min(POLL_MS / 1000, heartbeat_s))
            if batch:
                self._solve_and_publish(batch)
            elif self._publisher.heartbeat_if_idle(self.node_name, "waiting-for-frames", heartbeat_s):
                self.stats.count("heartbeats_sent")
        self._publisher.heartbeat(self.node_name, "stopping")

    def _solve_and_publish(self, batch: list[Frame]):
        images = np.stack([f.image for f in batch])
        t0 = time.monotonic_ns()
        try:
            vertices, coeffs = self.model.solve(images)
        except Exception as error:  # a runtime failure on one frame must not end the session
            self.stats.count("solve_errors", len(batch))
            self._warn("solve", f"solve failed for {len(batch)} frame(s): {type(error).__name__}: {error}")
            return
        solve_ns = time.monotonic_ns() - t0
        confidence = self.scorer.score(coeffs)
        # Build and count the whole batch before the first message leaves: a client that has received a
        # vertex frame and then asks `stats` must find it counted (the guarantee in solver_node/stats.py).
        outgoing, e2e_ms = [], []
        for i, frame in enumerate(batch):
            src = frame.header
            # The subject is the capture node's (PROTOCOL.md section 4): the vertices are that actor's face.
            header = Header(
                self.stream_id, self.seq, src.t_capture_ns, src.t_wall_ns, src.timecode, subject=src.subject
            )
            t_s = frame_time_s(src) if self.rig is not None or self._vertex_filter is not None else 0.0
            solved = vertices[i] if self._vertex_filter is None else self._vertex_filter(vertices[i], t_s)
            t_publish_ns = time.monotonic_ns()
            outgoing += vertex_frames(
                self.config.encodings,
                header,
                solved,
                coeffs[i],
                solve_ns=solve_ns // len(batch),
                t_publish_ns=t_publish_ns,
                model_id=self.card.model_id,
                topology=self.card.topology_hash,
                source_stream=src.stream,
                source_seq=src.seq,
                confidence=float(confidence[i]),
            )
            if self.rig is not None:
                outgoing.append(self._rig_frame(header, solved, t_s, solve_ns // len(batch), src, confidence[i]))
            self.seq += 1
            gap_ns = t_publish_ns - src.t_capture_ns
            if 0 <= gap_ns < SAME_HOST_LATENCY_LIMIT_NS:
                e2e_ms.append(gap_ns / 1e6)
        self.stats.solved(len(batch), solve_ns / 1e6, e2e_ms, confidence.tolist(), len(outgoing))
        for message in outgoing:
            self._publisher.send(message)

    def _rig_frame(self, header, vertices, t_s, solve_ns, src, confidence) -> RigWeights:
        t0 = time.monotonic_ns()
        weights = self.rig.weights(vertices, t_s)
        rig_ns = time.monotonic_ns() - t0
        self._rig_ms.append(rig_ns / 1e6)
        return RigWeights(
            header,
            weights,
            solve_ns=solve_ns + rig_ns,
            t_publish_ns=time.monotonic_ns(),
            model_id=self.card.model_id,
            rig_hash=self.rig.rig.hash,
            source_stream=src.stream,
            source_seq=src.seq,
            confidence=float(confidence),
        )

    # --- control -----------------------------------------------------------------------------------

    def _control_loop(self):
        while not self._stop.is_set():
            self._control.poll(POLL_MS)

    def _handle_request(self, request: Request):
        """ControlServer handler: it answers undecodable or unknown requests itself."""
        header = self._control.header()
        if request.kind == "ping":
            return Pong(header, self.node_name)
        if request.kind == "stats":
            return StatsReply(header, self.stats_dict())
        if request.kind == "describe":
            return self.describe_reply(header)
        return None

    def stats_dict(self) -> dict:
        out = self.stats.snapshot()
        if self._frames is not None:
            tracked = self._frames.stats
            out.update(
                {
                    "drops_bad_message": tracked.decode_errors,
                    "drops_bad_version": tracked.version_mismatches,
                    "frames_lost": tracked.sequence_gaps,
                    "source_restarts": tracked.restarts,
                    "source_heartbeats": tracked.heartbeats,
                    "source_regressions": tracked.regressions,
                }
            )
        if self._control is not None:
            counters = self._control.counters
            out.update(
                {
                    "control_requests": counters.requests,
                    "control_errors": counters.bad_requests + counters.handler_errors,
                }
            )
        if self._publisher is not None:
            out["messages_sent"] = self._publisher.sent
        if self.rig is not None:
            rig_ms = list(self._rig_ms)
            out["rig_solve_ms_p50"] = float(np.percentile(rig_ms, 50)) if rig_ms else float("nan")
        out.update(
            {
                "node": self.node_name,
                "mode": "lossless" if self.config.lossless else "latest",
                "provider": self.model.provider,
                "model_id": self.card.model_id,
                "quantization": self.model.quantization,
                "encodings": ",".join(self.config.encodings),
                "last_seq": self.seq - 1,
                **self.model.stats_fields(),
            }
        )
        return out

    def describe_reply(self, header: Header) -> DescribeReply:
        c = self.card
        meta = {
            "actor": c.actor,
            "provider": self.model.provider,
            "quantization": self.model.quantization,
            "train_rmse_mm": repr(c.train_rmse_mm),
            "val_rmse_mm": repr(c.val_rmse_mm),
            "confidence_threshold": repr(c.confidence_threshold),
            "model_file": self.model.run_path.name,
            "mode": "lossless" if self.config.lossless else "latest",
            "vertex_filter": self.vertex_filter_settings.text(),
        }
        if self.rig is not None:
            meta.update(self.rig.describe_meta())
        return DescribeReply(
            header,
            c.model_id,
            c.topology_hash,
            c.units,
            c.triangles,
            c.rest,
            c.basis,
            c.mean,
            c.mask,
            tuple(c.crop),
            tuple(c.source_size),
            tuple(c.input_hw),
            dict(c.regions),
            [f"verts/{e}" for e in self.config.encodings] + ([RigWeights.TOPIC] if self.rig is not None else []),
            meta,
            self.rig.rig if self.rig is not None else None,
        )
