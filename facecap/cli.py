"""`facecap`: demo | run | keys | record — the whole chain, one shoot from one config, CURVE keys, a recorder.

facecap demo                      # synthetic actor end to end, with a summary
facecap run shoot.toml --role solver
facecap keys keys/                # CURVE key pairs for every role
facecap record --connect tcp://127.0.0.1:5560 --control tcp://127.0.0.1:5561 --out take01/
facecap livelink --to 127.0.0.1:11111 --subject anna   # rig/weights as Live Link Face packets

This module only parses options and wires the parts together (the launcher's sequencing included).
"""

import json
import logging
import sys
import time
from pathlib import Path

import click
from tqdm import tqdm

from common.cli import CONTEXT, Command, Group, config_option, log_options, setup_logging
from common.config import read_config
from common.errors import FacecapError, PeerUnavailable
from common.logs import announce_ready
from facecap.demo import DemoOptions
from facecap.demo import demo as run_demo
from facecap.livelink import DEFAULT_PORT, parse_target, stream_livelink
from facecap.processes import Node, check_options, config_argv, stop_all
from facecap.recorder import record_stream
from facecap.shoot import ROLE_ORDER, plan
from protocol.curve import CurveClient, generate_keypair
from protocol.sockets import CONTROL_ENDPOINT, VERTS_ENDPOINT

log = logging.getLogger("facecap")

ROLES = {  # config section -> node command
    "capture": "capture-node run",
    "solver": "solver-node online",
    "viewer": "viewer",
    "recorder": "facecap record",
}
KEY_ROLES = ("capture", "solver", "viewer", "recorder", "engine")
ANNOUNCES_READY = {"solver", "recorder"}  # roles whose node logs a `ready` line (common.logs.announce_ready)
READY_TIMEOUT_S = 180.0  # a solver loading a large model on a busy machine; a recorder waiting for it


@click.group(cls=Group, context_settings=CONTEXT)
@config_option()
def main():
    """Facial performance capture: the whole chain (Laine et al. 2017)."""


@main.command(cls=Command, context_settings=CONTEXT)
@click.option(
    "--workdir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/demo"),
    help="Where the actor, runs, take, caches and screenshots go (reused when the options match).",
)
@click.option("--minutes", type=click.FloatRange(min=0.05), default=2.0, help="Synthetic actor length.")
@click.option("--seed", type=int, default=0, help="Seed of the synthetic actor and the fit.")
# Half the paper's 1200 x 1600 by default: llvmpipe renders a quarter of the pixels ~3x faster, which keeps a
# cold demo inside 20 minutes on two cores, and the network sees the same 4:3 crop scaled to its input either way.
@click.option("--width", type=click.IntRange(min=64), default=600, help="Centre-camera frame width, px (paper: 1200).")
@click.option(
    "--height", type=click.IntRange(min=64), default=800, help="Centre-camera frame height, px (paper: 1600)."
)
@click.option("--preset", default="quick", help="Training preset (trainer/presets).")
@click.option("--shot", default=None, help="Held-out shot to replay [default: the longest validation shot].")
@click.option("--int8/--no-int8", default=True, help="Calibrate an int8 model and solve with it.")
@click.option("--base-port", type=click.IntRange(1024, 65000), default=5550, help="First of the loopback ports used.")
@click.option("--window/--no-window", default=False, help="Open the viewer window when a display exists.")
@log_options
@config_option()
def demo(log_level, log_json, **options):
    """Synthetic actor -> fit -> export/calibrate -> capture -> solver -> recorder + viewer -> summary."""
    # The demo's narration is what a person runs it for: on stdout, in the one format, beside its summary.
    setup_logging("demo", log_level, log_json, stream=sys.stdout)
    run_demo(DemoOptions(**options))


