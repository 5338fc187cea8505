"""The operator's REC panel against a real capture node process: the T key's start/stop and C's circle go
over the node's record control socket, and the picture shows REC, slate/take, timecode, duration and disk.
Set FACECAP_DOC_IMAGES=1 to also write docs/images/viewer_rec.png (the README's picture)."""

import os
import shutil
from pathlib import Path

import numpy as np

from formats.png import write_png
from formats.take import TakeReader
from tests.capture.test_day_takes import capture_node, control_endpoint
from tests.e2e.chain import wait_for_log
from tests.viewer.meshes import describe_reply, face_mesh
from tests.viewer.solver_double import Publishing, SolverDouble
from tests.waiting import wait_until
from viewer.client import StreamClient
from viewer.hud import BAD_RGB
from viewer.live import LiveView
from viewer.rec import REC_RGB, RecPanel

DOC_IMAGE = Path(__file__).resolve().parents[2] / "docs" / "images" / "viewer_rec.png"


def strip_pixels(picture, rgb, rows=70, tolerance=40, width=640):
    """Pixels close to one colour in the mesh view's bottom strip, where the REC panel is drawn."""
    region = picture[-rows:, :width].astype(int)
    return int((np.abs(region - np.asarray(rgb)).max(axis=2) < tolerance).sum())


def test_rec_panel_starts_stops_and_circles_a_take(tmp_path):
    day = tmp_path / "day1"
    node = capture_node(
        tmp_path, day, extra=["--preview", "tcp://127.0.0.1:*", "--preview-hz", "10", "--subject", "anna"]
    )
    preview = wait_for_log(node, r"sockets: .*preview (tcp://[\d.]+:\d+)").group(1)
    rest, triangles = face_mesh()
    solver = SolverDouble(describe_reply(rest, triangles, model_id="actorA-quick"))
    client = StreamClient(solver.pub_endpoint, solver.control_endpoint, preview)
    live = LiveView(client, 640, 480)
    rec = live.rec = RecPanel(control_endpoint(node), slate="12A")
    try:
        with Publishing(solver, rest):

            def tick_until(condition, what):
                return wait_until(lambda: live.tick(10) is not None and condition(), 30, what=what)

            tick_until(lambda: rec.view().reachable and client.latest_preview_message is not None, "the node")
            assert not rec.view().recording and strip_pixels(live.last_picture, REC_RGB) == 0
            wait_until(lambda: rec.last is not None and rec.last.disk_free_bytes is not None, 10, what="a state")
            rec.toggle()  # what the T key does
            tick_until(lambda: rec.view().recording and rec.view().frames_ok(30), "30 frames recording")
            view = rec.view()
            assert (view.subject, view.slate, view.take) == ("anna", "12A", 1) and view.timecode.startswith("01:00:")
            assert view.duration_s >= 1.0 and view.minutes_left > 0 and not view.low_disk
            picture = live.tick(10)
            assert strip_pixels(picture, REC_RGB) > 100, "the red REC dot, word and frame"
            write_png(tmp_path / "viewer_rec.png", picture[:, :, ::-1])
            if os.environ.get("FACECAP_DOC_IMAGES"):
                shutil.copy(tmp_path / "viewer_rec.png", DOC_IMAGE)
            rec.warn_minutes = 1e12  # any disk is short of that: the warning shows
            tick_until(lambda: rec.view().low_disk, "the low-disk warning")
            assert strip_pixels(live.tick(10), BAD_RGB, tolerance=20) > 50
            rec.warn_minutes = 20
            rec.toggle()  # T again: stop
            tick_until(lambda: not rec.view().recording and rec.last.tc_end is not None, "the take to stop")
            assert strip_pixels(live.tick(10), REC_RGB) == 0
            rec.circle_last()  # C
            tick_until(lambda: rec.view().circled, "the circle")
            stopped = rec.last
    finally:
        rec.close()
        live.release()
        client.close()
        solver.close()
        node.stop()
    take = TakeReader(day / "12A_001" / "anna")
    assert take.state == "closed" and take.frame_count == stopped.frames >= 30
    assert str(take.read(take.frame_count - 1).header.timecode) == str(stopped.tc_end)


def test_an_unreachable_node_is_shown_not_waited_for(tmp_path):
    panel = RecPanel("tcp://127.0.0.1:9", timeout_ms=200)  # nobody listens on the discard port
    try:
        wait_until(lambda: panel.message, 10, what="the failure to be noted")
        assert not panel.view().reachable and "no reply" in panel.view().message
    finally:
        panel.close()
