"""LiveView (what both the window and the screenshot show): HUD state over real sockets and real pixels."""

import time

import cv2
import numpy as np

from tests.viewer.meshes import describe_reply, face_mesh, open_jaw
from tests.viewer.solver_double import SolverDouble
from viewer.client import StreamClient
from viewer.hud import BAD_RGB, GOOD_RGB, WARN_RGB
from viewer.live import LiveView


def status_color_pixels(picture, rgb, tolerance=40):
    """Pixels of the HUD's status line (top-left) close to one status colour."""
    region = picture[8:28, 8:160].astype(int)
    return int((np.abs(region - np.asarray(rgb)).max(axis=2) < tolerance).sum())


def tick_until(live, condition, publish=None, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if publish is not None:
            publish()
        picture = live.tick(10)
        if condition():
            return picture
    raise AssertionError(f"timed out: status {live.client.status()}, counts {live.client.counts}")


def test_restart_is_shown_in_the_picture_and_a_new_topology_is_drawn():
    rest, triangles = face_mesh()
    solver = SolverDouble(describe_reply(rest, triangles, model_id="model-a"))
    pub, control = solver.pub_endpoint, solver.control_endpoint
    client = StreamClient(pub, control, describe_timeout_ms=150, stale_ms=200, restarted_hold_ms=400)
    live = LiveView(client, 240, 180)
    try:
        connected = tick_until(live, lambda: live.frames_shown >= 3, lambda: solver.publish(rest))
        assert status_color_pixels(connected, GOOD_RGB) > 20 and status_color_pixels(connected, BAD_RGB) == 0
        solver.close()
        # frames still queued keep it connected until drained; then 200 ms of silence make it stale
        stale = tick_until(live, lambda: client.status() == "stale")
        assert status_color_pixels(stale, WARN_RGB) > 8
        assert status_color_pixels(stale, GOOD_RGB) == 0
        # The solver comes back with another model: half the mesh (fewer vertices, other triangles).
        keep = rest[:, 1] > 0
        index = -np.ones(len(rest), int)
        index[keep] = np.arange(keep.sum())
        half_tris = index[triangles][(index[triangles] >= 0).all(axis=1)]
        half_rest = rest[keep]
        solver = SolverDouble(describe_reply(half_rest, half_tris, model_id="model-b"), pub, control)
        restarted = tick_until(live, lambda: client.counts.restarts == 1, lambda: solver.publish(half_rest))
        assert status_color_pixels(restarted, BAD_RGB) > 8 and status_color_pixels(restarted, GOOD_RGB) == 0
        shown = tick_until(
            live,
            lambda: live.renderer.vertex_count == len(half_rest) and live.last_frame is not None,
            lambda: solver.publish(half_rest),
        )
        assert client.model_id == "model-b" and client.counts.mismatched == 0
        skin_rows, skin_cols = np.nonzero(shown.mean(axis=2) > 110)  # HUD text is thin; the lit skin is a blob
        height, width = np.ptp(skin_rows), np.ptp(skin_cols)
        assert width > 1.2 * height  # the upper half of the face (14 x 10 cm) is drawn, refitted to the view
        time.sleep(0.4)
        back = tick_until(live, lambda: client.status() == "connected", lambda: solver.publish(half_rest))
        assert status_color_pixels(back, GOOD_RGB) > 20 and status_color_pixels(back, BAD_RGB) == 0
        for name, picture in (("connected", connected), ("stale", stale), ("restarted", restarted), ("back", back)):
            cv2.imwrite(f"/tmp/viewer_test_{name}.png", picture[:, :, ::-1])
    finally:
        live.release()
        client.close()
        solver.close()


def test_hud_warns_on_low_confidence_and_shows_fps_and_latency():
    rest, triangles = face_mesh()
    solver = SolverDouble(describe_reply(rest, triangles))
    client = StreamClient(solver.pub_endpoint, solver.control_endpoint)
    live = LiveView(client, 320, 240, confidence_warn=1.0)
    try:
        tick_until(live, lambda: live.frames_shown >= 5, lambda: solver.publish(open_jaw(rest, 5), confidence=0.4))
        info = live._hud_info(time.monotonic_ns())
        assert info.fps is not None and info.fps > 0 and info.latency_ms is not None and info.solve_ms == 1.5
        calm = live.last_picture
        tick_until(
            live,
            lambda: live.last_frame.message.confidence == 3.0,
            lambda: solver.publish(open_jaw(rest, 5), confidence=3.0),
        )
        warned = live.last_picture
        # The confidence line (5th HUD line) turns from plain text to the warning red.
        line = (slice(75, 100), slice(8, 250))
        assert status_color_pixels(calm[line[0].start - 8 :, :], BAD_RGB) == 0
        red = np.abs(warned[line].astype(int) - np.asarray(BAD_RGB)).max(axis=2) < 40
        assert red.sum() > 30
    finally:
        live.release()
        client.close()
        solver.close()


def test_window_controls_toggle_orbit_zoom_reset_and_quit():
    from moderngl_window.context.glfw.keys import Keys  # real key codes; the headless window has none

    from viewer.window import bind_controls, open_window

    rest, triangles = face_mesh()
    solver = SolverDouble(describe_reply(rest, triangles))
    client = StreamClient(solver.pub_endpoint, solver.control_endpoint)
    window = open_window("headless", (160, 120))
    live = LiveView(client, 160, 120, ctx=window.ctx)
    try:
        tick_until(live, lambda: live.frames_shown >= 1, lambda: solver.publish(rest))
        bind_controls(window, live, keys=Keys)
        start = live.view
        window.key_event_func(Keys.W, Keys.ACTION_PRESS, None)
        window.key_event_func(Keys.H, Keys.ACTION_RELEASE, None)  # releases do nothing
        assert live.toggles.wireframe and live.toggles.heat
        window.mouse_drag_event_func(80, 60, 25, -10)
        window.mouse_scroll_event_func(0, 2)
        assert live.view.yaw_deg == (start.yaw_deg - 25 * 0.4) % 360 and live.view.pitch_deg == -4.0
        assert abs(live.view.zoom - 1.21) < 1e-9
        wire = live.tick(10)
        window.key_event_func(Keys.R, Keys.ACTION_PRESS, None)
        assert live.view == start
        window.key_event_func(Keys.W, Keys.ACTION_PRESS, None)
        plain = live.tick(10)
        assert np.abs(wire.astype(int) - plain.astype(int)).max() > 50  # orbit + wireframe changed the pixels
        window.key_event_func(Keys.ESCAPE, Keys.ACTION_PRESS, None)
        assert window.is_closing
    finally:
        live.release()
        window.destroy()
        client.close()
        solver.close()


def test_reference_frames_follow_the_sequence_number_or_the_timecode():
    from protocol import Header, Timecode, VertexFrame
    from viewer.live import Reference

    cache = np.arange(10 * 2 * 3, dtype=np.float32).reshape(10, 2, 3)

    def frame(source_seq, timecode):
        header = Header(stream=1, seq=99, t_capture_ns=0, timecode=timecode)
        return VertexFrame(header, "f32", np.zeros((2, 3), np.float32), 0, 0, "m", "t", 5, source_seq)

    by_seq = Reference(cache, offset=1)
    assert by_seq.frame_for(frame(3, None))[0] == 4
    np.testing.assert_array_equal(by_seq.frame_for(frame(3, None))[1], cache[4])
    assert by_seq.frame_for(frame(9, None)) == (10, None)  # past the end: no overlay, never an error

    # The capture skipped source frames: seq says 2, the timecode (from the source's timeline) says 7.
    by_tc = Reference(cache, start_timecode="01:00:00:00")
    index, truth = by_tc.frame_for(frame(2, Timecode.parse("01:00:00:07", 25)))
    assert index == 7
    np.testing.assert_array_equal(truth, cache[7])
    assert by_tc.frame_for(frame(2, None)) == (None, None)
    assert Reference(cache, start_timecode="01:00:00:40").index_for(frame(0, Timecode.parse("01:00:00:01", 25))) is None


def test_a_describe_without_triangles_is_shown_as_a_problem_not_a_crash():
    rest, triangles = face_mesh()
    solver = SolverDouble(describe_reply(rest, triangles[:0]))
    client = StreamClient(solver.pub_endpoint, solver.control_endpoint)
    live = LiveView(client, 200, 150)
    try:
        tick_until(live, lambda: client.describe is not None, lambda: solver.publish(rest))
        for _ in range(5):
            live.tick(10)
        assert live.renderer is None and "cannot be drawn" in live.mesh_error and live.frames_shown == 0
    finally:
        live.release()
        client.close()
        solver.close()
