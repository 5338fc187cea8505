"""The one config mechanism of every facecap command: `--config FILE.toml`, whose values become the
command's option defaults, so flags given on the command line still win.

It lives in `common` because every command of every package uses it (and `facecap run` checks and hands
each role's table through it); it must stay free of anything but click and tomllib.

Rules (the same for every command):
- a key is a long option name, with dashes or underscores (`max-batch` or `max_batch`);
- a boolean flag takes `true` or `false` under any of its spellings, negative ones included:
  `progress = false`, `no-progress = true` and `no_progress = true` all turn progress off, `fast = true`
  turns `--realtime/--fast` to fast; a value that is not a boolean is refused;
- top-level keys are for the command given --config; a table named after a command (`[run]`, `[online]`,
  `[fit]`, `[strip]`) is for that command and wins over the top level. Given to a group, the group takes
  the top-level keys that are its own options and hands the rest, with the tables, to the subcommand
  that runs; on a subcommand, top-level keys that are options of its parent group are the group's;
- anything else is an error naming the file, the table, the key, and the keys that would have been
  understood: a typo never passes silently. Tables named after a sibling command are left alone, so
  one file serves a whole tool.
"""

from __future__ import annotations

import tomllib
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import click

_PENDING = "facecap.config.pending"  # ctx.meta: what a group's --config leaves for its subcommand
_ORIGINS = "facecap.config.origins"  # ctx.meta: command path -> {parameter name: config file}
_EXTRAS = "facecap.config.extras"  # ctx.meta: command path -> {key: value} for config-only keys
_FILES = "facecap.config.files"  # ctx.meta: command path -> the config file applied to it last


@dataclass
class _Pending:
    owner: click.Context  # the group whose --config it was
    path: Path
    top: dict  # top-level keys the group did not take
    tables: dict


def read_config(path) -> dict:
    """A TOML file as a dict; an unreadable or malformed file is a usage error naming it."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise click.BadParameter(f"{path}: cannot read ({error.strerror or error})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise click.BadParameter(f"{path}: not valid TOML ({error})") from None


def _normal(key: str) -> str:
    return key.replace("-", "_")


def spellings(command: click.Command) -> dict[str, tuple[click.Option, bool]]:
    """Every key a config may use for `command` -> (the option it sets, whether the key negates it)."""
    names: dict[str, tuple[click.Option, bool]] = {}
    for param in command.params:
        if not isinstance(param, click.Option) or param.name == "config":
            continue
        for flag in param.opts:
            if flag.startswith("--"):
                names[_normal(flag[2:])] = (param, False)
        for flag in param.secondary_opts:
            if flag.startswith("--"):
                names[_normal(flag[2:])] = (param, True)
    return names


def _value(option: click.Option, negated: bool, value, where: str, key: str):
    if option.is_flag and option.is_bool_flag:
        if not isinstance(value, bool):
            raise click.BadParameter(f"{where}key {key!r}: a flag; expected true or false, got {value!r}")
        return not value if negated else value
    if option.is_flag:
        if value is not True:
            raise click.BadParameter(f"{where}key {key!r}: a flag; expected true, got {value!r}")
        return option.flag_value
    if isinstance(value, bool) and not isinstance(option.type, click.types.BoolParamType):
        raise click.BadParameter(f"{where}key {key!r}: expected a value for --{key.replace('_', '-')}, got {value}")
    if isinstance(value, dict):
        raise click.BadParameter(f"{where}key {key!r}: expected a value, got a table")
    if option.multiple and not isinstance(value, list):
        value = [value]
    return value


def resolve_table(
    command: click.Command, table: dict, where: str, extra_keys: Collection[str] = (), skip: Collection[str] = ()
) -> tuple[dict, dict]:
    """A config table's keys for `command` -> ({parameter name: value}, {extra key: value}).

    `where` prefixes every message (`shoot.toml: [capture] `); keys in `skip` are left out (they belong
    to a parent group); keys in `extra_keys` are config-only values the command reads itself.
    """
    names = spellings(command)
    values: dict = {}
    extras: dict = {}
    given_as: dict = {}
    for key, item in table.items():
        normal = _normal(key)
        if normal in names:
            option, negated = names[normal]
            if option.name in given_as:
                flag = option.opts[-1]
                raise click.BadParameter(f"{where}keys {given_as[option.name]!r} and {key!r} both set {flag}")
            given_as[option.name] = key
            values[option.name] = _value(option, negated, item, where, key)
        elif normal in extra_keys:
            extras[normal] = item
        elif normal not in skip:
            known = sorted({k.replace("_", "-") for k in [*names, *extra_keys]})
            raise click.BadParameter(f"{where}unknown key {key!r}; expected one of {known}")
    return values, extras


def table_names(ctx: click.Context) -> set[str]:
    """The table names one config file may hold for this command's tool: itself, its subcommands, its siblings."""
    names = {ctx.info_name, ctx.command.name}
    if isinstance(ctx.command, click.Group):
        names.update(ctx.command.list_commands(ctx))
    if ctx.parent is not None and isinstance(ctx.parent.command, click.Group):
        names.update(ctx.parent.command.list_commands(ctx.parent))
    return {n for n in names if n}


