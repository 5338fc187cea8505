"""`capture-node run | check-crop | take-info | list-sources`: the capture node's command line (click).

    capture-node check-crop --source synth:actors/synthA --out crop.png
    capture-node run --source cam:0 --model model.onnx --take takes/T001
    capture-node run --source synth:actors/synthA:pangram_01 --fast --lossless tcp://127.0.0.1:5552 --take takes/T2
    capture-node take-info takes/T001

Config file (--config, common.config): top-level keys for the command given it, a [run] / [check-crop]
table for that command; keys are the long option names. Flags override the file. This module only parses
options and wires the parts together; it must never hold capture logic of its own.
"""

import glob
import json
import logging
import signal
import sys
import threading

import click
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from capture_node.control import start_control
from capture_node.crop import check_against_source, crop_picture, resolve_crop
from capture_node.ltc import LtcClock, LtcReader
from capture_node.node import (
    DEFAULT_LOSSLESS,
    DEFAULT_PREVIEW,
    DEFAULT_PUBLISH,
    CaptureConfig,
    CaptureError,
    CaptureNode,
)
from capture_node.osc import DEFAULT_OSC_HOST, OscRemote
from capture_node.set_cli import record_command, takes_command
from capture_node.sources import SOURCE_SPEC_HELP, SourceError, open_source
from capture_node.takes import DayTakes
from capture_node.timing import TimecodeSettings, parse_rate
from common.cli import CONTEXT, Command, Group, Size, config_option, log_options, setup_logging
from formats.png import write_png
from formats.take import TakeReader
from protocol.curve import CurveServer
from protocol.fields import check_token
from protocol.sockets import CAPTURE_CONTROL_ENDPOINT

log = logging.getLogger("capture_node")


def _source_options(function):
    options = [
        config_option(),
        click.option("--source", required=True, help=f"Frame source: {SOURCE_SPEC_HELP}."),
        click.option(
            "--crop",
            default=None,
            metavar="X,Y,W,H",
            help="Crop rectangle in source pixels "
            "(default: from --model, else --actor, else the synthetic shot's actor).",
        ),
        click.option(
            "--model",
            type=click.Path(dir_okay=False),
            default=None,
            help="model.onnx: crop and network input size from its metadata.",
        ),
        click.option("--actor", type=click.Path(), default=None, help="actor_dir (or its actor.toml): crop from it."),
        click.option(
            "--input-hw",
            type=Size("rows-columns", min_px=8),
            default=None,
            help="Network input size (default: the model's, else 240x320).",
        ),
        click.option(
            "--fps",
            type=click.FloatRange(min=0.1),
            default=None,
            help="Override the source's frame rate (image sequences carry none; default 30).",
        ),
        click.option(
            "--camera-size",
            type=Size("width-height", min_px=16),
            default=None,
            help="Camera mode to ask for (cam:, URLs, oak:; default: the camera's own, OAK 1920x1080).",
        ),
        click.option(
            "--rotate",
            type=click.Choice(["0", "90", "180", "270"]),
            default="0",
            help="Turn every source frame clockwise first (a head-cam mounted on its side).",
        ),
    ]
    for option in reversed(options):
        function = option(function)
    return function


@click.group(cls=Group, context_settings=CONTEXT)
@config_option()
def main():
    """facecap capture node: grab head-cam frames, preprocess them, record takes, publish to the solver."""


