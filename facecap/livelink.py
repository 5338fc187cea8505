"""`facecap livelink`: a solver's rig/weights as Live Link Face UDP packets, for Unreal's stock Live Link Face
source (no plugin), MetaHuman, and anything else that reads the Live Link Face app's stream.

    facecap livelink --connect tcp://solver:5560 --control tcp://solver:5561 --to 192.168.1.20:11111 --subject anna

Learns the rig from the solver's describe (without the heavy parts), subscribes to rig/weights and sends one
datagram per frame (protocol.livelink; layout and sources in docs/LIVELINK.md): the targets with an ARKit
name in their curves, every other curve and the head and eye rotations 0 (listed once at start), the frame
time from the frame's timecode at its rate. A describe whose rig changes (another model) is fetched again.
Must never block on the network: UDP sends are fire-and-forget.
"""

from __future__ import annotations

import logging
import socket
import struct
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from common.atomic import atomic_write
from common.errors import FacecapError
from protocol import RigWeights
from protocol.errors import ProtocolError
from protocol.livelink import ROTATIONS, LiveLinkFacePacket, arkit_values, encode_packet, missing_curves
from protocol.rig import check_weights
from protocol.sockets import ControlClient, ControlTimeout, Subscriber

log = logging.getLogger("facecap.livelink")

DEFAULT_PORT = 11111  # Live Link Face's default target port


class LiveLinkError(FacecapError):
    """The solver has no rig, or the target address is unusable; the message says which and how to fix it."""


