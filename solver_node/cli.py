"""`solver-node online | batch | farm`: the command line (click), with a TOML config whose values flags override.

Config file (--config, common.config): top-level keys for the command given it, an [online], [batch] or [farm]
table for that command; keys are the long option names (`max-batch` or `max_batch`). This module only
parses options and wires the parts together; it must never hold solving logic of its own.
"""

import logging
import signal
import threading
from pathlib import Path

import click

from common.cli import CONTEXT, Command, Group, config_option, log_options, setup_logging
from common.errors import FacecapError
from common.logs import announce_ready
from formats.preprocess import Crop, PreprocessError
from protocol.curve import CurveClient, CurveServer
from protocol.sockets import CONTROL_ENDPOINT, FRAMES_ENDPOINT, VERTS_ENDPOINT
from solver_node import autoselect
from solver_node.backends import PRECISIONS, PROVIDERS
from solver_node.batch import parse_formats, solve_inputs
from solver_node.farm.chunks import DEFAULT_CHUNK_FRAMES
from solver_node.farm.driver import ADDRESS_HELP, farm_inputs
from solver_node.frames import parse_encodings
from solver_node.model import SessionTuning, SolverModel, choose_int8_model
from solver_node.online import OnlineConfig, OnlineSolver
from solver_node.rig import parse_vertex_filter, parse_weight_filter

log = logging.getLogger("solver_node")

AUTO_BATCH = 16  # batch mode with --batch 0: backends are compared at this size before the batch size is tuned


