"""OSC remote record: the command names of Live Link Face's remote, so the control surfaces and remote
apps a set already uses for it (TouchOSC, Companion, Live Link Hub, a stage's show control) drive takes.

Received (UDP, python-osc):
    /RecordStart [slate:str take:int]   start a take (without arguments: the slate and take set below)
    /RecordStop                         stop it (the take is closed on disk before the confirmation)
    /Slate slate:str                    the slate of the next take; the take number restarts at its next free one
    /Take take:int                      the next take's number
    /OSCSetSendTarget host:str port:int where replies go (default: back to the sender)
Sent back:
    /OSCSetSendTargetConfirm, /UpdateSlate slate, /UpdateTake take,
    /RecordStartConfirm timecode:str, /RecordStopConfirm timecode:str take_dir:str "" (no reference video),
    /RecordRefused code:str reason:str  (facecap's own: Live Link Face has no refusal message)

It binds to 127.0.0.1 by default: OSC has no authentication, so another machine reaches the node through
the CURVE-protected control socket (capture_node.control) instead. Every command goes to the same
capture_node.takes.DayTakes as the control socket's; this module never records by itself.
"""

import logging
import threading

from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer
from pythonosc.udp_client import SimpleUDPClient

from capture_node.takes import DayTakes, Outcome

log = logging.getLogger(__name__)

DEFAULT_OSC_HOST = "127.0.0.1"
DEFAULT_SLATE = "slate"


class OscRemote:
    """A UDP OSC server on its own thread; `.address` is the (host, port) it bound."""

    def __init__(self, takes: DayTakes, host: str = DEFAULT_OSC_HOST, port: int = 8000):
        self.takes = takes
        self.slate = DEFAULT_SLATE
        self.take: int | None = None  # None: the take manager's proposal
        self._target: tuple[str, int] | None = None
        self._clients: dict[tuple[str, int], SimpleUDPClient] = {}
        dispatcher = Dispatcher()
        for address, handler in (
            ("/RecordStart", self._record_start),
            ("/RecordStop", self._record_stop),
            ("/Slate", self._slate),
            ("/Take", self._take),
            ("/OSCSetSendTarget", self._set_target),
        ):
            dispatcher.map(address, self._guarded(handler), needs_reply_address=True)
        dispatcher.set_default_handler(self._unknown, needs_reply_address=True)
        self.server = BlockingOSCUDPServer((host, port), dispatcher)
        self.address = self.server.server_address[:2]
        self._thread = threading.Thread(target=self.server.serve_forever, name="osc-remote", daemon=True)

    def start(self) -> "OscRemote":
        self._thread.start()
        return self

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(5)

    # --- replies ------------------------------------------------------------------------------

    def _send(self, sender: tuple[str, int], address: str, *args) -> None:
        target = self._target or sender[:2]
        client = self._clients.get(target)
        if client is None:
            client = self._clients[target] = SimpleUDPClient(*target)
        client.send_message(address, list(args))

    def _refused(self, sender, outcome: Outcome) -> None:
        log.warning("OSC %s refused: %s", outcome.code, outcome.reason)
        self._send(sender, "/RecordRefused", outcome.code, outcome.reason)

    # --- commands -----------------------------------------------------------------------------

    def _guarded(self, handler):
        def run(sender, address, *args):
            try:
                handler(sender, *args)
            except (TypeError, ValueError) as error:  # wrong arguments from a surface: say so, keep serving
                log.warning("OSC %s %r: %s", address, args, error)
                self._send(sender, "/RecordRefused", "bad-request", f"{address} {list(args)}: {error}")

        return run

    def _unknown(self, sender, address, *args) -> None:
        log.info("OSC %s ignored (not a record command)", address)

    def _record_start(self, sender, slate: str | None = None, take: int | None = None) -> None:
        if slate is not None:
            self.slate = str(slate)
        if take is not None:
            self.take = int(take)
        outcome = self.takes.start(self.slate, self.take)
        if not outcome.accepted:
            self._refused(sender, outcome)
            return
        self.take = None  # the next start takes the next free number unless told otherwise
        row = outcome.row
        log.info("OSC record start %s take %d", row.slate, row.take)
        timecode = self._wait_first_timecode()
        self._send(sender, "/RecordStartConfirm", timecode)

    def _wait_first_timecode(self) -> str:
        """The take's first frame's timecode (what the confirmation carries), waiting up to a second."""
        for _ in range(100):
            row = self.takes.state().row
            if row is not None and row.tc_start:
                return row.tc_start
            threading.Event().wait(0.01)
        return ""

    def _record_stop(self, sender) -> None:
        outcome = self.takes.stop()
        if not outcome.accepted:
            self._refused(sender, outcome)
            return
        row = outcome.row
        self._send(sender, "/RecordStopConfirm", row.tc_end, row.directory, "")
        self._send(sender, "/UpdateTake", outcome.next_take)

    def _slate(self, sender, slate: str) -> None:
        self.slate = str(slate)
        self.take = None
        self._send(sender, "/UpdateSlate", self.slate)
        self._send(sender, "/UpdateTake", self.takes.next_take(self.slate))

    def _take(self, sender, take: int) -> None:
        self.take = int(take)
        self._send(sender, "/UpdateTake", self.take)

    def _set_target(self, sender, host: str, port: int) -> None:
        self._target = (str(host), int(port))
        self._send(sender, "/OSCSetSendTargetConfirm")
