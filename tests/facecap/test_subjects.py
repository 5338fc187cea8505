"""Two actors, one shoot file: `facecap run` starts a capture node per subject on one day directory; their
frames carry their subject and never mix, one `capture-node record` records both under one slate/take, and
the take log has a row per subject. Real processes, real sockets, ephemeral ports."""

import re
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import click
import numpy as np
import pytest

from capture_node.takelog import read_day
from facecap.cli import ROLES
from facecap.processes import Node, check_options
from facecap.shoot import plan
from formats.preprocess import preprocess
from formats.take import TakeReader
from protocol import Frame
from protocol.record_client import RecordClient
from protocol.sockets import Subscriber
from tests.capture.media import frame_image, write_video
from tests.e2e.chain import wait_exit
from tests.waiting import wait_until

BIN = Path(sys.executable).parent
CROP = (8, 6, 48, 36)
HW = (24, 32)
SIZES = {"anna": (64, 48), "ben": (80, 60)}  # other frame sizes: other pictures for the same frame numbers


def shoot_file(tmp_path: Path) -> Path:
    for subject, size in SIZES.items():
        write_video(tmp_path / f"{subject}.mkv", frames=900, size=size)
    shoot = tmp_path / "shoot.toml"
    shoot.write_text(f'''
[shoot]
name = "two-actors"
subjects = ["anna", "ben"]

[capture]
crop = "{",".join(map(str, CROP))}"
input-hw = "{HW[0]}x{HW[1]}"
day-dir = "{tmp_path / "day"}"
publish = "tcp://127.0.0.1:*"
preview = ""
control = "tcp://127.0.0.1:*"
min-free-mb = 1
progress = false

[capture.anna]
source = "{tmp_path / "anna.mkv"}"

[capture.ben]
source = "{tmp_path / "ben.mkv"}"
''')
    return shoot


def endpoints(node_log: Path) -> dict:
    """{"publish": ..., "control": ...} from a capture node's "sockets:" log line; {} before it is written."""
    text = node_log.read_text() if node_log.exists() else ""
    line = re.search(r"sockets: (.*)", text)
    return dict(re.findall(r"(\w+) (tcp://[\d.]+:\d+)", line.group(1))) if line else {}


def expected_image(subject: str, seq: int) -> np.ndarray:
    return preprocess(frame_image(seq, SIZES[subject]), CROP, HW)