def _rig_options(function):
    """The rig output's options, online and batch alike (solver_node.rig)."""
    options = [
        click.option(
            "--rig/--no-rig",
            "rig",
            default=True,
            help="Solve the model's blend-shape rig per frame (rig/weights online, weights-csv and USD in batch); "
            "needs a model exported from an actor_dir with rig/.",
        ),
        click.option(
            "--rig-filter",
            default="default",
            metavar="off|default|GROUP=HZ:BETA,...",
            help="One Euro filter on the weights, per region group (eyes, mouth, rest): min cut-off Hz and beta, "
            "e.g. eyes=4:1,mouth=2.5:0.6; default: the settings of solver_node.filtering.",
        ),
        click.option(
            "--vertex-filter",
            default="off",
            metavar="off|default|GROUP=HZ:BETA,...",
            help="The same filter on the vertices (f32/f16 frames and what the rig solves from); off by default: "
            "per-frame solves are already stable.",
        ),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def _common(function):
    """Options shared by online and batch: the model, where it runs, how the session is tuned, logging."""
    function = log_options(function)
    options = [
        config_option(),
        click.option(
            "--model",
            "model_path",
            required=True,
            type=click.Path(dir_okay=False),
            help="model.onnx written by `trainer export`.",
        ),
        click.option(
            "--int8",
            "int8_path",
            type=click.Path(dir_okay=False),
            default=None,
            help="int8 model from `trainer calibrate` to run instead (checked against --model); "
            "default: MODEL_int8.onnx beside --model when --precision allows.",
        ),
        click.option(
            "--precision",
            type=click.Choice(("auto",) + PRECISIONS),
            default="auto",
            help="auto = measured at start-up: the fastest precision whose vertices stay within 0.1 mm of fp32 "
            "on the model's check frames (int8 needs MODEL_int8.onnx, bf16 a CPU with AVX-512 BF16 or AMX, "
            "fp16 TensorRT).",
        ),
        click.option(
            "--provider",
            type=click.Choice(("auto",) + PROVIDERS),
            default="auto",
            help="cpu (onnxruntime), openvino, cuda, tensorrt; auto = measured at start-up, the choice cached "
            "per model and machine in $FACECAP_CACHE_DIR (default ~/.cache/facecap).",
        ),
        click.option("--threads", type=click.IntRange(0, 256), default=0, help="Intra-op threads; 0 = physical cores."),
        click.option(
            "--spin/--no-spin",
            default=False,
            help="Let onnxruntime workers spin-wait (helps only on a machine with idle cores; "
            "much slower when anything else runs).",
        ),
        click.option(
            "--expect-topology",
            default=None,
            metavar="HASH",
            help="Refuse a model whose topology hash differs (16 hex digits).",
        ),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def _open_model(
    model_path, int8_path, precision, provider, threads, spin, expect_topology, batch_sizes=(1,)
) -> SolverModel:
    tuning = SessionTuning(intra_op_threads=threads, spin=spin)
    if "auto" in (provider, precision):
        model, _ = autoselect.choose(
            model_path,
            provider=provider,
            precision=precision,
            int8_path=int8_path,
            batch_sizes=batch_sizes,
            tuning=tuning,
            expected_topology=expect_topology,
        )
        return model
    int8_path = choose_int8_model(Path(model_path), int8_path and Path(int8_path), precision, provider)
    if int8_path is not None:
        log.info("running the int8 model %s (precision %s)", int8_path, precision)
    return SolverModel(
        model_path,
        provider=provider,
        expected_topology=expect_topology,
        int8_path=int8_path,
        precision=precision,
        tuning=tuning,
    )


def _curve_configs(secret, clients, server_key, connect_bind):
    """(server config for the sockets we bind, config for the frame socket), or (None, None) without CURVE."""
    if secret is None:
        if clients or server_key:
            raise click.UsageError("--curve-clients / --curve-server-key need --curve-secret")
        return None, None

    if not clients:
        raise click.UsageError(
            "--curve-secret needs --curve-clients (who may connect to the vertex and control sockets)"
        )
    if not connect_bind and not server_key:
        raise click.UsageError(
            "--curve-secret needs --curve-server-key (the capture node's public key) unless --connect-bind"
        )
    server = CurveServer.from_files(secret, clients)
    frames_curve = server if connect_bind else CurveClient.from_files(secret, server_key)
    return server, frames_curve


@click.group(cls=Group, context_settings=CONTEXT)
@config_option()
def main():
    """Solve face vertices from head-cam frames with an actor's model.onnx (onnxruntime or OpenVINO)."""


@main.command(cls=Command, context_settings=CONTEXT)
@_common
@click.option(
    "--connect",
    default=FRAMES_ENDPOINT,
    metavar="ENDPOINT",
    help="The capture node's frame stream to read (its PUB, or its PUSH with --connect-pattern pull).",
)
@click.option("--publish", default=VERTS_ENDPOINT, metavar="ENDPOINT", help="Vertex stream endpoint to bind (PUB).")
@click.option("--control", default=CONTROL_ENDPOINT, metavar="ENDPOINT", help="Control endpoint to bind (REP).")
@click.option(
    "--encodings",
    default="f32",
    help="Comma-separated vertex encodings, each on its own topic: "
    "f32, f16, pca (coefficients; decode with describe's basis).",
)
@click.option(
    "--lossless", is_flag=True, help="Solve every frame in order (offline replays) instead of only the newest."
)
@click.option(
    "--connect-pattern",
    type=click.Choice(["sub", "pull"]),
    default="sub",
    help="sub for a capture PUB stream, pull for a PUSH (lossless) stream.",
)
@click.option(
    "--connect-bind", is_flag=True, help="Bind --connect's endpoint instead (when the sender connects to us)."
)
@click.option(
    "--max-batch",
    type=click.IntRange(1, 1024),
    default=1,
    help="Lossless mode: solve up to this many queued frames per run.",
)
@click.option(
    "--heartbeat-s",
    type=click.FloatRange(0.05, 60),
    default=1.0,
    help="Heartbeat interval while no frames arrive, seconds.",
)
@click.option(
    "--curve-secret",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: this node's key pair; encrypts and authenticates every socket.",
)
@click.option(
    "--curve-clients",
    type=click.Path(),
    default=None,
    metavar="PATH",
    help="CURVE: public keys (a .key file or a folder of them) allowed on the vertex and control sockets "
    "(and on the frame socket with --connect-bind).",
)
@click.option(
    "--curve-server-key",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the capture node's public key (--connect's server).",
)
@_rig_options
def online(
    model_path,
    int8_path,
    precision,
    provider,
    threads,
    spin,
    expect_topology,
    log_level,
    log_json,
    connect,
    publish,
    control,
    encodings,
    lossless,
    connect_pattern,
    connect_bind,
    max_batch,
    heartbeat_s,
    curve_secret,
    curve_clients,
    curve_server_key,
    rig,
    rig_filter,
    vertex_filter,
):
    """Solve the newest frame as it arrives and publish vertex frames (and rig weights); answer describe/stats/ping."""
    setup_logging("solver", log_level, log_json)
    parse_weight_filter(rig_filter), parse_vertex_filter(vertex_filter)  # refuse a bad setting before the model loads
    try:
        encoding_list = parse_encodings(encodings)
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--encodings") from None
    server_curve, frames_curve = _curve_configs(curve_secret, curve_clients, curve_server_key, connect_bind)
    model = _open_model(
        model_path, int8_path, precision, provider, threads, spin, expect_topology, [max_batch if lossless else 1]
    )
    config = OnlineConfig(
        frames=connect,
        publish=publish,
        control=control,
        encodings=encoding_list,
        lossless=lossless,
        frames_pattern=connect_pattern,
        frames_bind=connect_bind,
        heartbeat_s=heartbeat_s,
        max_batch=max_batch,
        server_curve=server_curve,
        frames_curve=frames_curve,
        rig=rig,
        rig_filter=rig_filter,
        vertex_filter=vertex_filter,
    )
    node = OnlineSolver(model, config)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    node.start()
    announce_ready(log, **node.endpoints)  # bound endpoints (port 0 resolved) for launchers and tests
    clean = node.wait(stop)
    snapshot = node.stats_dict()
    log.info(
        "stopped after %d frames solved, %d skipped, %d bad messages",
        snapshot["frames_solved"],
        snapshot["frames_skipped"],
        snapshot["drops_bad_message"],
    )
    if not clean:
        raise FacecapError("a solver thread failed (see the log above); the node stopped")


def _batch_io(function):
    """Inputs and outputs shared by batch and farm: the same footage in, the same caches out."""
    options = [
        click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True)),
        click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder."),
        click.option(
            "--batch",
            "batch_size",
            type=click.IntRange(0, 4096),
            default=0,
            help="Frames per inference run; 0 = measure a few sizes and take the fastest.",
        ),
        click.option(
            "--formats",
            default="pc2,npy",
            help="Comma-separated outputs: pc2, npy, obj (OBJ sequence), usd (.usdc mesh cache, with the rig's blend "
            "shapes when the model has one; usd-core), weights-csv (the rig's weights as a Live Link Face take CSV, "
            "plus NAME_rig.csv under the rig's own names when they are not ARKit's).",
        ),
        click.option(
            "--overwrite",
            is_flag=True,
            help="Replace earlier results in --out, also another model's or footage's (without it they are refused), "
            "and ignore partial ones.",
        ),
        click.option(
            "--crop",
            default=None,
            metavar="X,Y,W,H",
            help="Crop rectangle in source pixels for footage not shot at the card's source size "
            "(default: the model card's crop).",
        ),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def _parse_batch_io(formats, crop):
    try:
        format_list = parse_formats(formats)
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--formats") from None
    crop_rect = None
    if crop is not None:
        try:
            crop_rect = Crop.parse(crop).as_tuple()
        except PreprocessError as error:
            raise click.BadParameter(str(error), param_hint="--crop") from None
    return format_list, crop_rect


