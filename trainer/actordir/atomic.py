"""Write-temp-then-rename helpers: a crash mid-write never leaves a file that looks complete.

Every actordir writer goes through these. Must never write the final name directly.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

PARTIAL_SUFFIX = ".partial"


def partial_path(path) -> Path:
    """`x/vertices.pc2` -> `x/vertices.pc2.partial`: the name a file has until it is complete."""
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


def fsync_dir(directory) -> None:
    # The rename itself must be durable, not only the data: fsync the containing directory.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def commit(partial, final) -> None:
    """Atomically move a finished partial file/dir into place (replacing any old version)."""
    os.replace(partial, final)
    fsync_dir(Path(final).parent)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open `path.partial` for writing; on clean exit fsync and rename to `path`, on error delete it."""
    path = Path(path)
    tmp = partial_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(tmp, mode)
    try:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())
        fh.close()
        commit(tmp, path)
    except BaseException:
        fh.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def sha256_file(path, chunk_bytes: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks (videos are large)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()
