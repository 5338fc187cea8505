"""Live Link Face's OSC remote commands drive a take on a real capture node process (python-osc both ways)."""

import queue
import threading

from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer
from pythonosc.udp_client import SimpleUDPClient

from capture_node.takelog import read_day
from formats.take import TakeReader
from protocol.record_client import RecordClient
from tests.capture.test_day_takes import capture_node, check_take, control_endpoint
from tests.e2e.chain import wait_for_log
from tests.waiting import wait_until


class Replies:
    """The OSC messages the node sends back, in arrival order."""

    def __init__(self):
        self.got: queue.Queue = queue.Queue()
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(lambda address, *args: self.got.put((address, args)))
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def next(self, timeout_s: float = 20.0):
        return self.got.get(timeout=timeout_s)

    def close(self):
        self.server.shutdown()
        self.server.server_close()


def test_an_osc_remote_drives_a_take(tmp_path):
    day = tmp_path / "day1"
    node = capture_node(tmp_path, day, extra=["--osc-port", "0"])
    replies = Replies()
    control = None
    try:
        port = int(wait_for_log(node, r"OSC remote on 127\.0\.0\.1:(\d+)").group(1))
        control = RecordClient(control_endpoint(node), timeout_ms=20_000)
        osc = SimpleUDPClient("127.0.0.1", port)
        osc.send_message("/OSCSetSendTarget", ["127.0.0.1", replies.port])
        assert replies.next() == ("/OSCSetSendTargetConfirm", ())
        osc.send_message("/Slate", ["Scene7"])
        assert [replies.next(), replies.next()] == [("/UpdateSlate", ("Scene7",)), ("/UpdateTake", (1,))]
        wait_until(lambda: control.state().frames == 0 and node.running, 10, what="the node")

        def started():
            osc.send_message("/RecordStart", ["Scene7", 4])
            address, args = replies.next()
            assert address in ("/RecordStartConfirm", "/RecordRefused"), (address, args)
            return args if address == "/RecordStartConfirm" else None

        (tc_start,) = wait_until(started, 30, what="the OSC start to be accepted")
        osc.send_message("/RecordStart", ["Scene7", 5])
        address, (code, reason) = replies.next()
        assert (address, code) == ("/RecordRefused", "already-recording") and "Scene7_004 is recording" in reason
        wait_until(lambda: control.state().frames >= 10, 30, what="10 frames in the OSC take")
        osc.send_message("/RecordStop", [])
        address, (tc_end, take_dir, video) = replies.next()
        assert (address, take_dir, video) == ("/RecordStopConfirm", "Scene7_004", "")
        assert replies.next() == ("/UpdateTake", (5,))
        osc.send_message("/RecordStart", ["bad slate!", 1])
        address, (code, reason) = replies.next()
        assert (address, code) == ("/RecordRefused", "bad-request") and "bad slate!" in reason
        assert node.running
    finally:
        replies.close()
        if control is not None:
            control.close()
        node.stop()
    reader = TakeReader(day / "Scene7_004")
    assert reader.state == "closed" and reader.frame_count >= 10
    seqs = check_take(day / "Scene7_004", reader.frame_count)
    assert str(reader.read(0).header.timecode) == tc_start and str(reader.read(len(seqs) - 1).header.timecode) == tc_end
    (row,) = read_day(day)
    assert (row.slate, row.take, row.tc_start, row.tc_end) == ("Scene7", 4, tc_start, tc_end)