@main.command(
    cls=Command,
    context_settings=CONTEXT,
    interrupted="solved frames are kept in the .partial files; rerun the same command to resume",
)
@_common
@_batch_io
@click.option("--progress/--no-progress", default=True, help="Show a progress bar per input.")
@_rig_options
def batch(
    model_path,
    int8_path,
    precision,
    provider,
    threads,
    spin,
    expect_topology,
    log_level,
    log_json,
    inputs,
    out_dir,
    batch_size,
    formats,
    overwrite,
    crop,
    progress,
    rig,
    rig_filter,
    vertex_filter,
):
    """Solve every frame of videos, image sequences or recorded takes, in order, into point caches."""
    setup_logging("solver", log_level, log_json)
    parse_weight_filter(rig_filter)
    parse_vertex_filter(vertex_filter)
    format_list, crop_rect = _parse_batch_io(formats, crop)
    model = _open_model(
        model_path, int8_path, precision, provider, threads, spin, expect_topology, [batch_size or AUTO_BATCH]
    )
    results = solve_inputs(
        model,
        [Path(p) for p in inputs],
        Path(out_dir),
        batch_size=batch_size,
        formats=format_list,
        overwrite=overwrite,
        crop=crop_rect,
        progress=progress,
        rig=rig,
        rig_filter=rig_filter,
        vertex_filter=vertex_filter,
    )
    for result in results:
        click.echo(f"{result.source}: {result.frames} frames -> {', '.join(str(p) for p in result.outputs)}")