@main.command(cls=Command, context_settings=CONTEXT)
@click.argument("shoot", metavar="SHOOT.toml", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "--role",
    "roles",
    multiple=True,
    type=click.Choice(sorted(ROLES)),
    help="Roles to start on this machine [default: every section in the config].",
)
@click.option("--logs", type=click.Path(file_okay=False, path_type=Path), default=Path("logs"), help="Node logs.")
@log_options
@config_option()
def run(shoot: Path, roles: tuple[str, ...], logs: Path, log_level: str, log_json: bool):
    """Start a shoot's nodes from one TOML file: one [section] per role, keys = the node's own options.

    Every role's keys are checked against its node's options before anything starts; each node then gets
    its table as its own --config file (LOGS/ROLE.toml). A head-cam machine runs `--role capture`, the GPU
    machine `--role solver`, the operator screen `--role viewer --role recorder`. The solver and the recorder
    are waited for until they announce they are ready before the next role starts, so capture never sends
    into a chain that is still starting. Ctrl-C stops them capture-first, so the take closes cleanly.
    """
    setup_logging("launcher", log_level, log_json)
    cfg = read_config(shoot)
    unknown = sorted(k for k, v in cfg.items() if (k not in ROLES and k != "shoot") or not isinstance(v, dict))
    if unknown:
        raise click.BadParameter(
            f"{shoot}: unknown section(s) {unknown}; expected {sorted(ROLES)} and [shoot]", param_hint="SHOOT.toml"
        )
    chosen = roles or tuple(r for r in ROLE_ORDER if r in cfg)
    if not chosen:  # nothing to start: without this the watch loop below waits on no node for ever
        raise click.BadParameter(
            f"{shoot}: no node to start; expected one or more sections of {sorted(ROLES)} "
            "(see facecap/shoot.example.toml)",
            param_hint="SHOOT.toml",
        )
    missing = [r for r in chosen if r not in cfg]
    if missing:
        raise click.BadParameter(f"{shoot}: no [{missing[0]}] section for --role {missing[0]}", param_hint="--role")
    planned = plan(shoot, cfg, chosen)
    for item in planned:  # every table checked before the first node starts
        check_options(ROLES[item.role], item.table, f"{shoot}: [{item.name.replace('-', '.', 1)}] ")
    nodes = []
    try:
        for i, item in enumerate(planned):
            where = f"{shoot}: [{item.name.replace('-', '.', 1)}] "
            argv = config_argv(ROLES[item.role], item.table, logs / f"{item.name}.toml", where)
            nodes.append(Node(item.name, argv, logs / f"{item.name}.log").start())
            log.info("started %s: %s  (log %s)", item.name, " ".join(argv), logs / f"{item.name}.log")
            if item.role in ANNOUNCES_READY and i + 1 < len(planned):
                # The next node depends on this one: capture must not send frames before the solver
                # serves and the recorder's subscription has reached it, or the first frames are lost.
                ready = nodes[-1].wait_ready(READY_TIMEOUT_S)
                log.info("%s ready: %s", item.name, " ".join(f"{k}={v}" for k, v in ready.items()))
        while all(n.running for n in nodes):
            time.sleep(0.5)
        ended = [n for n in nodes if not n.running]
        for n in ended:
            log.error(
                "%s exited with %s; stopping the others. Last lines:\n%s", n.name, n.process.returncode, n.log_tail()
            )
    except KeyboardInterrupt:
        ended = []
        log.info("stopping (capture first)")
    finally:
        stop_all(nodes[::-1])
    failed = [n.name for n in ended if n.process.returncode != 0]
    if failed:
        raise FacecapError(f"{', '.join(failed)} failed; logs in {logs}")


@main.command(cls=Command, context_settings=CONTEXT)
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
@click.option("--role", "roles", multiple=True, default=KEY_ROLES, help="Key pairs to make.")
@config_option()
def keys(directory: Path, roles: tuple[str, ...]):
    """Make CURVE key pairs (ROLE.key public, ROLE.key_secret mode 0600) for every role of a shoot.

    Servers (capture, solver) take their .key_secret and the clients' .key files as the allow-list;
    clients take their own .key_secret and the server's .key.
    """
    for role in roles:
        public, secret = generate_keypair(directory, role)
        click.echo(f"{role}: {public} (share) / {secret} (keep on the {role} machine only)")


@main.command(cls=Command, context_settings=CONTEXT)
@click.option("--connect", default=VERTS_ENDPOINT, metavar="ENDPOINT", help="Solver vertex stream (PUB).")
@click.option(
    "--control", default=CONTROL_ENDPOINT, metavar="ENDPOINT", help="Solver control socket (REP) for describe."
)
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Folder for vertices.pc2, mesh.obj, stream.fcrec and frames.json.",
)
@click.option("--encoding", type=click.Choice(["f32", "f16", "pca"]), default="f32", help="Topic to record.")
@click.option(
    "--timeout-s",
    type=click.FloatRange(min=0.1),
    default=60.0,
    help="How long to wait for the solver's describe answer on --control before giving up (exit 5).",
)
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Stop after N frames.")
@click.option(
    "--subject",
    default=None,
    help="Record only this actor's frames (hdr.subj), when one stream carries several subjects.",
)
@click.option(
    "--idle-stop-s",
    type=click.FloatRange(min=0.1),
    default=None,
    help="Stop when no frame came for this long after the first [default: record until Ctrl-C].",
)
@click.option(
    "--curve-secret",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: this recorder's key pair; needs --curve-server-key.",
)
@click.option(
    "--curve-server-key",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the solver's public key (secures --connect and --control).",
)
@click.option("--overwrite", is_flag=True, help="Replace an earlier recording in --out (once this one has frames).")
@click.option("--append", is_flag=True, help="Add to an earlier recording in --out (the same model only).")
@log_options
@config_option()
def record(
    connect,
    control,
    out_dir,
    encoding,
    timeout_s,
    frames,
    subject,
    idle_stop_s,
    curve_secret,
    curve_server_key,
    overwrite,
    append,
    log_level,
    log_json,
):
    """Record a solver's vertex stream losslessly to a PC2 point cache (+ template OBJ and raw stream)."""
    setup_logging("recorder", log_level, log_json)
    curve = None
    if overwrite and append:
        raise click.UsageError("--overwrite and --append exclude each other")
    if curve_secret or curve_server_key:
        if not (curve_secret and curve_server_key):
            raise click.UsageError("CURVE needs both --curve-secret and --curve-server-key")
        curve = CurveClient.from_files(curve_secret, curve_server_key)
    with tqdm(desc="recorded", unit="frame", total=frames) as bar:
        result = record_stream(
            connect,
            control,
            out_dir,
            encoding=encoding,
            frames=frames,
            idle_stop_s=idle_stop_s,
            describe_timeout_s=timeout_s,
            curve=curve,
            progress=bar,
            subject=subject,
            overwrite=overwrite,
            append=append,
            on_ready=lambda: announce_ready(log, connect=connect),
        )
    if not result.frames_added:
        raise PeerUnavailable(f"no frame arrived from {connect}; {out_dir} left as it was")
    click.echo(
        f"recorded {result.frames_added} frames"
        + (f", {result.frames} in all," if result.frames != result.frames_added else "")
        + f" to {result.cache_path} (gaps {result.sequence_gaps}, "
        f"restarts {result.restarts}, latency p50 {result.latency_ms_p50:.1f} ms p99 {result.latency_ms_p99:.1f} ms)"
    )


