"""The capture node's control socket (PROTOCOL.md section 8): req.record.* and req.ping on a REP server.

    server = start_control(takes, "tcp://127.0.0.1:5553", curve=None, subject="anna")
    ...
    server.close()

Requests arrive on the server's own thread and go to capture_node.takes.DayTakes; every one gets a
`record` reply, accepted or refused with the protocol's code, so a supervisor's tool always knows what
the node is doing. The client side is protocol.record_client.RecordClient.
Must never record or touch the disk itself; that is DayTakes' job.
"""

from capture_node.takes import DayTakes, Outcome
from protocol import RecordCircle, RecordReply, RecordStart, Request, Timecode
from protocol.sockets import CAPTURE_CONTROL_ENDPOINT, ControlServer


def _timecode(text: str, rate: tuple[int, int] | None) -> Timecode | None:
    if not text or rate is None:
        return None
    return Timecode.parse(text, *rate)


def _rate(takes: DayTakes) -> tuple[int, int] | None:
    if takes.layout is None or "timecode_rate" not in takes.layout.meta:
        return None
    num, den = takes.layout.meta["timecode_rate"].split("/")
    return int(num), int(den)


def to_reply(server: ControlServer, takes: DayTakes, outcome: Outcome) -> RecordReply:
    row, rate = outcome.row, _rate(takes)
    return RecordReply(
        server.header(),
        accepted=outcome.accepted,
        code=outcome.code,
        reason=outcome.reason,
        recording=outcome.recording,
        slate=None if row is None else row.slate,
        take=None if row is None else row.take,
        directory=None if row is None else row.directory,
        tc_start=None if row is None else _timecode(row.tc_start, rate),
        tc_end=None if row is None or row.state == "recording" else _timecode(row.tc_end, rate),
        frames=0 if row is None else row.frames,
        circled=False if row is None else row.circled,
        description=None if row is None or not row.description else row.description,
        next_take=outcome.next_take,
        disk_free_bytes=takes.disk_free_bytes(),
        bytes_per_s=takes.bytes_per_s,
    )


def record_handler(takes: DayTakes, server_ref: list):
    def handle(request):
        server = server_ref[0]
        if isinstance(request, RecordStart):
            outcome = takes.start(request.slate, request.take, request.description)
        elif isinstance(request, RecordCircle):
            outcome = takes.circle(request.slate, request.take, request.circled)
        elif isinstance(request, Request) and request.kind == "record.stop":
            outcome = takes.stop()
        elif isinstance(request, Request) and request.kind == "record.state":
            outcome = takes.state()
        else:
            return None  # ping is answered by the server; anything else: unknown-request
        return to_reply(server, takes, outcome)

    return handle


def start_control(
    takes: DayTakes, endpoint: str = CAPTURE_CONTROL_ENDPOINT, curve=None, subject: str | None = None
) -> ControlServer:
    """Bind the control socket and answer on a background thread; `.endpoint` is the bound address."""
    ref: list = []
    server = ControlServer(record_handler(takes, ref), endpoint, curve=curve, node="capture", subject=subject)
    ref.append(server)
    return server.start()


def reply_line(reply: RecordReply) -> str:
    """One line for the console: what happened and the take it concerns."""
    what = "ok" if reply.accepted else f"refused ({reply.code}): {reply.reason}"
    take = f"{reply.slate} take {reply.take} [{reply.directory}]" if reply.slate else "no take yet"
    tcs = f" {reply.tc_start or '-'} - {reply.tc_end or '-'}" if reply.slate else ""
    disk = ""
    if reply.disk_free_bytes is not None:
        disk = f"; disk {reply.disk_free_bytes / 2**30:.1f} GiB free"
        if reply.bytes_per_s:
            disk += f", {reply.disk_free_bytes / reply.bytes_per_s / 60:.0f} min of takes left"
    return (
        f"{what}; {'REC' if reply.recording else 'stopped'}; {take}{tcs}, {reply.frames} frames"
        f"{', circled' if reply.circled else ''}; next take {reply.next_take}{disk}"
    )
