"""The recorder client: subscribes losslessly to a solver's vertex stream and writes what a DCC tool
opens (a PC2 point cache + the template OBJ) and what an engine replays (the raw .fcrec stream).

It is a client like any engine: it learns the topology through describe and never touches the
solver's files. A crash leaves `*.partial` files, never a cache that looks complete.
"""

import contextlib
import json
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.atomic import atomic_write
from common.errors import OutputError
from formats.mesh import Mesh, write_obj
from formats.pointcache import PC2Writer
from protocol import DescribeReply, VertexFrame
from protocol.recording import RecordingWriter
from protocol.sockets import ControlClient, ControlTimeout, Subscriber
from protocol.vertices import decode_vertices


class RecorderError(OutputError, OSError):
    """Recording stopped because the disk refused a write; what was recorded before it stays readable."""


@dataclass
class RecorderResult:
    cache_path: str
    stream_path: str
    index_path: str
    frames: int
    sequence_gaps: int
    restarts: int
    decode_errors: int
    latency_ms_p50: float
    latency_ms_p99: float
    source_seqs: list[int] = field(default_factory=list, repr=False)


def describe_solver(control: str, timeout_s: float, curve=None) -> DescribeReply:
    """Ask until the solver answers (it may still be loading its model) or timeout_s passes."""
    deadline = time.monotonic() + timeout_s
    with ControlClient(control, timeout_ms=1000, curve=curve) as client:
        while True:
            try:
                return client.describe()
            except ControlTimeout:
                if time.monotonic() > deadline:
                    raise ControlTimeout(
                        f"{control}: no describe answer within {timeout_s:g} s; is the solver running?"
                    ) from None


def record_stream(
    connect: str,
    control: str,
    out_dir: str | Path,
    *,
    encoding: str = "f32",
    frames: int | None = None,
    idle_stop_s: float | None = 5.0,
    describe_timeout_s: float = 60.0,
    curve=None,
    fps: float = 30.0,
    progress=None,
    subject: str | None = None,
) -> RecorderResult:
    """Record until `frames` frames arrived, no data came for idle_stop_s after the first, or SIGINT/SIGTERM."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    describe = describe_solver(control, describe_timeout_s, curve)
    vertex_count = describe.rest.shape[0]
    try:
        write_obj(
            out_dir / "mesh.obj",
            Mesh(
                vertices=describe.rest,
                triangles=describe.triangles.astype(np.int32),
                mask=describe.mask.astype(bool),
                regions=dict(describe.regions),
            ),
            header=f"facecap recorder: template of model {describe.model_id} (cm)",
        )
    except OSError as error:
        raise RecorderError(
            f"{out_dir / 'mesh.obj'}: cannot write the template ({error.strerror or error}); nothing recorded"
        ) from None
    stop = {"now": False}

    def request_stop(*_):
        stop["now"] = True

    # Signals can only be caught on the main thread; elsewhere the caller stops us through `frames`/idle.
    on_main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)} if on_main else {}
    seqs, capture_ns, latency_ms = [], [], []
    cache = PC2Writer(out_dir / "vertices.pc2", vertex_count, start_frame=0.0, sample_rate=1.0)
    stream = RecordingWriter(out_dir / "stream.fcrec")
    topic = f"verts/{encoding}"
    last_data_s = None
    finished = False
    try:
        with Subscriber(connect, topics=[topic], latest_only=False, curve=curve, subject=subject) as sub:
            while not stop["now"] and (frames is None or len(seqs) < frames):
                got = sub.recv_with_bytes(timeout_ms=200)
                now_s = time.monotonic()
                if got is None:
                    if idle_stop_s is not None and last_data_s is not None and now_s - last_data_s > idle_stop_s:
                        break
                    continue
                message, raw, t_recv_ns = got
                if not isinstance(message, VertexFrame):
                    continue
                if message.topology_hash != describe.topology_hash:
                    # The solver restarted with another model: re-learn the topology, but a cache
                    # holds one topology only, so stop rather than mix meshes.
                    break
                last_data_s = now_s
                try:
                    cache.append(decode_vertices(message, describe)[None])
                    stream.append(raw, t_recv_ns)
                except OSError as error:
                    raise RecorderError(
                        f"{out_dir}: cannot write frame {len(seqs)} ({error.strerror or error}); the {len(seqs)} "
                        f"frames before it stay in vertices.pc2.partial and stream.fcrec"
                    ) from None
                seqs.append(message.source_seq)
                capture_ns.append(message.header.t_capture_ns)
                latency_ms.append((t_recv_ns - message.header.t_capture_ns) / 1e6)
                if progress is not None:
                    progress.update(1)
            stats = sub.stats
        finished = True
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        with contextlib.suppress(OSError):  # a full disk was already reported above
            stream.close()
        # An empty or interrupted-by-error cache stays a .partial: it must never look like a take.
        if finished and seqs:
            cache.close()
        else:
            with contextlib.suppress(OSError):
                cache.abandon()
    index_path = out_dir / "frames.json"
    lat = np.asarray(latency_ms) if latency_ms else np.asarray([np.nan])
    result = RecorderResult(
        cache_path=str(out_dir / "vertices.pc2"),
        stream_path=str(out_dir / "stream.fcrec"),
        index_path=str(index_path),
        frames=len(seqs),
        sequence_gaps=stats.sequence_gaps,
        restarts=stats.restarts,
        decode_errors=stats.decode_errors,
        latency_ms_p50=float(np.percentile(lat, 50)),
        latency_ms_p99=float(np.percentile(lat, 99)),
        source_seqs=seqs,
    )
    with atomic_write(index_path, "w") as fh:
        json.dump(
            {
                **{k: v for k, v in asdict(result).items() if k != "source_seqs"},
                "model_id": describe.model_id,
                "topology_hash": describe.topology_hash,
                "fps": fps,
                "source_seq": seqs,
                "t_capture_ns": capture_ns,
                "latency_ms": latency_ms,
            },
            fh,
        )
    return result
