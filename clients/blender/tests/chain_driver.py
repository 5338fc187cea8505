"""The project side of the Blender tests, run in the project's .venv:

    python -m clients.blender.tests.chain_driver WORK

The Blender tests run in `.venv-blender` (bpy pins numpy < 2, so it cannot share the project's
environment). They drive this process over stdin/stdout, one JSON object per line, and it does what
needs the project's own packages: it makes the fixtures (a tiny synthetic actor and a real model.onnx of
the trainer's `make_test_model`), starts and kills real nodes with the e2e tests' helpers (so they start
exactly as `facecap run` starts them), records the vertex stream losslessly as the reference the
Blender side is compared against, and batch-solves the capture's take.

Commands ({"cmd": ..., ...} -> one reply line): solver, kill_solver, restart_solver, listen, listened,
capture, capture_done, wait_capture, settled, record_take, stats, batch, rig_solver, rig_play, rig_published,
quit. Every wait has a deadline;
the nodes are stopped on exit.
"""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from formats.model_file import read_card
from protocol import DescribeReply, Header, Rig, RigTarget, RigWeights, Timecode, VertexFrame
from protocol.curve import CurveServer, generate_keypair
from protocol.sockets import ControlClient, ControlServer, Publisher, Subscriber
from protocol.vertices import decode_vertices
from tests.e2e.chain import solver_stats, start, start_solver, stop, wait_exit
from tests.ports import free_port, tcp
from trainer.actordir import load_actor
from trainer.synth.actor import synthesize_actor
from trainer.training.export import make_test_model

INPUT_HW = (60, 80)
# The e2e tests' tiny actor, a little longer and with more held out: its longest validation shot is 49 frames.
ACTOR = {"minutes": 0.2, "source_size": (300, 400), "val_fraction": 0.4}
TIMEOUT_S = 90.0


def prepare(work: Path) -> dict:
    actor_dir, model = work / "actor", work / "model.onnx"
    if not (actor_dir / "actor.toml").exists():
        synthesize_actor(actor_dir, seed=0, progress=False, **ACTOR)
    actor = load_actor(actor_dir)
    if not model.exists():
        partial = work / "model.partial.onnx"
        make_test_model(
            partial,
            actor.template,
            input_hw=INPUT_HW,
            seed=0,
            actor="blender",
            source_size=actor.source_size,
            crop=actor.crop.as_tuple(),
        )
        partial.replace(model)
    held_out = max((s for s in actor.shots if s.split == "val"), key=lambda s: s.frame_count)
    return {"actor": str(actor_dir), "model": str(model), "shot": held_out.name, "frames": held_out.frame_count}


class Listener:
    """A lossless subscriber on its own thread: every vertex frame the solver publishes, decoded to cm."""

    def __init__(self, publish: str, control: str):
        with ControlClient(control, timeout_ms=5000) as client:
            self.describe = client.describe()
        self.subscriber = Subscriber(publish, ["verts/f32"], latest_only=False, rcvhwm=0)
        self.frames: list[tuple[int, int, int, int, np.ndarray]] = []  # stream, seq, tc count (-1), rate, cm
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            message = self.subscriber.recv(50)
            if message is None:
                continue
            tc = message.header.timecode
            count = -1 if tc is None else tc.to_frame_count()
            rate = 0 if tc is None else tc.rate_num * 1_000_000 + tc.rate_den
            vertices = decode_vertices(message, self.describe)
            self.frames.append((message.header.stream, message.header.seq, count, rate, vertices))

    def save(self, path: Path) -> dict:
        self._stop.set()
        self._thread.join(10)
        self.subscriber.close()
        frames = self.frames
        np.savez(
            path,
            stream=np.array([f[0] for f in frames], dtype=np.uint64),
            seq=np.array([f[1] for f in frames], dtype=np.uint64),
            tc_count=np.array([f[2] for f in frames], dtype=np.int64),
            tc_rate=np.array([f[3] for f in frames], dtype=np.int64),
            vertices=np.stack([f[4] for f in frames]) if frames else np.zeros((0, 0, 3), np.float32),
        )
        return {"path": str(path), "frames": len(frames), "sequence_gaps": self.subscriber.stats.sequence_gaps}


RIG = Rig(
    (
        RigTarget("jawOpen", (0.0, 1.0), "jawOpen", "jaw"),
        RigTarget("eyeBlinkLeft", (0.0, 1.0), "eyeBlinkLeft", "eyes"),
        RigTarget("smile_L", (0.0, 1.0), "mouthSmileLeft", "mouth"),
        RigTarget("lipTwist", (-1.0, 1.0)),
    )
)


