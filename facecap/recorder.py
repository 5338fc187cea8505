"""The recorder client: subscribes losslessly to a solver's vertex stream and writes what a DCC tool
opens (a PC2 point cache + the template OBJ) and what an engine replays (the raw .fcrec stream).

It is a client like any engine: it learns the topology through describe and never touches the
solver's files. A crash leaves `*.partial` files, never a cache that looks complete; an earlier recording
in the folder is never replaced without --overwrite (or added to without --append), and one folder has
one recorder at a time (common.ownership.OutputLock).
"""

import contextlib
import json
import logging
import shutil
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.atomic import atomic_write, commit, partial_path
from common.errors import OutputConflict, OutputError, OutputExists
from common.ownership import OutputLock
from formats.mesh import Mesh, write_obj
from formats.pointcache import PC2Writer
from protocol import DescribeReply, VertexFrame
from protocol.recording import RecordingWriter
from protocol.sockets import ControlClient, ControlTimeout, Subscriber
from protocol.vertices import decode_vertices

log = logging.getLogger("facecap.recorder")
WAIT_NOTE_S = 10.0  # how often a recorder still waiting for its peer says so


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
    frames_added: int = 0  # by this run (less than `frames` when it appended to an earlier recording)
    source_seqs: list[int] = field(default_factory=list, repr=False)


def describe_solver(control: str, timeout_s: float, curve=None) -> DescribeReply:
    """Ask until the solver answers (it may still be loading its model) or timeout_s passes."""
    deadline = time.monotonic() + timeout_s
    log.info("waiting for the solver's describe answer at %s (up to %g s)", control, timeout_s)
    next_note = time.monotonic() + WAIT_NOTE_S
    with ControlClient(control, timeout_ms=1000, curve=curve) as client:
        while True:
            try:
                return client.describe()
            except ControlTimeout:
                if time.monotonic() >= next_note:
                    left_s = max(0.0, deadline - time.monotonic())
                    log.info("still waiting for the solver at %s (%.0f s left)", control, left_s)
                    next_note += WAIT_NOTE_S
                if time.monotonic() > deadline:
                    raise ControlTimeout(
                        f"{control}: no describe answer within {timeout_s:g} s; is the solver running?"
                    ) from None


RECORDING_FILES = ("mesh.obj", "vertices.pc2", "stream.fcrec", "frames.json")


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
    overwrite: bool = False,
    append: bool = False,
    on_ready=None,
    subject: str | None = None,
) -> RecorderResult:
    """Record until `frames` frames arrived, no data came for idle_stop_s after the first, or SIGINT/SIGTERM.

    An earlier recording in out_dir is refused unless `overwrite` (replace it) or `append` (add to it: same
    model only). Everything is recorded under partial names and put in place at the end, so a run that
    receives nothing, or fails, leaves an earlier recording as it was.

    `on_ready()` is called once, when the subscription has reached the solver (its first heartbeat or
    frame arrived): from then on no frame the solver publishes is lost to the subscription handshake.
    """
    out_dir = Path(out_dir)
    with OutputLock(out_dir, "facecap record"):
        earlier = _earlier_recording(out_dir, overwrite, append)
        describe = describe_solver(control, describe_timeout_s, curve)
        if earlier is not None:
            _check_same_model(out_dir, earlier, describe)
        return _record(
            connect, out_dir, describe, earlier, encoding, frames, idle_stop_s, curve, fps, progress, on_ready, subject
        )


def _earlier_recording(out_dir: Path, overwrite: bool, append: bool) -> dict | None:
    """The index (frames.json) of the recording to append to; None to record afresh. Refuses to touch an
    earlier recording that the command was not told what to do with."""
    present = [n for n in RECORDING_FILES if (out_dir / n).exists() or partial_path(out_dir / n).exists()]
    if not present:
        if append:
            log.info("%s: no earlier recording to append to; recording a new one", out_dir)
        return None
    if overwrite:
        log.info("%s: replacing the earlier recording (%s) once this one has frames", out_dir, ", ".join(present))
        return None
    complete = all((out_dir / n).exists() for n in RECORDING_FILES)
    if append and complete:
        index_path = out_dir / "frames.json"
        try:
            index = json.loads(index_path.read_text(encoding="utf-8"))
            index["frames"], index["source_seq"], index["model_id"]  # noqa: B018 (the fields appending needs)
        except (ValueError, KeyError, TypeError, UnicodeDecodeError) as error:
            raise RecorderError(f"{index_path}: unreadable recording index ({error}); cannot append") from None
        return index
    what = "an earlier recording" if complete else "an unfinished recording (a run that was stopped or failed)"
    hint = "--overwrite to replace it" + (", --append to add to it" if complete else "")
    raise OutputExists(f"{out_dir}: holds {what} ({', '.join(present)}); pass {hint}, or record into another folder")


