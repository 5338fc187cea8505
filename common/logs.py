"""The one log format of every node, the demo and the trainer: time, level, node, message.

    2026-12-16 07:03:50.123 INFO solver: ready frames=tcp://127.0.0.1:5550 publish=tcp://127.0.0.1:5560 ...

`--log-json` writes the same records as JSON lines (`{"time", "level", "node", "logger", "message"}`)
for log shippers. Must never configure logging anywhere but through `setup_logging`.

The node's name is baked into the formatter, not added by a filter, so helpers that move the handler
(tqdm's `logging_redirect_tqdm`, which keeps log lines above a progress bar) keep the format whole.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time

LEVELS = ("debug", "info", "warning", "error")
TEXT_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s {node}: %(message)s"
TIME_FORMAT = "%Y-%m-%d %H:%M:%S"


class TextFormatter(logging.Formatter):
    def __init__(self, node: str):
        super().__init__(TEXT_FORMAT.format(node=node.replace("%", "%%")), TIME_FORMAT)
        self.node = node


class JsonLinesFormatter(logging.Formatter):
    def __init__(self, node: str):
        super().__init__()
        self.node = node

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": time.strftime(TIME_FORMAT, time.localtime(record.created)) + f".{int(record.msecs):03d}",
            "level": record.levelname,
            "node": self.node,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, ensure_ascii=False)


def setup_logging(node: str, level: str = "info", json_lines: bool = False, stream=None) -> None:
    """Route every logger of the process to one handler on stderr in the project's format (idempotent)."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonLinesFormatter(node) if json_lines else TextFormatter(node))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())


# --- readiness ---------------------------------------------------------------------------------------
# A node that others wait for logs one `ready` line once it serves: its sockets are bound (port 0 resolved
# to the kernel's pick) and, for a subscriber, its subscription has reached the publisher. A launcher or a
# test reads the bound endpoints back from that line instead of probing ports or sleeping.

READY_MESSAGE = "ready"


def announce_ready(logger: logging.Logger, **endpoints: str) -> None:
    """Log `ready key=value ...` (values must not contain spaces: endpoints, paths)."""
    logger.info(" ".join([READY_MESSAGE, *(f"{key}={value}" for key, value in endpoints.items())]))


def find_ready(log_text: str) -> dict[str, str] | None:
    """The fields of the first `ready` line in a node's log (text or JSON lines), or None before it."""
    for line in log_text.splitlines():
        message = _message_of(line)
        if message is None or message.split(" ", 1)[0] != READY_MESSAGE:
            continue
        fields = message.split()[1:]
        if all("=" in field for field in fields):
            return dict(field.split("=", 1) for field in fields)
    return None


def _message_of(line: str) -> str | None:
    # A progress bar may share the line (tqdm rewrites its line with \r and no newline): look inside it.
    start = line.find('{"time"')
    if start >= 0:
        try:
            entry = json.loads(line[start:])
        except json.JSONDecodeError:
            return None
        return entry.get("message") if isinstance(entry, dict) else None
    found = _TEXT_LINE.search(line)
    return found.group(1) if found else None


_TEXT_LINE = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} [A-Z]+ [^:\s]+: (.*)$")