def test_two_subjects_stream_and_record_side_by_side(tmp_path):
    shoot = shoot_file(tmp_path)
    logs = tmp_path / "logs"
    launcher = Node(
        "launcher",
        [str(BIN / "facecap"), "run", str(shoot), "--role", "capture", "--logs", str(logs)],
        tmp_path / "launcher.log",
    ).start()
    subs = []
    try:
        eps = {
            s: wait_until(
                lambda s=s: endpoints(logs / f"capture-{s}.log") if (logs / f"capture-{s}.log").exists() else None,
                60,
                what=f"{s}'s sockets",
            )
            for s in SIZES
        }
        # each subject's stream, filtered by the subject prefix; and anna's filter on ben's stream
        own = {s: Subscriber(eps[s]["publish"], topics=["frame"], latest_only=False, subject=s) for s in SIZES}
        crossed = Subscriber(eps["ben"]["publish"], topics=["frame"], latest_only=False, subject="anna")
        subs = [*own.values(), crossed]
        got = {s: [] for s in SIZES}

        def heard_enough():
            for s, sub in own.items():
                while (message := sub.recv(timeout_ms=10)) is not None:
                    got[s].append(message)
            return all(len(v) >= 10 for v in got.values())

        wait_until(heard_enough, 30, what="frames from both subjects")
        assert crossed.recv(timeout_ms=200) is None, "anna's filter let one of ben's frames through"
        for s, messages in got.items():
            assert all(isinstance(m, Frame) and m.header.subject == s for m in messages)
            assert all(np.array_equal(m.image, expected_image(s, m.header.seq)) for m in messages)

        record = [
            str(BIN / "capture-node"),
            "record",
            "--control",
            eps["anna"]["control"],
            "--control",
            eps["ben"]["control"],
        ]
        started = subprocess.run(
            [*record[:2], "start", *record[2:], "--slate", "5", "--description", "two"],  # one slate, one take
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert started.returncode == 0, started.stdout + started.stderr
        clients = [RecordClient(eps[s]["control"], timeout_ms=20_000) for s in SIZES]
        try:
            wait_until(lambda: all(c.state().frames >= 15 for c in clients), 30, what="15 frames in both takes")
        finally:
            for c in clients:
                c.close()
        stopped = subprocess.run([*record[:2], "stop", *record[2:]], capture_output=True, text=True, timeout=60)
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr
        assert "5 take 1 [5_001/anna]" in stopped.stdout and "5 take 1 [5_001/ben]" in stopped.stdout
    finally:
        for sub in subs:
            sub.close()
        launcher.process.send_signal(signal.SIGINT)
    assert wait_exit(launcher, 30) == 0, launcher.log_tail()
    day = tmp_path / "day"
    for s in SIZES:
        take = TakeReader(day / "5_001" / s)
        assert take.state == "closed" and take.frame_count >= 15
        for frame in take:
            assert frame.header.subject is None or frame.header.subject == s
            assert np.array_equal(frame.image, expected_image(s, frame.header.seq)), f"{s}'s take: another picture"
    rows = read_day(day)
    assert [(r.slate, r.take, r.subject, r.description) for r in rows] == [
        ("5", 1, "anna", "two"),
        ("5", 1, "ben", "two"),
    ] or sorted((r.slate, r.take, r.subject) for r in rows) == [("5", 1, "anna"), ("5", 1, "ben")]
    printed = subprocess.run([str(BIN / "capture-node"), "takes", str(day)], capture_output=True, text=True, timeout=60)
    print(printed.stdout)
    assert "anna" in printed.stdout and "ben" in printed.stdout and "2 takes" in printed.stdout


def test_a_shoot_plan_refuses_what_would_collide(tmp_path):
    cfg = {
        "shoot": {"subjects": ["anna", "ben"]},
        "capture": {"source": "x.mkv", "day_dir": "d", "anna": {}, "ben": {}},
        "solver": {
            "model": "m.onnx",
            "anna": {"publish": "tcp://127.0.0.1:5570"},
            "ben": {"publish": "tcp://127.0.0.1:5570"},
        },
    }
    with pytest.raises(
        click.BadParameter, match=r"\[solver.ben\] publish = 'tcp://127.0.0.1:5570' is also \[solver.anna\]'s"
    ):
        plan(tmp_path / "s.toml", cfg, ("solver",))
    with pytest.raises(click.BadParameter, match=r"\[capture.ben\] publish = 'tcp://127.0.0.1:5550' is also"):
        plan(tmp_path / "s.toml", cfg, ("capture",))  # both on the default endpoint
    cfg["capture"]["carl"] = {}
    with pytest.raises(click.BadParameter, match=r"\[capture.carl\]: not a subject"):
        plan(tmp_path / "s.toml", cfg, ("capture",))
    del cfg["capture"]["carl"]
    cfg["capture"]["anna"] = {"publish": "tcp://127.0.0.1:*", "control": "tcp://127.0.0.1:*", "preview": ""}
    cfg["capture"]["ben"] = dict(cfg["capture"]["anna"])
    nodes = plan(tmp_path / "s.toml", cfg, ("capture",))
    assert [(n.name, n.table["subject"], n.table["day_dir"]) for n in nodes] == [
        ("capture-anna", "anna", "d"),
        ("capture-ben", "ben", "d"),
    ]


def test_the_shipped_two_actor_example_plans_and_names_only_real_options():
    example = Path(__file__).parents[2] / "facecap" / "shoot.two-actors.example.toml"
    cfg = tomllib.loads(example.read_text())
    nodes = plan(example, cfg, tuple(r for r in ("solver", "viewer", "capture") if r in cfg))
    assert [n.name for n in nodes] == [
        "solver-anna",
        "solver-ben",
        "viewer-anna",
        "viewer-ben",
        "capture-anna",
        "capture-ben",
    ]
    for node in nodes:
        check_options(ROLES[node.role], node.table, f"{example}: [{node.name}] ")  # raises naming a bad key