def _check_same_model(out_dir: Path, earlier: dict, describe: DescribeReply) -> None:
    if (earlier.get("model_id"), earlier.get("topology_hash")) != (describe.model_id, describe.topology_hash):
        raise OutputConflict(
            f"{out_dir}: the earlier recording is of model {earlier.get('model_id')} (topology "
            f"{earlier.get('topology_hash')}), the solver now runs {describe.model_id} (topology "
            f"{describe.topology_hash}); one cache holds one model: pass --overwrite or record into another folder"
        )


def _record(
    connect, out_dir: Path, describe, earlier, encoding, frames, idle_stop_s, curve, fps, progress, on_ready, subject
):
    vertex_count = describe.rest.shape[0]
    stop = {"now": False}

    def request_stop(*_):
        stop["now"] = True

    cache_path, stream_path = out_dir / "vertices.pc2", out_dir / "stream.fcrec"
    stream_partial = partial_path(stream_path)
    if earlier is not None:  # append: continue copies, so the earlier files stay whole until the new ones are
        shutil.copyfile(cache_path, partial_path(cache_path))
        shutil.copyfile(stream_path, stream_partial)
    else:
        for leftover in (partial_path(cache_path), stream_partial):
            leftover.unlink(missing_ok=True)
    # Signals can only be caught on the main thread; elsewhere the caller stops us through `frames`/idle.
    on_main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)} if on_main else {}
    seqs, capture_ns, latency_ms = [], [], []
    cache = PC2Writer(cache_path, vertex_count, start_frame=0.0, sample_rate=1.0, resume=earlier is not None)
    stream = RecordingWriter(stream_partial)
    topic = f"verts/{encoding}"
    last_data_s = None
    finished = False
    next_note_s = time.monotonic() + WAIT_NOTE_S
    try:
        with Subscriber(connect, topics=[topic], latest_only=False, curve=curve, subject=subject) as sub:
            while not stop["now"] and (frames is None or len(seqs) < frames):
                got = sub.recv_with_bytes(timeout_ms=200)
                now_s = time.monotonic()
                if on_ready is not None and (got is not None or sub.stats.heartbeats):
                    on_ready()
                    on_ready = None
                if got is None and last_data_s is None and now_s >= next_note_s:
                    log.info(
                        "waiting for the first %s frame on %s; is a capture node feeding the solver?", topic, connect
                    )
                    next_note_s = now_s + WAIT_NOTE_S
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
                        f"frames before it stay in vertices.pc2.partial and stream.fcrec.partial"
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
        # An interrupted-by-error cache stays a .partial: it must never look like a take.
        if finished and seqs:
            cache.close()
            commit(stream_partial, stream_path)
        else:
            with contextlib.suppress(OSError):
                cache.abandon()
            if finished:  # nothing arrived: an earlier recording stays exactly as it was
                partial_path(cache_path).unlink(missing_ok=True)
                stream_partial.unlink(missing_ok=True)
    index_path = out_dir / "frames.json"
    added = len(seqs)
    if earlier is not None:
        seqs, capture_ns, latency_ms = (
            list(earlier["source_seq"]) + seqs,
            list(earlier.get("t_capture_ns", [])) + capture_ns,
            list(earlier.get("latency_ms", [])) + latency_ms,
        )
    lat = np.asarray(latency_ms) if latency_ms else np.asarray([np.nan])
    counts = {k: int((earlier or {}).get(k, 0)) for k in ("sequence_gaps", "restarts", "decode_errors")}
    result = RecorderResult(
        cache_path=str(cache_path),
        stream_path=str(stream_path),
        index_path=str(index_path),
        frames=len(seqs),
        sequence_gaps=counts["sequence_gaps"] + stats.sequence_gaps,
        restarts=counts["restarts"] + stats.restarts,
        decode_errors=counts["decode_errors"] + stats.decode_errors,
        latency_ms_p50=float(np.percentile(lat, 50)),
        latency_ms_p99=float(np.percentile(lat, 99)),
        frames_added=added,
        source_seqs=seqs,
    )
    if not added:
        return result  # nothing arrived: nothing replaced, nothing added to
    _write_template(out_dir, describe)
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


def _write_template(out_dir: Path, describe: DescribeReply) -> None:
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
            f"{out_dir / 'mesh.obj'}: cannot write the template ({error.strerror or error}); the frames are in "
            f"vertices.pc2 and stream.fcrec"
        ) from None