def parse_target(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host:
        host, port = text, str(DEFAULT_PORT)
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 0 < number < 65536:
        raise LiveLinkError(f"--to {text!r}: expected HOST:PORT with a port in 1-65535 (Live Link Face uses 11111)")
    return host, number


def device_id_for(subject: str) -> str:
    """A stable 36-character device id per subject, as the app sends its device UUID."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"facecap-livelink:{subject}")).upper()


def describe_rig(control: str, timeout_s: float, curve=None):
    deadline = time.monotonic() + timeout_s
    with ControlClient(control, timeout_ms=1000, curve=curve) as client:
        while True:
            try:
                describe = client.describe(parts=False)
                break
            except ControlTimeout:
                if time.monotonic() > deadline:
                    raise ControlTimeout(
                        f"{control}: no describe answer within {timeout_s:g} s; is the solver running?"
                    ) from None
    if describe.rig is None:
        raise LiveLinkError(
            f"{control}: the solver's model {describe.model_id} has no rig, so it publishes no rig/weights; export "
            f"the model from an actor_dir with rig/ (trainer/ACTOR_DIR.md)"
        )
    return describe


@dataclass
class SendResult:
    packets: int = 0
    bad_frames: int = 0
    missing: list[str] = field(default_factory=list)
    subject: str = ""
    device_id: str = ""


def stream_livelink(
    connect: str,
    control: str,
    to: tuple[str, int],
    subject: str,
    *,
    device_id: str | None = None,
    frames: int | None = None,
    idle_stop_s: float | None = None,
    describe_timeout_s: float = 60.0,
    curve=None,
    stop=None,
) -> SendResult:
    """Send until `frames` packets went out, no weights came for idle_stop_s after the first, or stop is set."""
    result = SendResult(subject=subject, device_id=device_id or device_id_for(subject))
    describe = describe_rig(control, describe_timeout_s, curve)
    rig = describe.rig
    result.missing = missing_curves(rig)
    log.info(
        "subject %s (device %s) to %s:%d; %d rig targets on ARKit curves; sent as 0: %s, and %s",
        subject, result.device_id, *to, len(rig.targets) - sum(t.arkit is None for t in rig.targets),
        ", ".join(result.missing) or "none", ", ".join(ROTATIONS),
    )  # fmt: skip
    try:
        address = socket.getaddrinfo(to[0], to[1], type=socket.SOCK_DGRAM)[0]
    except socket.gaierror as error:
        raise LiveLinkError(f"--to {to[0]}:{to[1]}: cannot resolve the host ({error})") from None
    last_data_s = None
    with (
        socket.socket(address[0], socket.SOCK_DGRAM) as udp,
        Subscriber(connect, topics=[RigWeights.TOPIC], latest_only=True, curve=curve) as sub,
    ):
        while (stop is None or not stop.is_set()) and (frames is None or result.packets < frames):
            message = sub.recv(200)
            now_s = time.monotonic()
            if message is None:
                if idle_stop_s is not None and last_data_s is not None and now_s - last_data_s > idle_stop_s:
                    break
                continue
            if not isinstance(message, RigWeights):
                continue
            last_data_s = now_s
            if message.rig_hash != rig.hash:  # another model: learn its rig
                rig = describe_rig(control, describe_timeout_s, curve).rig
                result.missing = missing_curves(rig)
                log.info("the solver's rig changed; sent as 0 now: %s", ", ".join(result.missing) or "none")
            try:
                weights = check_weights(message, rig)
            except ProtocolError as error:
                result.bad_frames += 1
                log.warning("dropped a rig/weights frame: %s", error)
                continue
            udp.sendto(encode_packet(packet_for(message, weights, rig, subject, result.device_id)), address[4])
            result.packets += 1
    return result


def packet_for(message: RigWeights, weights, rig, subject: str, device_id: str) -> LiveLinkFacePacket:
    tc = message.header.timecode
    if tc is not None:
        frame, rate_num, rate_den = tc.to_frame_count(), tc.rate_num, tc.rate_den
    else:  # no timecode: the frame's capture clock at a nominal 30 fps, so times still advance
        frame, rate_num, rate_den = message.header.t_capture_ns * 30 // 10**9, 30, 1
    values = tuple(arkit_values(rig, weights).tolist())
    return LiveLinkFacePacket(device_id, subject, int(frame) & 0x7FFFFFFF, rate_num, rate_den, values)


# --- a packet capture, as Wireshark and tcpdump read it -------------------------------------------

_PCAP_HEADER = struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 101)  # LINKTYPE_RAW: IPv4 packets


def _ipv4_udp(payload: bytes, source: tuple[str, int], target: tuple[str, int]) -> bytes:
    udp = struct.pack(">HHHH", source[1], target[1], 8 + len(payload), 0) + payload
    header = struct.pack(
        ">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0x4000, 64, 17, 0,
        socket.inet_aton(source[0]), socket.inet_aton(target[0]),
    )  # fmt: skip
    words = struct.unpack(">10H", header)
    checksum = sum(words)
    checksum = (checksum & 0xFFFF) + (checksum >> 16)
    checksum = ~((checksum & 0xFFFF) + (checksum >> 16)) & 0xFFFF
    return header[:10] + struct.pack(">H", checksum) + header[12:] + udp


def write_pcap(path, datagrams) -> None:
    """datagrams: (time_s, (source ip, port), (target ip, port), payload) as they arrived."""
    with atomic_write(Path(path), "wb") as fh:
        fh.write(_PCAP_HEADER)
        for time_s, source, target, payload in datagrams:
            packet = _ipv4_udp(payload, source, target)
            seconds = int(time_s)
            fh.write(struct.pack("<IIII", seconds, int((time_s - seconds) * 1e6), len(packet), len(packet)))
            fh.write(packet)


def read_pcap(path) -> list[bytes]:
    """The UDP payloads of a capture write_pcap made (raw IPv4 link type), in order."""
    data = Path(path).read_bytes()
    if data[:4] != _PCAP_HEADER[:4] or struct.unpack_from("<I", data, 20)[0] != 101:
        raise LiveLinkError(f"{path}: not a raw-IPv4 pcap capture")
    payloads, offset = [], 24
    while offset + 16 <= len(data):
        length = struct.unpack_from("<I", data, offset + 8)[0]
        packet = data[offset + 16 : offset + 16 + length]
        payloads.append(packet[28:])  # 20 bytes IPv4 + 8 bytes UDP
        offset += 16 + length
    return payloads
