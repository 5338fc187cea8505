"""`facecap livelink-demo` (`make livelink-demo`): rig/weights from the live chain as Live Link Face packets.

    synthetic actor with its rig (cached) -> trainer fit + export + eval (cached; tiny preset by default)
    -> solver-node online -> facecap livelink --to 127.0.0.1:PORT -> a UDP listener here, which saves what
    arrived as a packet capture (livelink.pcap, opens in Wireshark) -> capture-node replaying a held-out
    shot at its frame rate -> the capture decoded by pylivelinkface -> solver-node batch of the take to
    the weights CSVs and the USD with blend shapes

The same real commands in real processes as `facecap demo`; this module only sequences them and reads the
results back. It needs pylivelinkface (the dev extra) for the decode.
"""

from __future__ import annotations

import json
import logging
import shutil
import socket
import threading
import time
from dataclasses import replace

import numpy as np
from pylivelinkface import FaceBlendShape, PyLiveLinkFace

from facecap.demo import TC_START, DemoError, DemoOptions, _run, _tool, ensure_actor, ensure_model, pick_shot
from facecap.livelink import read_pcap, write_pcap
from facecap.processes import Node, node_argv, stop_all
from facecap.recorder import describe_solver
from formats.weights_csv import read_weights_csv

log = logging.getLogger("facecap.livelink_demo")


class _Listener:
    """A UDP socket on an ephemeral port that keeps every datagram with its arrival time and sender."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()
        self.datagrams: list[tuple[float, tuple[str, int], tuple[str, int], bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, sender = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.datagrams.append((time.time(), sender, self.address, data))

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


def decode_capture(path) -> dict:
    """What pylivelinkface reads from every packet of the capture."""
    faces = []
    for data in read_pcap(path):
        found, face = PyLiveLinkFace.decode(data)
        if found:
            faces.append(face)
    if not faces:
        return {"packets": 0}
    values = np.array([f._blend_shapes for f in faces], dtype=np.float32)
    names = [b.name for b in FaceBlendShape]
    driven = [i for i in range(52) if np.any(values[:, i] != 0)]
    return {
        "packets": len(faces),
        "subject": faces[0].name,
        "device_id": faces[0].uuid.lstrip("$"),
        "rate": f"{faces[0].fps}/{faces[0]._denominator}",
        "first_frame": int(faces[0]._frames),
        "last_frame": int(faces[-1]._frames),
        "curves_driven": len(driven),
        "max_per_curve": {names[i]: round(float(values[:, i].max()), 3) for i in driven},
    }


def livelink_demo(opts: DemoOptions, subject: str = "facecap-demo") -> dict:
    opts.workdir.mkdir(parents=True, exist_ok=True)
    actor_dir = ensure_actor(opts)
    run_dir = ensure_model(opts, actor_dir)
    actor, shot = pick_shot(actor_dir, opts.shot)
    live = opts.workdir / "livelink"
    if live.exists():
        shutil.rmtree(live)
    live.mkdir(parents=True)
    port = opts.base_port
    ep = {"frames": f"tcp://127.0.0.1:{port}", "verts": f"tcp://127.0.0.1:{port + 10}",
          "control": f"tcp://127.0.0.1:{port + 11}"}  # fmt: skip
    model = run_dir / "model.onnx"
    solver_opts = {"model": model, "connect": ep["frames"], "publish": ep["verts"], "control": ep["control"]}
    nodes = [Node("solver", node_argv("solver-node online", solver_opts), live / "solver.log").start()]
    listener = _Listener()
    try:
        describe = describe_solver(ep["control"], timeout_s=120)
        if describe.rig is None:
            raise DemoError(f"{model}: the model has no rig; delete {opts.workdir} to retrain from an actor with rig/")
        sender_opts = {"connect": ep["verts"], "control": ep["control"], "to": f"{listener.address[0]}:"
                       f"{listener.address[1]}", "subject": subject, "idle_stop_s": 5.0}  # fmt: skip
        sender = Node("livelink", node_argv("facecap livelink", sender_opts), live / "livelink.log").start()
        nodes.append(sender)
        time.sleep(1.0)  # the sender describes and subscribes before the first frame
        capture_opts = {
            "source": f"synth:{actor_dir}:{shot.name}", "model": model, "publish": ep["frames"],
            "take": live / "take", "realtime": True, "no_progress": True, "timecode": "start",
            "tc_start": TC_START, "tc_rate": str(int(actor.fps)),
        }  # fmt: skip
        capture = Node("capture", node_argv("capture-node run", capture_opts), live / "capture.log").start()
        nodes.append(capture)
        log.info("replaying held-out shot %r (%d frames at %g fps)", shot.name, shot.frame_count, actor.fps)
        if capture.wait(shot.frame_count / actor.fps + 120) != 0:
            raise DemoError(f"capture-node failed:\n{capture.log_tail()}")
        sender.wait(30)
    finally:
        stop_all(nodes[::-1])
        listener.close()
    pcap = live / "livelink.pcap"
    write_pcap(pcap, listener.datagrams)
    decoded = decode_capture(pcap)
    if not decoded["packets"]:
        raise DemoError(f"no Live Link Face packet arrived; see {live / 'livelink.log'}:\n{sender.log_tail()}")
    batch = live / "batch"
    _run("batch-solve the take", [_tool("solver-node"), "batch", "--model", str(model), str(live / "take"),
         "--out", str(batch), "--formats", "pc2,usd,weights-csv", "--no-progress"], live)  # fmt: skip
    columns, codes, values = read_weights_csv(batch / "take_weights.csv")
    summary = {
        "shot": shot.name,
        "frames": shot.frame_count,
        "packets_received": decoded["packets"],
        "capture": str(pcap),
        "decoded_by_pylivelinkface": decoded,
        "take_csv": str(batch / "take_weights.csv"),
        "rig_csv": str(batch / "take_rig.csv") if (batch / "take_rig.csv").exists() else None,
        "usd": str(batch / "take.usdc"),
        "take_csv_rows": len(codes),
        "take_csv_first_timecode": codes[0] if codes else None,
        "eval": _rig_eval(run_dir),
    }
    (live / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _rig_eval(run_dir) -> dict | None:
    try:
        figures = json.loads((run_dir / "eval.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    keep = ("rmse_mm", "mean_face_rmse_mm", "pca_floor_rmse_mm")
    out = {k: round(figures[k], 3) for k in keep if k in figures}
    rig = figures.get("rig") or {}
    out.update({k: v for k, v in rig.items() if k != "weights_rmse_per_target"})
    return out


def demo_options(**values) -> DemoOptions:
    return replace(DemoOptions(workdir=values.pop("workdir")), **values)
