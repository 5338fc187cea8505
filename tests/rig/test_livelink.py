"""Live Link Face packets: our encoder against pylivelinkface (an independent reader on PyPI) and against a
decoder written from docs/LIVELINK.md alone, then live from a solver node over real sockets and UDP."""

import socket
import struct
import threading

import numpy as np
import pytest
import zmq
from pylivelinkface import FaceBlendShape, PyLiveLinkFace

from facecap.livelink import device_id_for, read_pcap, stream_livelink, write_pcap
from formats.model_file import read_card
from protocol import RigWeights, encode
from protocol.errors import ProtocolError
from protocol.livelink import CURVES, ROTATIONS, LiveLinkFacePacket, arkit_values, decode_packet, encode_packet
from protocol.rig import ARKIT_NAMES
from solver_node.model import SolverModel
from solver_node.online import OnlineConfig, OnlineSolver
from tests.rig.conftest import INPUT_HW
from tests.solver.helpers import bound_socket, make_frame, random_images
from tests.solver.test_online import collect, ready_subscriber
from tests.waiting import wait_until


def doc_decoder(data: bytes) -> dict:
    """docs/LIVELINK.md, "Packet layout", and nothing else."""
    version = data[0]
    (id_length,) = struct.unpack(">i", data[1:5])
    device = data[5 : 5 + id_length].decode()
    at = 5 + id_length
    (name_length,) = struct.unpack(">i", data[at : at + 4])
    subject = data[at + 4 : at + 4 + name_length].decode()
    at += 4 + name_length
    frame, subframe, num, den, count = struct.unpack(">ifiiB", data[at : at + 17])
    values = struct.unpack(f">{count}f", data[at + 17 :])
    return dict(version=version, device=device, subject=subject, frame=frame, rate=(num, den), values=values)


def _packet(rng, subject="anna", frame=108000, rate=(30, 1)):
    values = tuple(np.float32(rng.uniform(0, 1, 61)).tolist())
    return LiveLinkFacePacket(device_id_for(subject), subject, frame, *rate, values)


def test_the_curve_order_is_live_link_faces():
    assert [b.name for b in FaceBlendShape][:52] == [c[0].upper() + c[1:] for c in CURVES]
    assert [b.name for b in FaceBlendShape][52:] == [r[0].upper() + r[1:] for r in ROTATIONS]
    assert CURVES == ARKIT_NAMES


@pytest.mark.parametrize("subject", ["anna", "Ünïcode subject"])
def test_pylivelinkface_and_the_doc_decoder_read_our_packets(subject):
    rng = np.random.default_rng(1)
    packet = _packet(rng, subject)
    data = encode_packet(packet)
    found, face = PyLiveLinkFace.decode(data)
    assert found and face.name == subject and face._frames == packet.frame and face.fps == 30
    assert face._denominator == 1 and face.uuid == "$" + packet.device_id  # its "$" is our length byte 36
    np.testing.assert_array_equal(np.float32(face._blend_shapes), np.float32(packet.values))
    doc = doc_decoder(data)
    assert doc == dict(version=6, device=packet.device_id, subject=subject, frame=packet.frame, rate=(30, 1),
                       values=packet.values)  # fmt: skip
    assert decode_packet(data) == packet


def test_ntsc_rates_and_bad_packets():
    packet = _packet(np.random.default_rng(2), rate=(30000, 1001))
    assert doc_decoder(encode_packet(packet))["rate"] == (30000, 1001)
    data = encode_packet(packet)
    with pytest.raises(ProtocolError, match="values"):
        decode_packet(data[:-1])
    with pytest.raises(ProtocolError, match="version"):
        decode_packet(b"\x05" + data[1:])
    with pytest.raises(ProtocolError, match="values"):
        encode_packet(LiveLinkFacePacket("x", "y", 0, 30, 1, (float("nan"),) * 61))


