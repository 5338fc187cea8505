"""Start and stop the chain's node processes: one child per node, logs to files, clean shutdown.

Used by `facecap run` and `facecap demo`. It never talks to a node except through its command line
(options checked against the node's own click command by the one config mechanism, `common.config`)
and its exit status; nodes talk to each other only over their sockets.
"""

import importlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import click

from common.config import resolve_table
from common.errors import PeerUnavailable
from common.logs import find_ready
from formats.toml import write_toml

# node command line -> its click command ("module:attribute"), loaded when first used: the nodes'
# command modules import their whole node, and the launcher needs only the ones a shoot starts.
NODE_COMMANDS = {
    "capture-node run": "capture_node.cli:run_command",
    "solver-node online": "solver_node.cli:online",
    "solver-node batch": "solver_node.cli:batch",
    "viewer": "viewer.cli:main",
    "facecap record": "facecap.cli:record",
    "facecap livelink": "facecap.cli:livelink",
}


def node_command(command: str) -> click.Command:
    module, attribute = NODE_COMMANDS[command].split(":")
    return getattr(importlib.import_module(module), attribute)


def _long(flags: list[str]) -> str:
    return next(f for f in flags if f.startswith("--"))


def _executable(command: str) -> list[str]:
    executable, *sub = command.split()
    return [str(Path(sys.executable).with_name(executable)), *sub]


def check_options(command: str, options: dict, where: str) -> dict:
    """A node's options (keys as in its --config) checked against its click command -> {parameter: value}.

    Raises click.BadParameter naming `where` (`shoot.toml: [capture] `) and the key for anything the node
    would refuse, so a launcher fails before it starts a single process.
    """
    values, _ = resolve_table(node_command(command), options, where)
    return values


def node_argv(command: str, options: dict) -> list[str]:
    """`solver-node online` + {"model": "m.onnx", "lossless": True} -> [..., "--model", "m.onnx", "--lossless"].

    Keys are read as the node's --config reads them (dashes or underscores; `no_progress = True` or
    `progress = False` alike); False gives the flag's negative form; a key the node lacks is an error.
    """
    click_command = node_command(command)
    by_name = {p.name: p for p in click_command.params if isinstance(p, click.Option)}
    argv = _executable(command)
    for name, value in check_options(command, options, f"{command}: ").items():
        option = by_name[name]
        if value is None:
            continue
        if option.is_flag:
            if value is True or (value is not False and value == option.flag_value):
                argv.append(_long(option.opts))
            elif option.secondary_opts:
                argv.append(_long(option.secondary_opts))
            elif option.get_default(click.Context(click_command)) not in (False, None):
                raise click.BadParameter(f"{command}: {_long(option.opts)} has no negative form to turn it off")
        elif option.multiple:
            for item in value:
                argv += [_long(option.opts), str(item)]
        elif option.nargs > 1:
            argv += [_long(option.opts), *(str(v) for v in value)]
        else:
            argv += [_long(option.opts), str(value)]
    return argv


def config_argv(command: str, table: dict, config_path: Path, where: str) -> list[str]:
    """Check a role's table against its node, write it as that node's --config file, and return the argv.

    The node then reads its own options through the same mechanism a person's --config goes through.
    """
    check_options(command, table, where)
    write_toml(config_path, table, f"{where.rstrip(': ')}, handed to `{command}` by facecap run")
    return [*_executable(command), "--config", str(config_path)]


class NodeNotReady(PeerUnavailable):
    """A node the launcher waits for exited or stayed silent before announcing that it serves."""


@dataclass
class Node:
    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen | None = None
    started_s: float = field(default=0.0)

    def start(self) -> "Node":
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        log.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(self.argv)}\n".encode())
        log.flush()
        # Own process group: Ctrl-C in the launcher's terminal reaches the launcher only, which then
        # stops nodes in order (capture first, so the take closes cleanly, then solver, then clients).
        self.process = subprocess.Popen(
            self.argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        log.close()
        self.started_s = time.monotonic()
        return self

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.process is None:
            return None
        if self.running:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def wait_ready(self, timeout_s: float = 120.0, poll_s: float = 0.05) -> dict[str, str]:
        """Wait for the node's `ready` line (common.logs.announce_ready) and return its fields (the bound
        endpoints). Raises NodeNotReady, with the log's tail, if the node exits first or timeout_s passes."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                ready = find_ready(self.log_path.read_text(errors="replace"))
            except OSError:
                ready = None
            if ready is not None:
                return ready
            if not self.running:
                code = None if self.process is None else self.process.returncode
                raise NodeNotReady(f"{self.name} exited ({code}) before it was ready; {self._log_pointer()}")
            if time.monotonic() > deadline:
                raise NodeNotReady(f"{self.name} not ready after {timeout_s:g} s; {self._log_pointer()}")
            time.sleep(poll_s)

    def _log_pointer(self) -> str:
        return f"log {self.log_path}:\n{self.log_tail()}"

    def wait(self, timeout_s: float | None = None) -> int:
        return self.process.wait(timeout_s)

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def stop_all(nodes: list[Node]) -> dict[str, int | None]:
    return {node.name: node.stop() for node in nodes}
