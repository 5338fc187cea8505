"""The command-line plumbing every facecap command is built on.

- `Command` / `Group`: click classes whose commands turn a `FacecapError` into `Error: <message>` and
  its documented exit code, a file-system error that names its file into one line too, Ctrl-C into
  exit 130 (with the command's `interrupted=` hint), and anything unexpected into its traceback and
  exit 70 (a bug must stay visible as one). Every command and group uses them (`cls=`), so no command
  keeps its own list of exceptions to catch.
- `CONTEXT`: -h/--help and defaults shown, the same on every command (the classes apply it by default).
- `log_options`: `--log-level` and `--log-json`; the command calls `setup_logging(node, level, json)`.
- `config_option` (from `common.config`): `--config FILE.toml`, the one config mechanism.
- `Size`: the one `AxB` option type, saying which order it means (ROWSxCOLUMNS or WIDTHxHEIGHT).
"""

from __future__ import annotations

import errno
import sys
import traceback

import click

from common.config import config_option, leftover_keys
from common.errors import ExitCode, FacecapError
from common.logs import LEVELS, setup_logging

__all__ = ["CONTEXT", "Command", "Group", "Size", "config_option", "log_options", "parse_size", "setup_logging"]

CONTEXT = {"show_default": True, "help_option_names": ["-h", "--help"], "max_content_width": 110}
_OUTPUT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}


class _Reported(click.ClickException):
    """A FacecapError on its way out through click's own error printing, with the error's exit code."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = int(exit_code)  # type: ignore[misc]  # click reads it per instance; its stubs say ClassVar


def _invoke_reporting(invoke, ctx: click.Context, interrupted: str | None):
    try:
        return invoke(ctx)
    except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
        raise
    except FacecapError as error:
        raise _Reported(str(error), error.exit_code) from None
    except KeyboardInterrupt:
        click.echo("\ninterrupted" + (f"; {interrupted}" if interrupted else ""), err=True)
        raise click.exceptions.Exit(ExitCode.INTERRUPTED) from None
    except OSError as error:
        if error.filename is None:  # not about a file the user named: a bug until shown otherwise
            traceback.print_exc()
            raise click.exceptions.Exit(ExitCode.INTERNAL) from None
        what = "no space left on device" if error.errno == errno.ENOSPC else (error.strerror or str(error))
        code = ExitCode.NO_SPACE if error.errno in _OUTPUT_ERRNOS else ExitCode.INPUT
        raise _Reported(f"{error.filename}: {what}", code) from None
    except Exception:
        traceback.print_exc()
        print("facecap: this is a bug; please report it with the traceback above", file=sys.stderr)
        raise click.exceptions.Exit(ExitCode.INTERNAL) from None


class Command(click.Command):
    """A facecap command: CONTEXT settings, errors reported as above; `interrupted=` says what Ctrl-C keeps."""

    def __init__(
        self, name: str | None, *, interrupted: str | None = None, context_settings: dict | None = None, **kwargs
    ):
        super().__init__(name, context_settings={**CONTEXT, **(context_settings or {})}, **kwargs)
        self.interrupted = interrupted

    def invoke(self, ctx: click.Context):
        return _invoke_reporting(super().invoke, ctx, self.interrupted)


class Group(click.Group):
    """A facecap command group: subcommands default to `Command` / `Group`, settings and errors as `Command`."""

    command_class = Command

    def __init__(
        self, name: str | None, *, interrupted: str | None = None, context_settings: dict | None = None, **kwargs
    ):
        super().__init__(name, context_settings={**CONTEXT, **(context_settings or {})}, **kwargs)
        self.interrupted = interrupted

    def invoke(self, ctx: click.Context):
        if not getattr(ctx, "_protected_args", None) and not ctx.args:
            leftover_keys(ctx)  # run without a subcommand: keys meant for one have nowhere to go
        return _invoke_reporting(super().invoke, ctx, self.interrupted)


Group.group_class = Group


def log_options(function):
    """--log-level and --log-json on a command; the command calls setup_logging(node, log_level, log_json)."""
    function = click.option(
        "--log-json", is_flag=True, default=False, help="Log as JSON lines (time, level, node, logger, message)."
    )(function)
    return click.option("--log-level", type=click.Choice(LEVELS), default="info", help="Least severe level logged.")(
        function
    )


ORDERS = {"rows-columns": ("ROWS", "COLUMNS"), "width-height": ("WIDTH", "HEIGHT")}


def parse_size(value, order: str, min_px: int = 1, max_px: int | None = None) -> tuple[int, int]:
    """'240x320' (or [240, 320] from a config) -> (240, 320), in the `order` named; ValueError says what was expected.

    `order` is "rows-columns" (an array shape: the network input) or "width-height" (a picture or window size).
    """
    first, second = ORDERS[order]
    example = "240x320" if order == "rows-columns" else "640x480"
    try:
        parts = list(value) if isinstance(value, list | tuple) else str(value).lower().replace(" ", "").split("x")
        if len(parts) != 2 or any(isinstance(p, bool | float) for p in parts):
            raise ValueError
        a, b = (int(p) for p in parts)
    except (TypeError, ValueError):
        raise ValueError(f"expected {first}x{second} such as {example}, got {value!r}") from None
    if min(a, b) < min_px or (max_px is not None and max(a, b) > max_px):
        bounds = f"{min_px}..{max_px}" if max_px is not None else f">= {min_px}"
        raise ValueError(f"expected {first.lower()} and {second.lower()} of {bounds} pixels each, got {a}x{b}")
    return a, b


class Size(click.ParamType):
    """An `AxB` option: `Size("rows-columns")` for array shapes, `Size("width-height")` for picture sizes."""

    name = "size"

    def __init__(self, order: str, min_px: int = 1, max_px: int | None = None):
        if order not in ORDERS:
            raise ValueError(f"order {order!r}: expected one of {sorted(ORDERS)}")
        self.order, self.min_px, self.max_px = order, min_px, max_px

    def get_metavar(self, param, ctx=None) -> str:
        return "x".join(ORDERS[self.order])

    def convert(self, value, param, ctx):
        try:
            return parse_size(value, self.order, self.min_px, self.max_px)
        except ValueError as error:
            self.fail(str(error), param, ctx)