@main.command("run", cls=Command, context_settings=CONTEXT)
@_source_options
@log_options
@click.option("--publish", default=DEFAULT_PUBLISH, help="Latest-only frame PUB for the live solver ('' = off).")
@click.option("--preview", default=DEFAULT_PREVIEW, help="Preview picture + heartbeat PUB for viewers ('' = off).")
@click.option("--preview-hz", type=click.FloatRange(min=0), default=5.0, help="Preview pictures per second.")
@click.option("--preview-width", type=click.IntRange(min=16), default=480, help="Preview pictures' width, px.")
@click.option(
    "--lossless",
    default=None,
    metavar="ENDPOINT",
    help=f"Also PUSH every frame in order for an offline solver, e.g. {DEFAULT_LOSSLESS}.",
)
@click.option("--take", type=click.Path(file_okay=False), default=None, help="Record a take into this new directory.")
@click.option(
    "--day-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Run all day: record DAY_DIR/<slate>_<take>/ on command (--control, --osc-port) with a take log.",
)
@click.option(
    "--control",
    default=CAPTURE_CONTROL_ENDPOINT,
    metavar="ENDPOINT",
    help="Record control REP socket (req.record.*) with --day-dir ('' = off).",
)
@click.option(
    "--osc-port",
    type=click.IntRange(0, 65535),
    default=None,
    help="With --day-dir: also take Live Link Face's OSC remote commands on this UDP port (0 = any free one).",
)
@click.option(
    "--osc-host",
    default=DEFAULT_OSC_HOST,
    help="Address the OSC port binds to; OSC has no authentication, reach other machines through --control.",
)
@click.option("--subject", default=None, help="The actor this head-cam serves: hdr.subj of every frame.")
@click.option(
    "--min-free-mb",
    type=click.IntRange(min=0),
    default=256,
    help="Refuse to start a take with less free disk space (MiB).",
)
@click.option("--raw/--no-raw", default=False, help="Record the raw source frames in the take too.")
@click.option("--realtime/--fast", default=True, help="Play recordings at their frame rate, or as fast as possible.")
@click.option(
    "--frames",
    type=click.IntRange(min=1),
    default=None,
    help="Stop after N frames (default: until the source ends, or Ctrl-C).",
)
@click.option(
    "--timecode",
    "tc_mode",
    type=click.Choice(["clock", "start", "ltc"]),
    default="clock",
    help="SMPTE timecode from the host's clock (time of day), from --tc-start, or from LTC (--ltc).",
)
@click.option(
    "--ltc",
    "ltc_input",
    default=None,
    metavar="WAV|audio:[DEVICE]",
    help="LTC input for --timecode ltc: a WAV file (played in real time) or an audio input (docs/TIMECODE.md).",
)
@click.option("--tc-start", default=None, metavar="HH:MM:SS:FF", help="Start timecode (';' before FF = drop-frame).")
@click.option(
    "--tc-rate",
    default="source",
    help="Timecode rate: source (the source's frame rate), 24, 25, 30, 29.97, 30000/1001, 60 ...",
)
@click.option(
    "--drop-frame/--non-drop-frame",
    default=False,
    help="Drop-frame timecode (29.97 and 59.94 only; a --tc-start with ';' implies it).",
)
@click.option("--segment-frames", type=click.IntRange(min=1), default=900, help="Frames per take segment file.")
@click.option(
    "--drain-s",
    type=click.FloatRange(min=0),
    default=10.0,
    help="At the end, keep pushing the lossless backlog this long.",
)
@click.option("--heartbeat-s", type=click.FloatRange(min=0.05), default=1.0, help="Heartbeat period when idle.")
@click.option(
    "--source-wait-s",
    type=click.FloatRange(min=0),
    default=30.0,
    help="Give up when a recording (file or image folder; not a live camera) is still missing after this long.",
)
@click.option(
    "--curve-secret",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: this node's key pair; encrypts and authenticates the frame, preview and lossless sockets.",
)
@click.option(
    "--curve-clients",
    type=click.Path(),
    default=None,
    metavar="PATH",
    help="CURVE: public keys (a .key file or a folder of them) allowed to connect.",
)
@click.option("--progress/--no-progress", default=True, help="Show a tqdm status line.")
def run_command(
    source,
    crop,
    model,
    actor,
    input_hw,
    fps,
    camera_size,
    rotate,
    publish,
    preview,
    preview_hz,
    preview_width,
    lossless,
    take,
    day_dir,
    control,
    osc_port,
    osc_host,
    subject,
    min_free_mb,
    raw,
    realtime,
    frames,
    tc_mode,
    ltc_input,
    tc_start,
    tc_rate,
    drop_frame,
    segment_frames,
    drain_s,
    heartbeat_s,
    source_wait_s,
    curve_secret,
    curve_clients,
    progress,
    log_level,
    log_json,
):
    """Capture: source -> preprocess -> take + solver + preview, logging frames captured/published/recorded."""
    setup_logging("capture", log_level, log_json)
    try:
        rate = None if tc_rate == "source" else parse_rate(tc_rate)
        ltc_clock = None
        if tc_mode == "ltc" or ltc_input:
            if not (tc_mode == "ltc" and ltc_input and rate) or tc_start:
                raise click.UsageError(
                    "LTC timecode needs --timecode ltc, --ltc INPUT and the code's --tc-rate (and no --tc-start)"
                )
            ltc_clock = LtcClock(rate, drop_frame)
        timecode = TimecodeSettings(
            mode="start" if tc_start else tc_mode,
            start=tc_start,
            drop_frame=drop_frame,
            rate=rate,
            ltc=ltc_clock,
        )
    except ValueError as error:  # ProtocolError is one: a malformed --tc-start or --tc-rate
        raise click.BadParameter(str(error)) from None
    curve = None
    if curve_secret or curve_clients:
        if not (curve_secret and curve_clients):
            raise click.UsageError("CURVE needs both --curve-secret and --curve-clients")
        curve = CurveServer.from_files(curve_secret, curve_clients)
    if take and day_dir:
        raise click.UsageError("--take records one take, --day-dir takes on command: give one of them")
    if subject is not None:
        try:
            check_token(subject, "--subject")
        except ValueError as error:
            raise click.BadParameter(str(error), param_hint="--subject") from None
    takes = None
    if day_dir:
        takes = DayTakes(
            day_dir, subject, model=model, source=source, min_free_bytes=min_free_mb * 2**20, on_event=log.info
        )
    config = CaptureConfig(
        source=source,
        realtime=realtime,
        fps=fps,
        camera_size=camera_size,
        rotate_deg=int(rotate),
        crop=crop,
        model=model,
        actor=actor,
        out_hw=input_hw,
        publish=publish or None,
        preview=preview or None,
        preview_hz=preview_hz,
        preview_width_px=preview_width,
        lossless=lossless or None,
        take=take,
        raw=raw,
        frames=frames,
        timecode=timecode,
        heartbeat_s=heartbeat_s,
        source_wait_s=source_wait_s,
        drain_s=drain_s,
        segment_frames=segment_frames,
        curve=curve,
        takes=takes,
        subject=subject,
    )
    bar = tqdm(total=frames, unit="frame", dynamic_ncols=True, file=sys.stderr, mininterval=0.5) if progress else None

    def on_frame(counts):
        if bar is not None:
            bar.update(counts.captured - bar.n)
            queue = node.take.queue_depth if node.take is not None else 0
            bar.set_postfix_str(
                f"pub {counts.published} rec {counts.recorded} push {counts.pushed} take-queue {queue}", refresh=False
            )

    node = CaptureNode(config, on_event=log.info, on_frame=on_frame)
    servers = []
    if ltc_clock is not None:
        servers.append(LtcReader(ltc_clock, ltc_input, on_event=log.info).start())
    if takes is not None and control:
        servers.append(start_control(takes, control, curve=curve, subject=subject))
        node.endpoints["control"] = servers[-1].endpoint
        log.info("record control on %s (day directory %s)", servers[-1].endpoint, day_dir)
    if takes is not None and osc_port is not None:
        try:
            servers.append(OscRemote(takes, osc_host, osc_port).start())
        except OSError as error:
            for server in servers:
                server.close()
            raise click.BadParameter(
                f"cannot bind OSC {osc_host}:{osc_port}: {error}", param_hint="--osc-port"
            ) from None
        log.info("OSC remote on %s:%d", *servers[-1].address)
    elif osc_port is not None:
        raise click.UsageError("--osc-port drives takes of a --day-dir run; give --day-dir")
    stop = threading.Event()

    def request_stop(signum, _frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        node.stop()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    failure = None
    try:
        with logging_redirect_tqdm():  # log lines above the status bar, not through it
            counts = node.run()
    except CaptureError as error:  # stopped part-way: the take is closed; report what was done, then exit 3
        counts, failure = error.counts, error
    finally:
        for server in servers:
            server.close()
        if bar is not None:
            final = node.counts
            bar.set_postfix_str(f"pub {final.published} rec {final.recorded} push {final.pushed}", refresh=False)
            bar.close()
    if counts is not None:
        click.echo(f"capture-node: {counts.line()} in {counts.elapsed_s:.1f} s" + (f"; take {take}" if take else ""))
        click.echo(json.dumps({"counts": vars(counts), "endpoints": node.endpoints}), err=True)
    if failure is not None:
        raise failure


@main.command("check-crop", cls=Command, context_settings=CONTEXT)
@_source_options
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False),
    default="check-crop.png",
    help="PNG to write: the source frame with the rectangle, and the network input beside it.",
)
@click.option("--frame", "frame_index", type=click.IntRange(min=0), default=0, help="Which frame of the source.")
def check_crop_command(source, crop, model, actor, input_hw, fps, camera_size, rotate, out_path, frame_index):
    """Write a PNG showing the crop rectangle on a source frame and the preprocessed crop beside it."""
    src = open_source(source, realtime=False, fps=fps, camera_size=camera_size, rotate_deg=int(rotate))
    src.open()
    try:
        frame = None
        for i, item in enumerate(src):
            frame = item
            if i >= frame_index:
                break
        if frame is None:
            raise SourceError(f"{source}: delivered no frame")
        choice = resolve_crop(crop, model, actor, src.crop_hint, input_hw)
        size = (frame.image.shape[1], frame.image.shape[0])
        check_against_source(choice, size)
    finally:
        src.close()
    picture = crop_picture(
        frame.image, choice.crop, choice.out_hw, label=f"{source} frame {frame.index}; crop from {choice.origin}"
    )
    write_png(out_path, picture)
    click.echo(
        f"{out_path}: crop {choice.crop} on {size[0]}x{size[1]} frame {frame.index}, "
        f"network input {choice.out_hw[0]}x{choice.out_hw[1]} (crop from {choice.origin})"
    )


