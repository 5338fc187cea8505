"""`capture-node takes | record`: the day's take log, and record control of running capture nodes.

    capture-node takes day1/                                  # the take log as a table (or --json / --csv)
    capture-node record start --slate 12A --description "wide, line 3"
    capture-node record stop
    capture-node record circle                                # the last take; or --slate 12A --take 2
    capture-node record state --control tcp://10.0.0.10:5553 --control tcp://10.0.0.11:5553

Several --control endpoints (one head-cam per actor) get the same slate and take number: the first node
picks the number, the others are told it. This module only parses options and prints replies.
"""

import json
from dataclasses import asdict

import click

from capture_node.control import reply_line
from capture_node.takelog import CSV_NAME, format_table, read_day
from common.cli import CONTEXT, Command, config_option
from common.errors import FacecapError
from protocol.curve import CurveClient
from protocol.record_client import RecordClient
from protocol.sockets import CAPTURE_CONTROL_ENDPOINT


class RecordRefused(FacecapError):
    """A capture node refused a record request; the message is its reason."""


@click.command("takes", cls=Command, context_settings=CONTEXT)
@click.argument("day_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the rows as JSON.")
@click.option("--csv", "as_csv", is_flag=True, help=f"Print {CSV_NAME} as it is on disk.")
@config_option()
def takes_command(day_dir, as_json, as_csv):
    """Print a day directory's take log (every subject; takes cut short by a crash reconciled from disk)."""
    rows = read_day(day_dir)
    if as_csv:
        click.echo(open(f"{day_dir}/{CSV_NAME}").read(), nl=False)
    elif as_json:
        click.echo(json.dumps([asdict(r) for r in rows], indent=1))
    else:
        click.echo(format_table(rows))
        circled = sum(r.circled for r in rows)
        click.echo(f"{len(rows)} takes, {circled} circled, {sum(r.frames for r in rows)} frames")


@click.command("record", cls=Command, context_settings=CONTEXT)
@click.argument("action", type=click.Choice(["start", "stop", "state", "circle", "uncircle"]))
@click.option(
    "--control",
    "endpoints",
    multiple=True,
    default=[CAPTURE_CONTROL_ENDPOINT],
    metavar="ENDPOINT",
    help="Capture node control socket; repeat for several head-cams (one take number for all).",
)
@click.option("--slate", default=None, help="Slate (start: required; circle: default the last take's).")
@click.option("--take", type=click.IntRange(1, 999_999), default=None, help="Take number [default: the node's next].")
@click.option("--description", default=None, help="A note for the take log.")
@click.option("--timeout-s", type=click.FloatRange(min=0.1), default=30.0, help="Wait this long for each reply.")
@click.option(
    "--curve-secret",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key_secret",
    help="CURVE: this tool's key pair; needs --curve-server-key.",
)
@click.option(
    "--curve-server-key",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    metavar="NAME.key",
    help="CURVE: the capture node's public key.",
)
@config_option()
def record_command(action, endpoints, slate, take, description, timeout_s, curve_secret, curve_server_key):
    """Start, stop, query or circle takes on running capture nodes (`capture-node run --day-dir`)."""
    curve = None
    if curve_secret or curve_server_key:
        if not (curve_secret and curve_server_key):
            raise click.UsageError("CURVE needs both --curve-secret and --curve-server-key")
        curve = CurveClient.from_files(curve_secret, curve_server_key)
    if action == "start" and not slate:
        raise click.UsageError("record start needs --slate")
    clients = [RecordClient(ep, timeout_ms=int(timeout_s * 1000), curve=curve) for ep in endpoints]
    refused = []
    try:
        for client in clients:
            if action == "start":
                reply = client.start(slate, take, description)
                take = reply.take if reply.accepted else take  # the others record the same number
            elif action == "stop":
                reply = client.stop()
            elif action == "state":
                reply = client.state()
            else:
                if slate is None or take is None:
                    last = client.state()
                    if last.slate is None:
                        raise RecordRefused(f"{client.endpoint}: no take recorded yet, nothing to circle")
                    slate, take = slate or last.slate, take or last.take
                reply = client.circle(slate, take, action == "circle")
            click.echo(f"{client.endpoint}: {reply_line(reply)}")
            if not reply.accepted:
                refused.append(f"{client.endpoint}: {reply.code}: {reply.reason}")
    finally:
        for client in clients:
            client.close()
    if refused:
        raise RecordRefused("; ".join(refused))
