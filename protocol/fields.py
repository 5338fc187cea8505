"""Strict readers of decoded msgpack fields: the one place that says what "an int", "a name" or "a hash" is.

Every message module reads its fields through these, so a wrong type, a bool where an int is due or
a float where an int is due fails the same way everywhere, naming the field by its dotted path from
the top-level map (PROTOCOL.md section 15). They only check; they must never coerce a value into
another type (an int is accepted where a float is due, never the reverse).
"""

import math
import re
from typing import Literal, overload

from protocol.errors import ProtocolError

U64 = (0, 2**64 - 1)
I64 = (-(2**63), 2**63 - 1)
I31 = (0, 2**31 - 1)
# Subjects and slates end up in directory names and subscription prefixes: a small, safe alphabet.
NAME_TOKEN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
HASH16 = re.compile(r"[0-9a-f]{16}")


def names(types) -> str:
    return " or ".join(t.__name__ for t in (types if isinstance(types, tuple) else (types,)))


def get(obj: dict, key: str, path: str, types, *, optional=False, default=None):
    """obj[key] checked against `types`; absent (or nil when optional) gives `default` or "missing"."""
    if key not in obj or (optional and obj[key] is None):
        if optional:
            return default
        raise ProtocolError(f"{path}.{key}", "missing")
    value = obj[key]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise ProtocolError(f"{path}.{key}", f"expected {names(types)}, got a boolean")
    if not isinstance(value, types):
        raise ProtocolError(f"{path}.{key}", f"expected {names(types)}, got {type(value).__name__}")
    return value


def read_int(obj, key, path, bounds, *, optional=False, default=0) -> int:
    value = get(obj, key, path, int, optional=optional, default=default)
    if value is not None and not bounds[0] <= value <= bounds[1]:
        raise ProtocolError(f"{path}.{key}", f"expected an integer in [{bounds[0]}, {bounds[1]}], got {value}")
    return value


def read_bool(obj, key, path, *, optional=False, default=False) -> bool:
    return get(obj, key, path, bool, optional=optional, default=default)


def read_float(obj, key, path, *, optional=False, default=None) -> float | None:
    value = get(obj, key, path, (float, int), optional=optional, default=default)
    return None if value is None else float(value)


@overload
def read_str(obj, key, path, *, optional: Literal[False] = False, max_bytes: int | None = None) -> str: ...
@overload
def read_str(obj, key, path, *, optional: bool, max_bytes: int | None = None) -> str | None: ...
def read_str(obj, key, path, *, optional=False, max_bytes: int | None = None) -> str | None:
    value = get(obj, key, path, str, optional=optional)
    if value is not None and max_bytes is not None and len(value.encode("utf-8")) > max_bytes:
        raise ProtocolError(f"{path}.{key}", f"at most {max_bytes} bytes of UTF-8, got {len(value.encode('utf-8'))}")
    return value


def int_list(obj, key, path, length, bounds=I31) -> tuple[int, ...]:
    value = get(obj, key, path, list)
    if len(value) != length or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ProtocolError(f"{path}.{key}", f"expected {length} integers, got {value!r}")
    if not all(bounds[0] <= v <= bounds[1] for v in value):
        raise ProtocolError(f"{path}.{key}", f"expected values in [{bounds[0]}, {bounds[1]}], got {value!r}")
    return tuple(value)


def str_map(obj, path) -> dict[str, str]:
    if not isinstance(obj, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in obj.items()):
        raise ProtocolError(path, "expected a map of strings to strings")
    return dict(obj)


def check_token(value, field: str) -> str:
    """A subject or slate: 1-64 of A-Z a-z 0-9 _ . -, starting with a letter or digit."""
    if not isinstance(value, str) or isinstance(value, bool):
        raise ProtocolError(field, f"expected a str, got {type(value).__name__}")
    if NAME_TOKEN.fullmatch(value) is None:
        raise ProtocolError(
            field, f"expected 1-64 characters of A-Z a-z 0-9 _ . - starting with a letter or digit, got {value!r}"
        )
    return value


def check_hash16(value: str, field: str) -> str:
    """A topology or rig hash: exactly 16 lowercase hex digits."""
    if HASH16.fullmatch(value) is None:
        raise ProtocolError(field, f"expected 16 lowercase hex digits, got {value[:40]!r}")
    return value


def check_finite(value: float, field: str) -> float:
    if not math.isfinite(value):
        raise ProtocolError(field, f"expected a finite number, got {value!r}")
    return value
