"""The one way to write a file so that a crash never leaves a complete-looking one.

A file is written under its partial name (`x/vertices.pc2` -> `x/vertices.pc2.partial`), its data
fsynced, then renamed over the final name, and the directory fsynced so the rename itself survives a
power cut. Readers therefore see the old file or the whole new one, never half of one, and an
interrupted writer leaves a `*.partial` that says what it is. Writers that pick the format from the
extension (USD) keep it last: `x/face.usdc` -> `x/face.partial.usdc`.

    with atomic_write(path, "w") as fh:       # a file we write ourselves
        fh.write(text)
    with atomic_path(path) as tmp:            # a library that writes by name (torch.onnx, USD, PyAV)
        library.save(tmp)
    commit(partial_dir, final_dir)            # a finished directory (or a file fsynced by its writer)

Standard library only (protocol and every layer above use it). Must never write the final name directly.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

PARTIAL_SUFFIX = ".partial"


def partial_path(path, keep_suffix: bool = False) -> Path:
    """The name a file has until it is complete: `name.partial`, or `stem.partial.suffix` with keep_suffix."""
    path = Path(path)
    if keep_suffix:
        return path.with_name(f"{path.stem}{PARTIAL_SUFFIX}{path.suffix}")
    return path.with_name(path.name + PARTIAL_SUFFIX)


def fsync_file(path) -> None:
    """Make a file's data durable when a library wrote it by name and did not fsync it."""
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def fsync_dir(directory) -> None:
    # The rename itself must be durable, not only the data. Some file systems refuse fsync on a
    # directory; the data is then as safe as that file system makes it.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def named(error: OSError, path) -> OSError:
    """The error with `path` as its file where the OS gave none (a write or close that hit a full disk), so
    the CLI reports it as one line naming the file instead of a bug."""
    if error.filename is None and error.errno is not None:
        return OSError(error.errno, error.strerror or os.strerror(error.errno), str(path))
    return error


def commit(partial, final) -> None:
    """Atomically move a finished partial file or directory into place (replacing any old version)."""
    os.replace(partial, final)
    fsync_dir(Path(final).parent)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", permissions: int | None = None, encoding: str | None = None):
    """Open `path.partial` for writing; on clean exit fsync and rename to `path`, on error delete it.

    `permissions` (e.g. 0o600 for a secret key) are given to the file as it is created, so it is never
    readable by others even for a moment (the umask still applies, as for any new file).
    """
    path = Path(path)
    tmp = partial_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if permissions is None:
        fh = open(tmp, mode, encoding=encoding)
    else:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, permissions)
        fh = os.fdopen(fd, mode, encoding=encoding)
    try:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())
        fh.close()
        commit(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):  # closing flushes again, and a full disk refuses that too
            fh.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if isinstance(error, OSError):
            raise named(error, path) from None
        raise


@contextlib.contextmanager
def atomic_path(path, keep_suffix: bool = False):
    """Yield the partial name for a writer that takes a path; on clean exit fsync it and rename it to
    `path`, on error delete it."""
    path = Path(path)
    tmp = partial_path(path, keep_suffix)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        yield tmp
        fsync_file(tmp)
        commit(tmp, path)
    except BaseException as error:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if isinstance(error, OSError):
            raise named(error, path) from None
        raise