class RigSolver:
    """A stand-in for a solver whose model has a rig (no node publishes rig/weights yet): the real model's
    describe plus RIG over a real ControlServer, and `frames` solves of verts/f32 + rig/weights (one seq
    each) at `fps` on a real Publisher, with timecode from `tc_start`."""

    def __init__(self, model: Path, frames: int, fps: float, tc_start: str, curve: CurveServer | None = None):
        card = read_card(model)
        self.card, self.frames, self.fps = card, frames, fps
        self.start_tc = Timecode.parse(tc_start, round(fps), 1)
        self.publisher = Publisher("tcp://127.0.0.1:*", curve=curve)
        self.control = ControlServer(self._answer, "tcp://127.0.0.1:*", curve=curve)
        self.published: list[tuple[int, int, list[float]]] = []  # seq, timecode frame count, weights
        self._go, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.control.start()
        self._thread.start()

    def _answer(self, request):
        if request.kind != "describe":
            return None
        c = self.card
        return DescribeReply(
            self.control.header(), c.model_id, c.topology_hash, "cm", c.triangles, c.rest, c.basis, c.mean, c.mask,
            c.crop, c.source_size, c.input_hw, dict(c.regions), ["verts/f32", "rig/weights"], {}, RIG,
        )  # fmt: skip

    def _run(self) -> None:
        while not self._go.wait(0.2):
            self.publisher.heartbeat("solver", "waiting-for-frames")
        if self._stop.is_set():
            return
        rng = np.random.default_rng(3)
        start = self.start_tc.to_frame_count()
        for seq in range(self.frames):
            t = seq / self.fps
            weights = np.array(
                [0.5 + 0.5 * np.sin(2 * t), 0.5 + 0.5 * np.sin(5 * t), 0.5 + 0.5 * np.cos(3 * t), np.sin(t)],
                dtype=np.float32,
            )
            tc = Timecode.from_frame_count(start + seq, self.start_tc.rate_num, self.start_tc.rate_den)
            header = Header(self.publisher.stream, seq, time.monotonic_ns(), time.time_ns(), tc)
            vertices = (self.card.rest + rng.normal(0, 0.05, self.card.rest.shape)).astype(np.float32)
            ids = dict(model_id=self.card.model_id, source_stream=7, source_seq=seq)
            self.publisher.send(VertexFrame(header, "f32", vertices, 1000, time.monotonic_ns(),
                                            topology_hash=self.card.topology_hash, **ids))  # fmt: skip
            self.publisher.send(RigWeights(header, weights, 1000, time.monotonic_ns(), rig_hash=RIG.hash, **ids))
            self.published.append((seq, tc.to_frame_count(), weights.tolist()))
            time.sleep(1 / self.fps)
        while not self._stop.wait(0.05):
            self.publisher.heartbeat_if_idle("solver", "idle", 0.2)

    def close(self) -> None:
        self._stop.set()
        self._go.set()
        self._thread.join(10)
        self.control.close()
        self.publisher.close()