@main.command(
    cls=Command,
    context_settings=CONTEXT,
    interrupted="finished chunks are kept under OUT/<name>.chunks; rerun the same command to resume",
)
@_common
@_batch_io
@click.option("--address", default="local", metavar="ADDRESS", help=f"Ray cluster: {ADDRESS_HELP}.")
@click.option(
    "--chunk-frames",
    type=click.IntRange(1, 1_000_000),
    default=DEFAULT_CHUNK_FRAMES,
    help="Frames per chunk (rounded up to whole batches); one long take spreads over many workers.",
)
@click.option(
    "--workers",
    type=click.IntRange(0, 100_000),
    default=0,
    help="Ray actors to start; 0 = as many as the cluster fits.",
)
@click.option(
    "--cpus-per-worker",
    type=click.FloatRange(0.1, 256),
    default=1.0,
    help="CPUs Ray reserves for each worker (its onnxruntime threads unless --threads).",
)
@click.option("--progress/--no-progress", default=True, help="Show one progress bar for the whole job.")
@_rig_options
def farm(
    model_path,
    int8_path,
    precision,
    provider,
    threads,
    spin,
    expect_topology,
    log_level,
    log_json,
    inputs,
    out_dir,
    batch_size,
    formats,
    overwrite,
    crop,
    address,
    chunk_frames,
    workers,
    cpus_per_worker,
    progress,
    rig,
    rig_filter,
    vertex_filter,
):
    """Solve like batch, spread over a Ray cluster in chunks of frames; the same output bytes as batch."""
    setup_logging("solver", log_level, log_json)
    parse_weight_filter(rig_filter)
    parse_vertex_filter(vertex_filter)
    format_list, crop_rect = _parse_batch_io(formats, crop)
    report = farm_inputs(
        model_path,
        [Path(p) for p in inputs],
        Path(out_dir),
        address=address,
        chunk_frames=chunk_frames,
        batch_size=batch_size,
        formats=format_list,
        overwrite=overwrite,
        crop=crop_rect,
        provider=provider,
        precision=precision,
        int8_path=int8_path,
        threads=threads,
        spin=spin,
        expect_topology=expect_topology,
        workers=workers,
        cpus_per_worker=cpus_per_worker,
        progress=progress,
        rig=rig,
        rig_filter=rig_filter,
        vertex_filter=vertex_filter,
    )
    for result in report.results:
        done = "already solved" if result.skipped else "frames ->"
        click.echo(f"{result.source}: {result.frames} {done} {', '.join(str(p) for p in result.outputs)}")
    click.echo(report.summary())


if __name__ == "__main__":
    main()