def _apply(ctx: click.Context, path: Path, top: dict, tables: dict, skip: set, extra_keys: Collection[str]) -> None:
    command = ctx.command
    own_names = {n for n in (ctx.info_name, command.name) if n}
    is_group = isinstance(command, click.Group)
    subcommands = set(command.list_commands(ctx)) if isinstance(command, click.Group) else set()
    option_keys = set(spellings(command))
    extra_tables = {k for k in tables if _normal(k) in extra_keys}
    allowed = table_names(ctx)
    for name in tables:
        if name not in allowed and name not in extra_tables:
            raise click.BadParameter(f"{path}: unknown table [{name}]; expected one of {sorted(allowed)}")
    own_top = {k: v for k, v in top.items() if _normal(k) in option_keys or _normal(k) in extra_keys}
    own_top.update({k: v for k, v in tables.items() if k in extra_tables})
    rest_top = {k: v for k, v in top.items() if k not in own_top}
    if not is_group:
        own_top = {**own_top, **rest_top}  # a leaf reports what nobody takes
    values, extras = resolve_table(command, own_top, f"{path}: ", extra_keys, skip)
    for name in sorted((own_names & set(tables)) - subcommands):
        table_values, table_extras = resolve_table(command, tables[name], f"{path}: [{name}] ", extra_keys)
        values.update(table_values)
        extras.update(table_extras)
    ctx.default_map = {**(ctx.default_map or {}), **values}
    origins = ctx.meta.setdefault(_ORIGINS, {}).setdefault(ctx.command_path, {})
    for name in values:
        origins[name] = str(path)
    ctx.meta.setdefault(_FILES, {})[ctx.command_path] = str(path)
    if extras:
        ctx.meta.setdefault(_EXTRAS, {}).setdefault(ctx.command_path, {}).update(extras)
    if is_group:
        ctx.meta[_PENDING] = _Pending(ctx, path, rest_top, tables)


def _load(ctx: click.Context, param: click.Parameter, value):
    extra_keys = getattr(param, "extra_keys", ())
    pending: _Pending | None = ctx.meta.get(_PENDING)
    if pending is not None and pending.owner is ctx.parent:
        # A parent group's --config: this command's table, and the top-level keys the group left.
        inherited = {k: v for k, v in pending.tables.items() if k in {ctx.info_name, ctx.command.name}}
        _apply(ctx, pending.path, pending.top, inherited, set(), extra_keys)
    if value is None:
        return None
    path = Path(value)
    data = read_config(path)
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    skip = set()
    if ctx.parent is not None:
        skip = set(spellings(ctx.parent.command))
    _apply(ctx, path, top, tables, skip, extra_keys)
    return path


def leftover_keys(ctx: click.Context) -> None:
    """A group run without a subcommand: top-level keys it left for one are errors (called by common.cli)."""
    pending: _Pending | None = ctx.meta.get(_PENDING)
    if pending is not None and pending.owner is ctx and pending.top:
        known = sorted(k.replace("_", "-") for k in spellings(ctx.command))
        key = sorted(pending.top)[0]
        raise click.BadParameter(f"{pending.path}: unknown key {key!r}; expected one of {known}", ctx=ctx)


def origin(ctx: click.Context, name: str) -> str | None:
    """Where parameter `name`'s value came from: "command line", the config file's path, or None (its default)."""
    source = ctx.get_parameter_source(name)
    if source in (click.core.ParameterSource.COMMANDLINE, click.core.ParameterSource.ENVIRONMENT):
        return "command line"
    if source == click.core.ParameterSource.DEFAULT_MAP:
        return ctx.meta.get(_ORIGINS, {}).get(ctx.command_path, {}).get(name, "config")
    return None


def config_file(ctx: click.Context) -> str | None:
    """The config file whose values this command took (its own --config, or its group's), or None."""
    return ctx.meta.get(_FILES, {}).get(ctx.command_path)


def config_extras(ctx: click.Context) -> dict:
    """The config-only keys (`config_option(extra_keys=...)`) the file set for this command, underscored."""
    return dict(ctx.meta.get(_EXTRAS, {}).get(ctx.command_path, {}))


def config_option(
    help_text: str = "TOML file of option values (keys: option names; a [COMMAND] table wins); flags override it.",
    extra_keys: Collection[str] = (),
):
    """Decorator adding the shared --config option to a click command or group.

    `extra_keys`: config-only keys the command reads itself through `config_extras(ctx)` (`trainer fit`
    takes every training option this way, not only those with a flag); a table under such a name is a value.
    """
    return click.option(
        "--config",
        cls=_ConfigOption,
        extra_keys=extra_keys,
        type=click.Path(exists=True, dir_okay=False),
        callback=_load,
        is_eager=True,
        expose_value=False,
        metavar="FILE",
        help=help_text,
    )


class _ConfigOption(click.Option):
    def __init__(self, *args, extra_keys: Collection[str] = (), **kwargs):
        super().__init__(*args, **kwargs)
        self.extra_keys = frozenset(_normal(k) for k in extra_keys)
