"""Record control over real sockets (PROTOCOL.md section 8): every request and reply of a take's life
travels through ControlClient and ControlServer. The handler here is a small stand-in with the
refusal rules of the spec; recording itself is the capture node's (capture_node/)."""

import dataclasses

import pytest

from protocol import Header, RecordCircle, RecordReply, RecordStart, Timecode, decode, encode
from protocol.sockets import ControlClient, ControlServer, RemoteError


class TakeDesk:
    """The spec's state rules, nothing else: one take at a time, refusals describe the take concerned."""

    def __init__(self):
        self.takes: dict[tuple[str, int], RecordReply] = {}
        self.current: RecordReply | None = None
        self.server: ControlServer | None = None

    def next_take(self, slate):
        return 1 + max((t for s, t in self.takes if s == slate), default=0)

    def __call__(self, request):
        header = self.server.header()
        last = self.current or (list(self.takes.values())[-1] if self.takes else None)
        if isinstance(request, RecordStart):
            if self.current is not None:
                return dataclasses.replace(
                    self.current, header=header, accepted=False, code="already-recording", reason="stop it first"
                )
            take = request.take or self.next_take(request.slate)
            if (request.slate, take) in self.takes:
                return RecordReply(header, False, "take-exists", "never overwritten", False, request.slate, take)
            tc = Timecode(1, 0, 0, 0, 25, 1)
            directory = f"{request.slate}_{take}"
            self.current = RecordReply(
                header, True, "ok", "", True, request.slate, take, directory, tc, None, 0, False,
                request.description, take + 1,
            )  # fmt: skip
            self.takes[(request.slate, take)] = self.current
            return self.current
        if isinstance(request, RecordCircle):
            if (request.slate, request.take) not in self.takes:
                return RecordReply(header, False, "no-such-take", "never recorded", self.current is not None)
            done = self.takes[(request.slate, request.take)]
            done.circled = request.circled
            return dataclasses.replace(done, header=header)
        if request.kind == "record.stop":
            if self.current is None:
                return dataclasses.replace(last, header=header, accepted=False, code="not-recording", reason="idle")
            self.current.recording, self.current.frames = False, 250
            self.current.tc_end = Timecode(1, 0, 9, 24, 25, 1)
            stopped, self.current = self.current, None
            return dataclasses.replace(stopped, header=header)
        if request.kind == "record.state":
            if last is None:
                return RecordReply(header, True, "ok", "", False)
            return dataclasses.replace(last, header=header, accepted=True, code="ok", reason="")
        return None


@pytest.fixture
def capture():
    desk = TakeDesk()
    with ControlServer(desk, "tcp://127.0.0.1:*", node="capture", subject="anna") as server:
        desk.server = server
        server.start()
        with ControlClient(server.endpoint, timeout_ms=2000) as client:
            yield client


def test_a_take_from_start_to_circle(capture):
    idle = capture.record_state()
    assert (idle.accepted, idle.recording, idle.slate, idle.next_take) == (True, False, None, 1)
    assert idle.header.subject == "anna"
    started = capture.record_start("A012", description="wide")
    assert (started.accepted, started.take, started.directory, started.recording) == (True, 1, "A012_1", True)
    again = capture.record_start("A012", 2)
    assert (again.accepted, again.code, again.slate, again.take) == (False, "already-recording", "A012", 1)
    stopped = capture.record_stop()
    assert stopped.accepted and not stopped.recording and stopped.frames == 250
    assert str(stopped.tc_start) == "01:00:00:00" and str(stopped.tc_end) == "01:00:09:24"
    twice = capture.record_stop()  # a retried stop: refused, naming the take it already stopped
    assert (twice.accepted, twice.code, twice.slate, twice.take) == (False, "not-recording", "A012", 1)
    assert capture.record_circle("A012", 1).circled
    assert capture.record_circle("A012", 7).code == "no-such-take"
    assert capture.record_start("A012", 1).code == "take-exists"
    assert capture.record_start("A012").take == 2


def test_a_node_without_record_control_says_unknown_request():
    with ControlServer(lambda r: None, "tcp://127.0.0.1:*").start() as server:
        with ControlClient(server.endpoint, timeout_ms=2000) as client:
            with pytest.raises(RemoteError, match="unknown-request: 'record.start' is not supported"):
                client.record_start("A012")
            with pytest.raises(RemoteError, match="unknown-request"):
                client.record_state()


def test_disk_space_fields_travel_and_are_optional():
    """`disk_free` and `bytes_per_s` go out only when measured; a reply without them reads as unknown."""
    header = Header(stream=1, seq=2, t_capture_ns=3, t_wall_ns=0, timecode=None)
    base = RecordReply(header, True, "ok", "", False, next_take=4)
    plain = decode(encode(base))
    assert (plain.disk_free_bytes, plain.bytes_per_s) == (None, None)
    assert b"disk_free" not in encode(base), "absent when not measured: the 1.1 golden vectors stay as they are"
    measured = decode(encode(dataclasses.replace(base, disk_free_bytes=123 * 2**30, bytes_per_s=2.5e6)))
    assert (measured.disk_free_bytes, measured.bytes_per_s) == (123 * 2**30, 2.5e6)
    with pytest.raises(ValueError, match="body.bytes_per_s"):
        decode(encode(dataclasses.replace(base, bytes_per_s=-1.0)))
