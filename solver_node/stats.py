"""Thread-safe counters and rolling timings for the online node's `stats` reply.

Written by the receive and solve threads, read by the control thread. It must never block for long:
every method holds the lock only to append or copy.

Ordering guarantee: a vertex frame is counted before it is sent. The solve thread adds a batch to
`frames_solved`, `messages_published` and `last_seq` (and the publisher adds it to `messages_sent`) before
the first of its messages leaves the socket, so a client that has received a vertex frame and then asks
`stats` always finds that frame counted; in lossless mode, once it has received every frame it sent, the
counters equal its own counts exactly, with no wait. The converse does not hold: a frame may be counted a
moment before it arrives.
"""

import threading
import time
from collections import deque

import numpy as np

WINDOW_S = 2.0  # fps is measured over the last two seconds
TIMING_SAMPLES = 1000  # percentiles over the last thousand solves


class NodeStats:
    def __init__(self, clock=time.monotonic_ns):
        self._clock = clock
        self._lock = threading.Lock()
        self._started_ns = clock()
        # Socket-level counts (bad messages, sequence gaps, restarts, control errors) come from the
        # protocol.sockets helpers' own bookkeeping; these are the solver's.
        self.counters = {
            "frames_received": 0,
            "frames_solved": 0,
            "frames_skipped": 0,
            "drops_wrong_size": 0,
            "drops_wrong_topic": 0,
            "solve_errors": 0,
            "messages_published": 0,
            "heartbeats_sent": 0,
        }
        self._arrivals_ns: deque[int] = deque()
        self._publishes_ns: deque[int] = deque()
        self._solve_ms: deque[float] = deque(maxlen=TIMING_SAMPLES)
        self._e2e_ms: deque[float] = deque(maxlen=TIMING_SAMPLES)
        self._confidence: deque[float] = deque(maxlen=TIMING_SAMPLES)

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def received(self, now_ns: int | None = None) -> None:
        now_ns = self._clock() if now_ns is None else now_ns
        with self._lock:
            self.counters["frames_received"] += 1
            self._arrivals_ns.append(now_ns)
            _trim(self._arrivals_ns, now_ns)

    def solved(
        self,
        frames: int,
        solve_ms: float,
        e2e_ms: list[float],
        confidence: list[float],
        published: int,
        now_ns: int | None = None,
    ) -> None:
        now_ns = self._clock() if now_ns is None else now_ns
        with self._lock:
            self.counters["frames_solved"] += frames
            self.counters["messages_published"] += published
            self._publishes_ns.extend([now_ns] * frames)
            _trim(self._publishes_ns, now_ns)
            self._solve_ms.append(solve_ms)
            self._e2e_ms.extend(e2e_ms)
            self._confidence.extend(confidence)

    def snapshot(self) -> dict:
        now_ns = self._clock()
        with self._lock:
            _trim(self._arrivals_ns, now_ns)
            _trim(self._publishes_ns, now_ns)
            out = dict(self.counters)
            window_s = min(WINDOW_S, max((now_ns - self._started_ns) / 1e9, 1e-3))
            out["fps_in"] = len(self._arrivals_ns) / window_s
            out["fps_out"] = len(self._publishes_ns) / window_s
            solve, e2e, conf = list(self._solve_ms), list(self._e2e_ms), list(self._confidence)
        out["uptime_s"] = (now_ns - self._started_ns) / 1e9
        for name, values in (("solve_ms", solve), ("e2e_latency_ms", e2e)):
            out[f"{name}_p50"] = float(np.percentile(values, 50)) if values else float("nan")
            out[f"{name}_p99"] = float(np.percentile(values, 99)) if values else float("nan")
        out["confidence_last"] = conf[-1] if conf else float("nan")
        out["confidence_p50"] = float(np.percentile(conf, 50)) if conf else float("nan")
        return out


def _trim(times: deque[int], now_ns: int) -> None:
    limit = now_ns - int(WINDOW_S * 1e9)
    while times and times[0] < limit:
        times.popleft()
