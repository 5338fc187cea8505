"""One log format (time, level, node, message) or JSON lines, from a real node run, also beside a tqdm bar."""

import json
import logging
import re

from click.testing import CliRunner
from tqdm.contrib.logging import logging_redirect_tqdm

from capture_node.cli import main as capture_main
from common.logs import announce_ready, find_ready, setup_logging
from tests.capture.media import write_video

LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} (DEBUG|INFO|WARNING|ERROR) (\w+): (.+)$")


def test_text_lines_carry_time_level_node_and_survive_the_tqdm_redirect(capsys):
    setup_logging("solver", "info")  # on stderr, as every command does
    logging.getLogger("solver_node.online").info("publishing %s", "tcp://127.0.0.1:5560")
    logging.getLogger("x").debug("below the level: not written")
    with logging_redirect_tqdm():  # what the capture node does around its status bar
        logging.getLogger("capture_node").warning("source failed")
    lines = capsys.readouterr().err.splitlines()
    assert [LINE.match(line).groups() for line in lines] == [
        ("INFO", "solver", "publishing tcp://127.0.0.1:5560"),
        ("WARNING", "solver", "source failed"),
    ]
    logging.getLogger().handlers.clear()


def test_a_real_capture_run_logs_json_lines_with_its_node_name(tmp_path):
    video = write_video(tmp_path / "a.mkv", frames=4, size=(320, 240))
    args = ["run", "--source", str(video), "--crop", "40,20,240,180", "--input-hw", "30x40", "--fast"]
    args += ["--publish", "", "--preview", "", "--no-progress"]
    result = CliRunner().invoke(capture_main, [*args, "--log-json"])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.stderr.splitlines() if line.startswith('{"time"')]
    assert records and {r["node"] for r in records} == {"capture"}
    assert any("source opened" in r["message"] for r in records)
    assert all(set(r) >= {"time", "level", "node", "logger", "message"} for r in records)
    text = CliRunner().invoke(capture_main, args)
    logged = [LINE.match(line) for line in text.stderr.splitlines() if not line.startswith("{")]
    assert logged and all(m and m.group(2) == "capture" for m in logged), text.stderr
    logging.getLogger().handlers.clear()


def test_the_ready_line_reads_back_from_text_and_json_logs(capsys):
    endpoints = {"publish": "tcp://127.0.0.1:40123", "control": "ipc:///tmp/x/control"}
    for json_lines in (False, True):
        setup_logging("solver", "info", json_lines)
        logging.getLogger("solver_node").info("already serving? not a ready line")
        assert find_ready(capsys.readouterr().err) is None
        announce_ready(logging.getLogger("solver_node.cli"), **endpoints)
        announce_ready(logging.getLogger("solver_node.cli"), publish="a later line is not read")
        logged = capsys.readouterr().err
        assert find_ready("# a launcher's header line\n" + logged) == endpoints
        assert find_ready("\rrecorded: 0frame [00:00, ?frame/s]" + logged) == endpoints  # behind a progress bar
    logging.getLogger().handlers.clear()
