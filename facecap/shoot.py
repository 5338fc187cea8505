"""A shoot file's nodes: which node runs with which options, one capture/solver pair per actor.

    [shoot]
    subjects = ["anna", "ben"]          # optional: several head-cams, one subject each
    [capture]                           # what every subject's capture node shares
    day_dir = "takes/day1"
    [capture.anna]                      # per subject: what differs (source, endpoints)
    source = "cam:0"
    [capture.ben]
    source = "cam:1"
    publish = "tcp://127.0.0.1:5570"

Without `subjects` every section is one node, as before. With them, `capture` and `solver` start once per
subject (the capture node gets `subject = NAME`, which its frames carry and its solver passes on), and
`viewer` and `recorder` start once per subject that has its own sub-table, else once. Endpoints two nodes
would both bind are refused before anything starts. This module only plans; facecap.processes starts.
"""

from dataclasses import dataclass
from pathlib import Path

import click

from protocol.fields import check_token
from protocol.sockets import (
    CAPTURE_CONTROL_ENDPOINT,
    CONTROL_ENDPOINT,
    FRAMES_ENDPOINT,
    PREVIEW_ENDPOINT,
    VERTS_ENDPOINT,
)

PER_SUBJECT_ROLES = ("capture", "solver")
# options a node binds: two nodes of one role may not share a value
BOUND_OPTIONS = {"capture": ("publish", "preview", "lossless", "control", "osc_port"), "solver": ("publish", "control")}
DEFAULTS = {
    "capture": {"publish": FRAMES_ENDPOINT, "preview": PREVIEW_ENDPOINT, "control": CAPTURE_CONTROL_ENDPOINT},
    "solver": {"publish": VERTS_ENDPOINT, "control": CONTROL_ENDPOINT},
}
ROLE_ORDER = ("solver", "recorder", "viewer", "capture")


@dataclass
class PlannedNode:
    name: str  # "capture" or "capture-anna": its log and config file names
    role: str
    table: dict
    subject: str | None = None


def _key(name: str) -> str:
    return name.replace("-", "_")


def subjects_of(shoot: Path, cfg: dict) -> list[str]:
    subjects = cfg.get("shoot", {}).get("subjects", [])
    if not isinstance(subjects, list) or not all(isinstance(s, str) for s in subjects):
        raise click.BadParameter(f"{shoot}: [shoot] subjects: expected a list of names, got {subjects!r}")
    for subject in subjects:
        try:
            check_token(subject, "subjects")
        except ValueError as error:
            raise click.BadParameter(f"{shoot}: [shoot] subjects: {error}") from None
    if len(set(subjects)) != len(subjects):
        raise click.BadParameter(f"{shoot}: [shoot] subjects: a name is listed twice ({subjects})")
    return subjects


def plan(shoot: Path, cfg: dict, roles: tuple[str, ...]) -> list[PlannedNode]:
    """The nodes to start, in start order (solvers first, capture last), each with its own option table."""
    subjects = subjects_of(shoot, cfg)
    nodes = []
    for role in ROLE_ORDER:
        if role not in roles:
            continue
        table = cfg[role]
        common = {k: v for k, v in table.items() if not isinstance(v, dict)}
        overrides = {k: v for k, v in table.items() if isinstance(v, dict)}
        stray = sorted(set(overrides) - set(subjects))
        if stray:
            raise click.BadParameter(
                f"{shoot}: [{role}.{stray[0]}]: not a subject; list it in [shoot] subjects = [...] "
                f"(subjects: {subjects or 'none'})"
            )
        if not subjects or (role not in PER_SUBJECT_ROLES and not overrides):
            nodes.append(PlannedNode(role, role, common))
            continue
        for subject in subjects if role in PER_SUBJECT_ROLES else [s for s in subjects if s in overrides]:
            merged = {**common, **overrides.get(subject, {})}
            if role == "capture":
                merged.setdefault("subject", subject)
            nodes.append(PlannedNode(f"{role}-{subject}", role, merged, subject))
    _check_bound(shoot, nodes)
    return nodes


def _check_bound(shoot: Path, nodes: list[PlannedNode]) -> None:
    for role, options in BOUND_OPTIONS.items():
        seen: dict[tuple[str, str], str] = {}
        for node in (n for n in nodes if n.role == role):
            values = {**DEFAULTS[role], **{_key(k): v for k, v in node.table.items()}}
            for option in options:
                value = values.get(option)
                if value in (None, "", 0) or str(value).endswith((":*", ":0")):
                    continue  # off, or a port the system picks
                other = seen.setdefault((option, str(value)), node.name)
                if other != node.name:
                    raise click.BadParameter(
                        f"{shoot}: [{node.name.replace('-', '.', 1)}] {option} = {value!r} is also "
                        f"[{other.replace('-', '.', 1)}]'s; every subject's node needs its own"
                    )
