"""`viewer`: the live view of a solver's vertex stream (window or headless screenshot), and
`viewer strip`: review pictures and turntable videos of a point cache.

    viewer --connect tcp://127.0.0.1:5560 --control tcp://127.0.0.1:5561 --preview tcp://127.0.0.1:5551
    viewer --connect ... --control ... --screenshot /tmp/live.png --frames 30      # headless (EGL)
    viewer strip shot.pc2 --mesh mesh.obj --out strip.png --reference tracked.pc2 --turntable turn.mp4

Every option can come from a TOML file (`--config viewer.toml`, common.config: top-level keys for the live
view, a [strip] table for the strip command); flags given on the command line override it.
This module only parses options and wires the parts together; it must never render or decode itself.
"""

import re
import time

import click

from common.cli import CONTEXT, Command, Group, Size, config_option, log_options, setup_logging
from common.errors import FacecapError
from common.ownership import refuse_existing
from formats.mesh import read_obj
from formats.png import write_png
from formats.pointcache import PointCacheError
from protocol.curve import CurveClient
from protocol.fields import check_token
from protocol.sockets import CONTROL_ENDPOINT, VERTS_ENDPOINT
from viewer.client import StreamClient
from viewer.live import LiveView, Reference, ViewToggles
from viewer.rec import RecPanel
from viewer.render import MeshRenderer
from viewer.strip import read_cache, render_strip, sample_frames, write_turntable
from viewer.window import run_window

PICTURE_SIZE = Size("width-height", min_px=16, max_px=8192)


def _parse_angles(_ctx, _param, value: str) -> tuple[float, ...]:
    try:
        angles = tuple(float(p) for p in value.split(",") if p.strip())
    except ValueError:
        raise click.BadParameter(f"expected comma-separated degrees such as 0,45,90, got {value!r}") from None
    if not angles:
        raise click.BadParameter("expected at least one angle")
    return angles