class Driver:
    def __init__(self, work: Path):
        self.work = work
        self.logs = work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.fixtures = prepare(work)
        self.solver = self.capture = self.listener = self.rig_solver = None
        self.ports = {}
        self.restarts = 0

    def _start_solver(self) -> dict:
        name = f"solver{self.restarts}"
        self.solver, publish, control = start_solver(
            name,
            self.logs,
            Path(self.fixtures["model"]),
            tcp(self.ports["frames"]),
            tcp(self.ports["publish"]),
            tcp(self.ports["control"]),
        )
        return {"publish": publish, "control": control, "frames": tcp(self.ports["frames"])}

    def cmd_solver(self) -> dict:
        self.ports = {"frames": free_port(), "publish": free_port(), "control": free_port()}
        return self._start_solver()

    def cmd_kill_solver(self) -> dict:
        self.solver.process.kill()  # SIGKILL: no goodbye, the clients see silence and then a new stream id
        self.solver.process.wait(10)
        return {"killed": True}

    def cmd_restart_solver(self) -> dict:
        self.restarts += 1
        return self._start_solver()

    def cmd_listen(self) -> dict:
        self.listener = Listener(tcp(self.ports["publish"]), tcp(self.ports["control"]))
        return {"listening": True}

    def cmd_listened(self, path: str) -> dict:
        result = self.listener.save(Path(path))
        self.listener = None
        return result

    def cmd_capture(self, take: str, tc_start: str = "01:00:00:00") -> dict:
        self.capture = start(
            "capture",
            "capture-node run",
            {
                "source": f"synth:{self.fixtures['actor']}:{self.fixtures['shot']}",
                "model": self.fixtures["model"],
                "realtime": True,
                "publish": tcp(self.ports["frames"]),
                "preview": "",
                "take": take,
                "no_progress": True,
                "timecode": "start",
                "tc_start": tc_start,
            },
            self.logs,
        )
        return {"started": True}

    def cmd_record_take(self, take: str, tc_start: str = "01:00:00:00") -> dict:
        """A capture take of the held-out shot, as fast as it decodes, published nowhere."""
        node = start(
            "capture-take",
            "capture-node run",
            {
                "source": f"synth:{self.fixtures['actor']}:{self.fixtures['shot']}",
                "model": self.fixtures["model"],
                "fast": True,
                "publish": "",
                "preview": "",
                "take": take,
                "no_progress": True,
                "timecode": "start",
                "tc_start": tc_start,
            },
            self.logs,
        )
        return {"returncode": wait_exit(node, TIMEOUT_S), "log": node.log_tail(3)}

    def cmd_rig_solver(
        self, frames: int = 60, fps: float = 30.0, tc_start: str = "02:00:00:00", curve_dir: str | None = None
    ) -> dict:
        """The stand-in solver; with `curve_dir`, CURVE on both sockets, key pairs made there for the solver,
        for Blender (allowed in) and for an intruder (not allowed)."""
        if self.rig_solver is not None:
            self.rig_solver.close()
        curve, keys = None, {}
        if curve_dir is not None:
            for name in ("solver", "blender", "intruder"):
                keys[name] = [str(p) for p in generate_keypair(curve_dir, name)]  # (public, secret)
            curve = CurveServer.from_files(keys["solver"][1], keys["blender"][0])
        self.rig_solver = RigSolver(Path(self.fixtures["model"]), frames, fps, tc_start, curve)
        solver = self.rig_solver
        return {"publish": solver.publisher.endpoint, "control": solver.control.endpoint, "keys": keys}

    def cmd_rig_play(self) -> dict:
        self.rig_solver._go.set()
        return {"playing": True}

    def cmd_rig_published(self) -> dict:
        """What the stand-in has published so far: [(seq, timecode frame count, weights)]."""
        solver = self.rig_solver
        return {"published": list(solver.published), "done": len(solver.published) == solver.frames}

    def cmd_capture_done(self) -> dict:
        return {"done": not self.capture.running}

    def cmd_settled(self) -> dict:
        """Whether the current solver has published everything it received (nothing in flight) and the
        reference listener holds all of it; with the last frame it published."""
        stats = solver_stats(tcp(self.ports["control"]))
        frames = self.listener.frames
        last = frames[-1][:2] if frames else None
        mine = sum(1 for f in frames if last is not None and f[0] == last[0])
        idle = stats["frames_received"] == stats["frames_solved"] + stats["frames_skipped"]
        return {"settled": bool(idle and mine == stats["frames_solved"] > 0), "last": last, "stats": stats}

    def cmd_wait_capture(self) -> dict:
        code = wait_exit(self.capture, TIMEOUT_S)
        return {"returncode": code, "log": self.capture.log_tail(5)}

    def cmd_stats(self) -> dict:
        return solver_stats(tcp(self.ports["control"]))

    def cmd_batch(self, take: str, out: str, formats: str = "pc2,obj,usd") -> dict:
        argv = [str(Path(sys.executable).with_name("solver-node")), "batch", "--model", self.fixtures["model"], take]
        argv += ["--out", out, "--formats", formats, "--batch", "1", "--provider", "cpu", "--precision", "fp32"]
        argv += ["--threads", "1"]
        done = subprocess.run(argv + ["--no-progress"], capture_output=True, text=True, timeout=TIMEOUT_S)
        return {"returncode": done.returncode, "stderr": done.stderr[-2000:]}

    def close(self) -> None:
        if self.rig_solver is not None:
            self.rig_solver.close()
        if self.listener is not None:
            self.listener.save(self.work / "listener-abandoned.npz")
        stop(self.capture, self.solver)


def main() -> int:
    work = Path(sys.argv[1])
    work.mkdir(parents=True, exist_ok=True)
    replies, sys.stdout = sys.stdout, sys.stderr  # stdout carries only the replies; anything else goes to stderr
    driver = Driver(work)
    print(json.dumps({"ready": True, **driver.fixtures}), file=replies, flush=True)
    try:
        for line in sys.stdin:
            request = json.loads(line)
            command = request.pop("cmd")
            if command == "quit":
                break
            try:
                reply = getattr(driver, f"cmd_{command}")(**request)
            except Exception as error:  # the Blender side fails the test with this message
                reply = {"error": f"{command}: {type(error).__name__}: {error}"}
            print(json.dumps(reply), file=replies, flush=True)
    finally:
        driver.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