def test_a_capture_round_trips_the_datagrams(tmp_path):
    packets = [encode_packet(_packet(np.random.default_rng(i), frame=i)) for i in range(3)]
    path = tmp_path / "ll.pcap"
    write_pcap(path, [(1.5 + i, ("127.0.0.1", 40000), ("127.0.0.1", 11111), p) for i, p in enumerate(packets)])
    assert read_pcap(path) == packets


def test_live_rig_weights_arrive_as_packets_pylivelinkface_decodes(rig_model):
    context = zmq.Context()
    push, endpoint = bound_socket(context, zmq.PUSH)
    config = OnlineConfig(frames=endpoint, publish="tcp://127.0.0.1:*", control="tcp://127.0.0.1:*",
                          heartbeat_s=0.05, frames_pattern="pull", lossless=True, rig_filter="off")  # fmt: skip
    node = OnlineSolver(SolverModel(rig_model, provider="cpu"), config, context).start()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(0.2)
    stop, results = threading.Event(), {}
    sender = threading.Thread(
        target=lambda: results.update(sent=stream_livelink(
            node.endpoints["publish"], node.endpoints["control"], udp.getsockname(), "anna", stop=stop)),
        daemon=True,
    )  # fmt: skip
    try:
        ours = ready_subscriber(context, node, [RigWeights.TOPIC])
        sender.start()
        images = random_images(200, INPUT_HW, seed=9)
        received, seq = [], 0

        def more_packets():
            nonlocal seq
            if seq < len(images):
                push.send(encode(make_frame(seq, images[seq])))
                seq += 1
            try:
                received.append(udp.recv(2048))
            except TimeoutError:
                pass
            return len(received) >= 10

        wait_until(more_packets, 60, "10 Live Link Face packets from the live chain")
        published = {w.header.timecode.to_frame_count(): w for w in collect(ours, seq, kinds=(RigWeights,))}
    finally:
        stop.set()
        sender.join(10)
        node.stop()
        udp.close()
        context.destroy(linger=0)
    card = read_card(rig_model)
    assert results["sent"].missing == [c for c in CURVES if c not in {t.arkit for t in card.rig.targets}]
    for data in received:
        found, face = PyLiveLinkFace.decode(data)
        assert found and face.name == "anna" and face.fps == 30
        weights = published[face._frames]  # the frame time is the frame's own timecode
        np.testing.assert_array_equal(np.float32(face._blend_shapes), arkit_values(card.rig, weights.weights))
        assert any(face._blend_shapes[FaceBlendShape[t.arkit[0].upper() + t.arkit[1:]].value] != 0
                   for t in card.rig.targets if t.arkit)  # fmt: skip


def test_targets_and_a_solver_without_a_rig_are_refused_clearly(rig_actor, tmp_path):
    from facecap.livelink import LiveLinkError, parse_target
    from trainer.training.export import make_test_model

    assert parse_target("10.0.0.5") == ("10.0.0.5", 11111) and parse_target("ue:12000") == ("ue", 12000)
    with pytest.raises(LiveLinkError, match="--to 'ue:99999': expected HOST:PORT"):
        parse_target("ue:99999")
    plain = tmp_path / "plain.onnx"
    make_test_model(plain, rig_actor.template, input_hw=INPUT_HW, seed=1)  # no rig
    context = zmq.Context()
    _, endpoint = bound_socket(context, zmq.PUSH)
    config = OnlineConfig(frames=endpoint, publish="tcp://127.0.0.1:*", control="tcp://127.0.0.1:*",
                          frames_pattern="pull")  # fmt: skip
    node = OnlineSolver(SolverModel(plain, provider="cpu"), config, context).start()
    try:
        with pytest.raises(LiveLinkError, match="has no rig, so it publishes no rig/weights"):
            stream_livelink(node.endpoints["publish"], node.endpoints["control"], ("127.0.0.1", 9), "anna")
    finally:
        node.stop()
        context.destroy(linger=0)