@click.group(cls=Group, invoke_without_command=True, context_settings=CONTEXT)
@config_option()
@click.option(
    "--connect", default=VERTS_ENDPOINT, metavar="ENDPOINT", help="Solver vertex stream (PUB) to subscribe to."
)
@click.option(
    "--control", default=CONTROL_ENDPOINT, metavar="ENDPOINT", help="Solver control socket (REP) for describe."
)
@click.option(
    "--preview", default=None, metavar="ENDPOINT", help="Capture preview stream (PUB), shown beside the mesh."
)
@click.option(
    "--reference",
    type=click.Path(exists=True),
    default=None,
    help="Tracked point cache (.pc2, .npy, OBJ dir): ground-truth overlay and error heat map.",
)
@click.option(
    "--reference-offset",
    type=int,
    default=0,
    help="Reference frame = stream frame's source sequence number + this offset.",
)
@click.option(
    "--reference-start-tc",
    default=None,
    metavar="HH:MM:SS:FF",
    help="Match reference frames by timecode: the timecode of the cache's first frame "
    "(otherwise by the capture's sequence number).",
)
@click.option(
    "--encoding",
    type=click.Choice(["auto", "f32", "f16", "pca"]),
    default="auto",
    help="Vertex topic to subscribe to; auto picks from the solver's describe (f32 > f16 > pca).",
)
@click.option(
    "--capture-control",
    default=None,
    metavar="ENDPOINT",
    help="A capture node's record control (REP): REC panel with T start/stop and C circle (docs/ON_SET.md).",
)
@click.option("--slate", default="A", help="With --capture-control: the slate of takes started here.")
@click.option(
    "--disk-warn-min",
    type=click.FloatRange(min=0),
    default=20.0,
    help="With --capture-control: warn when the capture disk holds fewer minutes of takes than this.",
)
@click.option("--size", type=PICTURE_SIZE, default="640x480", help="Mesh view size in pixels.")
@click.option(
    "--window",
    "window_backend",
    default="glfw",
    type=click.Choice(["glfw", "pyglet", "headless"]),
    help="moderngl-window backend for the window.",
)
@click.option(
    "--screenshot",
    type=click.Path(dir_okay=False),
    default=None,
    help="Headless (EGL): render --frames frames, save this PNG and exit.",
)
@click.option(
    "--frames",
    type=click.IntRange(min=1),
    default=30,
    help="Frames to show before --screenshot (or a headless --window) ends.",
)
@click.option(
    "--timeout-s",
    type=click.FloatRange(min=0.1),
    default=10.0,
    help="Give up a --screenshot after this long (the picture is still saved, exit code 1).",
)
@click.option(
    "--stale-ms",
    type=click.IntRange(min=10),
    default=1000,
    help="Status turns stale after this long without frames or heartbeats.",
)
@click.option(
    "--describe-timeout-ms",
    type=click.IntRange(min=10),
    default=1000,
    help="Re-send describe on a fresh socket after this long without an answer.",
)
@click.option("--heat-max-mm", type=click.FloatRange(min=0.01), default=3.0, help="Error that maps to full red.")
@click.option(
    "--confidence-warn",
    type=float,
    default=1.0,
    help="Warn when the frame's out-of-distribution score exceeds this (1.0 = calibrated level).",
)
@click.option("--wireframe/--no-wireframe", default=False, help="Start with the wireframe on (key W toggles).")
@click.option("--heat/--no-heat", default=True, help="With --reference: colour the mesh by error (key H).")
@click.option(
    "--overlay/--no-overlay",
    default=False,
    help="With --reference: draw the reference translucent green over the mesh (key G).",
)
@click.option("--yaw", type=float, default=0.0, help="Initial camera yaw, degrees (drag to orbit).")
@click.option("--pitch", type=float, default=0.0, help="Initial camera pitch, degrees.")
@click.option(
    "--msaa",
    type=click.Choice(["auto", "0", "2", "4", "8"]),
    default="auto",
    help="Antialiasing samples; auto = 4 on a GPU, 0 on a software rasteriser (llvmpipe).",
)
@click.option(
    "--curve-secret",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: this viewer's key pair (protocol.curve); needs --curve-server-key and/or --curve-preview-key.",
)
@click.option(
    "--curve-server-key",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the solver's public key (secures --connect and --control).",
)
@click.option(
    "--curve-preview-key",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the capture node's public key (secures --preview and --capture-control).",
)
@log_options
@click.pass_context
def main(
    ctx: click.Context,
    connect,
    control,
    preview,
    reference,
    reference_offset,
    reference_start_tc,
    encoding,
    capture_control,
    slate,
    disk_warn_min,
    size,
    window_backend,
    screenshot,
    frames,
    timeout_s,
    stale_ms,
    describe_timeout_ms,
    heat_max_mm,
    confidence_warn,
    wireframe,
    heat,
    overlay,
    yaw,
    pitch,
    msaa,
    curve_secret,
    curve_server_key,
    curve_preview_key,
    log_level,
    log_json,
):
    """Live view of a solver's vertex stream, in a window or headless (--screenshot).

    Keys in the window: W wireframe, G ground-truth overlay, H heat map, R reset view, Q quit;
    with --capture-control T starts/stops a take, C circles the last one; drag to orbit, scroll to zoom.
    """
    setup_logging("viewer", log_level, log_json)
    if ctx.invoked_subcommand is not None:
        return

    ref = None
    if reference:
        if reference_start_tc is not None and not re.fullmatch(r"\d{2}:\d{2}:\d{2}[:;]\d{2}", reference_start_tc):
            # Checked for shape only: the frame field's range depends on the stream's rate, known later.
            raise click.BadParameter(
                f"expected HH:MM:SS:FF (or HH:MM:SS;FF drop-frame), got {reference_start_tc!r}",
                param_hint="--reference-start-tc",
            )
        ref = Reference(read_cache(reference), reference_offset, reference_start_tc)
    curve, preview_curve = _curve_clients(curve_secret, curve_server_key, curve_preview_key)
    client = StreamClient(
        connect,
        control,
        preview,
        encoding=encoding,
        stale_ms=stale_ms,
        describe_timeout_ms=describe_timeout_ms,
        curve=curve,
        preview_curve=preview_curve,
    )
    rec = None
    if capture_control:
        try:
            check_token(slate, "--slate")
        except ValueError as error:
            raise click.BadParameter(str(error), param_hint="--slate") from None
        rec = RecPanel(capture_control, slate, curve=preview_curve, warn_minutes=disk_warn_min)
    try:
        if screenshot:
            toggles = ViewToggles(wireframe=wireframe, overlay=overlay, heat=heat)
            shown = run_screenshot(
                client,
                screenshot,
                size,
                frames,
                timeout_s,
                ref,
                heat_max_mm,
                confidence_warn,
                toggles,
                yaw,
                pitch,
                _samples(msaa),
                rec,
            )
            click.echo(f"wrote {screenshot}: {shown} frames shown, status {client.status()}, counts {client.counts}")
            if shown < frames:
                raise FacecapError(
                    f"only {shown} of {frames} frames arrived within {timeout_s} s "
                    f"(status {client.status()}; {client.last_error or 'no error'})"
                )
            return
        # A headless window has no close button: it stops like a screenshot does (--frames, --timeout-s).
        limits = {"max_frames": frames, "timeout_s": timeout_s} if window_backend == "headless" else {}
        live = run_window(
            client,
            backend=window_backend,
            size=size,
            reference=ref,
            heat_max_mm=heat_max_mm,
            **limits,
            confidence_warn=confidence_warn,
            yaw_deg=yaw,
            pitch_deg=pitch,
            samples=_samples(msaa),
            toggles=ViewToggles(wireframe=wireframe, overlay=overlay, heat=heat),
            rec=rec,
        )
        if window_backend == "headless" and live.frames_shown < frames:
            raise FacecapError(
                f"headless window: only {live.frames_shown} of {frames} frames arrived "
                f"within {timeout_s} s (status {client.status()})"
            )
    finally:
        client.close()
        if rec is not None:
            rec.close()


def _samples(msaa: str) -> int | None:
    return None if msaa == "auto" else int(msaa)


