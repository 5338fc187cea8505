"""The client side of record control (PROTOCOL.md section 8): start, stop, query and circle takes on a
capture node's control socket. Used by `capture-node record`, the viewer's REC panel and the launcher.

    client = RecordClient("tcp://10.0.0.10:5553", timeout_ms=30_000)
    reply = client.start("12A", description="wide")     # a RecordReply, accepted or refused
    client.stop(); client.close()

Must never retry record.start or record.stop on its own: they are not idempotent.
"""

from protocol.errors import ProtocolError
from protocol.messages import ErrorReply, Request
from protocol.record import RecordCircle, RecordReply, RecordStart
from protocol.sockets import CAPTURE_CONTROL_ENDPOINT, ControlClient, RemoteError


class RecordClient:
    """Record requests to one capture node; every call returns its RecordReply (accepted or refused)."""

    def __init__(self, endpoint: str = CAPTURE_CONTROL_ENDPOINT, timeout_ms: int = 3000, curve=None, retries: int = 0):
        # record.start/stop are not idempotent: no automatic resend by default (PROTOCOL.md section 8).
        self.client = ControlClient(endpoint, timeout_ms=timeout_ms, retries=retries, curve=curve)
        self.endpoint = endpoint

    def _ask(self, message) -> RecordReply:
        reply = self.client.request(message)
        if isinstance(reply, ErrorReply):
            raise RemoteError(reply)
        if not isinstance(reply, RecordReply):
            raise ProtocolError("topic", f"{self.endpoint}: expected a 'record' reply, got {type(reply).__name__}")
        return reply

    def start(self, slate: str, take: int | None = None, description: str | None = None) -> RecordReply:
        return self._ask(RecordStart(self.client.header(), slate, take, description))

    def stop(self) -> RecordReply:
        return self._ask(Request(self.client.header(), "record.stop"))

    def state(self) -> RecordReply:
        return self._ask(Request(self.client.header(), "record.state"))

    def circle(self, slate: str, take: int, circled: bool = True) -> RecordReply:
        return self._ask(RecordCircle(self.client.header(), slate, take, circled))

    def close(self) -> None:
        self.client.close()