@main.command(cls=Command, context_settings=CONTEXT)
@click.option("--connect", default=VERTS_ENDPOINT, metavar="ENDPOINT", help="Solver stream (PUB) with rig/weights.")
@click.option(
    "--control", default=CONTROL_ENDPOINT, metavar="ENDPOINT", help="Solver control socket (REP) for describe."
)
@click.option(
    "--to",
    "target",
    default=f"127.0.0.1:{DEFAULT_PORT}",
    metavar="HOST:PORT",
    help="Where Unreal's Live Link Face source listens (its default port is 11111).",
)
@click.option("--subject", default="facecap", help="Live Link subject name the engine shows.")
@click.option("--device-id", default=None, help="Device id sent with every packet [default: stable per subject].")
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Stop after N packets.")
@click.option(
    "--idle-stop-s",
    type=click.FloatRange(min=0.1),
    default=None,
    help="Stop when no weights came for this long after the first [default: run until Ctrl-C].",
)
@click.option(
    "--curve-secret",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: this client's key pair; needs --curve-server-key.",
)
@click.option(
    "--curve-server-key",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the solver's public key (secures --connect and --control).",
)
@log_options
@config_option()
def livelink(
    connect, control, target, subject, device_id, frames, idle_stop_s, curve_secret, curve_server_key, log_level,
    log_json,
):  # fmt: skip
    """Send a solver's rig/weights to Unreal as Live Link Face UDP packets (ARKit curves, no plugin)."""
    setup_logging("livelink", log_level, log_json)
    curve = None
    if curve_secret or curve_server_key:
        if not (curve_secret and curve_server_key):
            raise click.UsageError("CURVE needs both --curve-secret and --curve-server-key")
        curve = CurveClient.from_files(curve_secret, curve_server_key)
    result = stream_livelink(
        connect, control, parse_target(target), subject, device_id=device_id, frames=frames,
        idle_stop_s=idle_stop_s, curve=curve,
    )  # fmt: skip
    click.echo(
        f"sent {result.packets} Live Link Face packets for subject {result.subject} (device {result.device_id}); "
        f"curves sent as 0: {', '.join(result.missing) or 'none'}"
    )


@main.command("livelink-demo", cls=Command, context_settings=CONTEXT)
@click.option(
    "--workdir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/livelink-demo"),
    help="Where the actor, run, capture and take go (reused when the options match).",
)
@click.option("--minutes", type=click.FloatRange(min=0.05), default=0.5, help="Synthetic actor length.")
@click.option("--preset", default="tiny", help="Training preset of the demo's model (trainer/presets).")
@click.option("--subject", default="facecap-demo", help="Live Link subject name.")
@click.option("--base-port", type=click.IntRange(1024, 65000), default=5650, help="First of the local TCP ports.")
@log_options
@config_option()
def livelink_demo(workdir, minutes, preset, subject, base_port, log_level, log_json):
    """rig/weights from the live chain as Live Link Face packets: a capture decoded by pylivelinkface, plus the
    take's weights CSVs and USD."""
    from facecap.livelink_demo import demo_options
    from facecap.livelink_demo import livelink_demo as run

    setup_logging("livelink-demo", log_level, log_json)
    summary = run(
        demo_options(workdir=workdir, minutes=minutes, preset=preset, width=300, height=400, base_port=base_port,
                     int8=False),
        subject,
    )  # fmt: skip
    click.echo(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