def _curve_clients(secret, server_key, preview_key):
    if (server_key or preview_key) and not secret:
        raise click.UsageError(
            "--curve-server-key / --curve-preview-key need --curve-secret (this viewer's .key_secret file)"
        )
    if secret and not (server_key or preview_key):
        raise click.UsageError(
            "--curve-secret needs --curve-server-key and/or --curve-preview-key (the servers' public keys)"
        )
    if not secret:
        return None, None
    curve = CurveClient.from_files(secret, server_key) if server_key else None
    preview_curve = CurveClient.from_files(secret, preview_key) if preview_key else None
    return curve, preview_curve


def run_screenshot(
    client,
    path,
    size,
    frames,
    timeout_s,
    reference,
    heat_max_mm,
    confidence_warn,
    toggles,
    yaw=0.0,
    pitch=0.0,
    samples=None,
    rec=None,
) -> int:
    """Headless live view: tick until `frames` frames were shown or the timeout, then save the picture."""
    live = LiveView(
        client,
        size[0],
        size[1],
        reference=reference,
        heat_max_mm=heat_max_mm,
        confidence_warn=confidence_warn,
        yaw_deg=yaw,
        pitch_deg=pitch,
        samples=samples,
    )
    live.toggles = toggles
    live.rec = rec
    try:
        if rec is not None:  # the picture shows the node's state, not "unreachable" before the first reply
            rec.wait_replies(1, timeout_s)
        deadline = time.monotonic() + timeout_s
        picture = live.tick(timeout_ms=10)
        while live.frames_shown < frames and time.monotonic() < deadline:
            picture = live.tick(timeout_ms=10)
        write_png(path, picture[:, :, ::-1])  # the view is RGB; PNGs are written from BGR
        return live.frames_shown
    finally:
        live.release()


@main.command("strip", cls=Command, context_settings=CONTEXT)
@config_option()
@click.argument("cache", type=click.Path(exists=True))
@click.option(
    "--mesh",
    "mesh_path",
    type=click.Path(exists=True, dir_okay=False),
    required=True,
    help="Template OBJ giving the triangles (and the animated-vertex mask for RMSE).",
)
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="PNG strip to write.")
@click.option("--turntable", type=click.Path(dir_okay=False), default=None, help="MP4 turntable video to write.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out or --turntable file.")
@click.option(
    "--reference",
    type=click.Path(exists=True),
    default=None,
    help="Tracked cache of the same shot: reference row and error heat map.",
)
@click.option("--frames", "frame_count", type=click.IntRange(min=1), default=6, help="Frames sampled for the strip.")
@click.option(
    "--views",
    default="0",
    callback=_parse_angles,
    metavar="DEG,...",
    help="Camera yaw angles, one strip row each (e.g. 0,45,90 for a turntable strip).",
)
@click.option("--size", type=PICTURE_SIZE, default="320x400", help="One tile's size in pixels.")
@click.option("--fps", type=click.FloatRange(min=1), default=30.0, help="Turntable video frame rate.")
@click.option("--turns", type=float, default=1.0, help="Camera revolutions over the turntable video.")
@click.option("--heat-max-mm", type=click.FloatRange(min=0.01), default=3.0, help="Error that maps to full red.")
@click.option("--wireframe/--no-wireframe", default=False, help="Draw the wireframe over the shading.")
@click.option(
    "--msaa",
    type=click.Choice(["auto", "0", "2", "4", "8"]),
    default="4",
    help="Antialiasing samples (review pictures favour quality over speed).",
)
def strip_command(
    cache,
    mesh_path,
    out,
    turntable,
    overwrite,
    reference,
    frame_count,
    views,
    size,
    fps,
    turns,
    heat_max_mm,
    wireframe,
    msaa,
):
    """Render a point cache to a PNG strip and/or a turntable video (headless, EGL)."""
    if not out and not turntable:
        raise click.UsageError("give --out strip.png and/or --turntable video.mp4")
    refuse_existing(out, turntable, overwrite=overwrite)
    mesh = read_obj(mesh_path)
    frames = read_cache(cache, mesh.vertex_count)
    ref = None
    if reference:
        ref = read_cache(reference, mesh.vertex_count)
        if len(ref) != len(frames):
            raise PointCacheError(f"{reference}: {len(ref)} frames, but {cache} has {len(frames)}")
    with MeshRenderer(mesh.triangles, size[0], size[1], samples=_samples(msaa)) as renderer:
        if out:
            picture = render_strip(
                renderer, frames, sample_frames(len(frames), frame_count), views, ref, mesh.mask, heat_max_mm, wireframe
            )
            write_png(out, picture[:, :, ::-1])  # the strip is RGB; PNGs are written from BGR
            click.echo(f"wrote {out} ({picture.shape[1]}x{picture.shape[0]})")
        if turntable:
            written = write_turntable(turntable, renderer, frames, fps, turns, ref, mesh.mask, heat_max_mm, wireframe)
            click.echo(f"wrote {turntable} ({written} frames at {fps:g} fps)")


if __name__ == "__main__":
    main()