@main.command("take-info", cls=Command, context_settings=CONTEXT)
@click.argument("take_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--verify/--no-verify", default=False, help="Read every record and check its CRC.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@config_option()
def take_info_command(take_dir, verify, as_json):
    """Summarise a take (frames, crop, state; after a crash: what was recovered)."""
    reader = TakeReader(take_dir)
    summary = reader.summary()
    if verify:
        count = 0
        for frame in reader:
            count += 1
            last = frame.header
        summary["verified_frames"] = count
        summary["last_timecode"] = str(last.timecode) if count and last.timecode else None
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    for key, value in summary.items():
        if key == "problems":
            for problem in value:
                click.echo(f"problem: {problem}")
        else:
            click.echo(f"{key}: {value}")


@main.command("list-sources", cls=Command, context_settings=CONTEXT)
@config_option()
def list_sources_command():
    """List the cameras this machine can see: V4L2 devices (cam:N) and OAK devices (oak:MXID)."""
    for path in sorted(glob.glob("/dev/video*"), key=lambda p: int(p[len("/dev/video") :] or 0)):
        click.echo(f"cam:{path[len('/dev/video') :]}    {path}")
    try:
        import depthai

        for info in depthai.Device.getAllAvailableDevices():
            click.echo(f"oak:{info.getDeviceId()}    {info.name} ({info.state.name})")
    except ImportError:
        click.echo("(depthai not installed: OAK cameras not listed)")


main.add_command(takes_command)
main.add_command(record_command)

if __name__ == "__main__":
    main()
