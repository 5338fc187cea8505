"""Reading and writing the small TOML files of an actor_dir (actor.toml, shot.toml, mesh.toml).

Reading uses the standard library's tomllib. Writing covers exactly what those files hold (tables
of strings, ints, floats, bools and flat arrays of them) so no extra dependency is needed. Must
never write anything tomllib cannot read back to equal values.
"""

from __future__ import annotations

import math
import re
import tomllib

from common.atomic import atomic_write

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # repr is the shortest text that round-trips the double exactly
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
        escaped = "".join(c if ord(c) >= 0x20 else f"\\u{ord(c):04x}" for c in escaped)
        return f'"{escaped}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if hasattr(value, "item"):  # numpy scalar
        return _value(value.item())
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _key(key: str) -> str:
    # Bare keys are only letters, digits, "_" and "-"; anything else (file names: "video.mkv") is quoted.
    return key if _BARE_KEY.fullmatch(key) else _value(key)


def _is_table_array(value) -> bool:
    return isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, dict) for v in value)


def dumps(data: dict) -> str:
    """Top-level keys first, then one [table] per nested dict and one [[table]] per dict of a list of
    dicts (one level deep, as our files need). A None value inside a table is left out (TOML has no null)."""
    lines = []
    tables = []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value, False))
        elif _is_table_array(value):
            tables.extend((key, table, True) for table in value)
        else:
            lines.append(f"{_key(key)} = {_value(value)}")
    for name, table, repeated in tables:
        if lines:
            lines.append("")
        lines.append(f"[[{_key(name)}]]" if repeated else f"[{_key(name)}]")
        for key, value in table.items():
            if isinstance(value, dict):
                raise TypeError(f"TOML writer supports one table level; [{name}].{key} is a table")
            if value is not None:
                lines.append(f"{_key(key)} = {_value(value)}")
    return "\n".join(lines) + "\n"


def write_toml(path, data: dict, header_comment: str = "") -> None:
    text = dumps(data)
    if header_comment:
        text = "".join(f"# {line}\n" for line in header_comment.splitlines()) + text
    with atomic_write(path, "w") as fh:
        fh.write(text)


def read_toml(path) -> dict:
    """Parse a TOML file; raises tomllib.TOMLDecodeError (also for text that is not UTF-8) or OSError."""
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise tomllib.TOMLDecodeError(
            f"not UTF-8 text: byte 0x{data[error.start]:02x} on line {line}; TOML files must be saved as UTF-8"
        ) from None
    return tomllib.loads(text)
