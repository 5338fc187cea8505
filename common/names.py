"""Names from files (an actor, a subject, a slate, a shot) made safe to use as one part of a file name.

A name in actor.toml or on the wire is text someone typed: it may hold `/`, `..`, control characters,
characters Windows refuses, or be hundreds of characters long. `safe_name` turns it into one path part
that stays readable (`Anna Lee` stays `Anna Lee`, `../../escaped_actor` becomes `escaped_actor`) and
can never climb out of the folder it is joined to. Standard library only; must never return a name with
a separator, a leading dot, a control character, or more than MAX_NAME_BYTES bytes of UTF-8.
"""

from __future__ import annotations

import hashlib
import re
import unicodedata

MAX_NAME_BYTES = 100  # well under every file system's 255-byte limit, leaving room for suffixes
_UNSAFE = re.compile(r'[/\\<>:"|?*]')  # separators on any system, and what Windows shares refuse
_DOTS = re.compile(r"\.{2,}")
_RUNS = re.compile(r"_{2,}")
_WINDOWS_RESERVED = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(10)), *(f"LPT{i}" for i in range(10))}
_HASH_CHARS = 8


def _tag(name: str) -> str:
    return hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:_HASH_CHARS]


def safe_name(name: str, max_bytes: int = MAX_NAME_BYTES) -> str:
    """`name` as one readable file-name part; names that had to be cut keep a short hash so they stay distinct."""
    text = unicodedata.normalize("NFC", str(name))
    # Control and format characters (newlines, escapes, bidi overrides) would mislead a terminal or a listing.
    text = "".join("_" if unicodedata.category(ch) in ("Cc", "Cf", "Cs", "Zl", "Zp") else ch for ch in text)
    text = _DOTS.sub("_", _UNSAFE.sub("_", text))
    text = _RUNS.sub("_", text).strip(" ._")
    if not text:
        return f"name-{_tag(str(name))}"
    if text.split(".")[0].upper() in _WINDOWS_RESERVED:
        text = f"{text}_"
    if len(text.encode("utf-8")) > max_bytes:
        room = max_bytes - _HASH_CHARS - 1
        cut = text.encode("utf-8")[:room].decode("utf-8", "ignore").rstrip(" ._")
        text = f"{cut}-{_tag(str(name))}"
    return text


def describe_renaming(name: str, what: str) -> str | None:
    """A note for `trainer check` and logs when a name is changed on its way into file names, else None."""
    safe = safe_name(name)
    if safe == name:
        return None
    return f"{what} {name!r} is not usable as a file name as it is; files use {safe!r}"
