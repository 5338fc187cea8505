"""The golden vectors new in protocol 1.1: subjects, rig weights, describe in parts, record control, and one
vector per reader rule that 1.0 left unsettled (PROTOCOL.md sections 3, 4, 8 and 11).

Valid ones go through the encoder; invalid ones (and valid bytes the encoder never writes) are built by
hand. `pca_pair()` is a describe and a verts/pca frame with the same K, with the vertices every reader
must decode from them.
"""

import dataclasses

import msgpack
import numpy as np

from protocol.messages import DescribeReply, Frame, Heartbeat, Request
from protocol.parts import MAX_CHUNK_BYTES, DescribePart, DescribePartRequest
from protocol.record import RecordCircle, RecordReply, RecordStart
from protocol.rig import ARKIT_NAMES, Rig, RigTarget, RigWeights
from protocol.timecode import Timecode
from protocol.vectors.common import (
    CAPTURE_STREAM,
    MODEL_ID,
    SMALL_TOPO,
    SMALL_TRIANGLES,
    SMALL_V,
    SOLVER_STREAM,
    SUBJECT,
    T_CAPTURE_NS,
    V11,
    header,
    message_bytes,
    pack,
    pack_pairs,
    vertex_frame,
    verts,
    wire,
    with_fields,
)

SUPERVISOR_STREAM = 0x00C0FFEE00C0FFEE
PCA_COEFFS = np.array([0.5, -1.25, 3.0], dtype="<f4")
TC30 = Timecode(1, 2, 3, 4, 30, 1)
TC2997DF = Timecode.from_frame_count(1800, 30000, 1001, drop_frame=True)  # 00:01:00;02


def small_rig() -> Rig:
    """Six targets: ARKit-named ones in pairs and regions, and one custom two-sided control."""
    return Rig(
        (
            RigTarget("jawOpen", (0.0, 1.0), "jawOpen", "jaw"),
            RigTarget("mouthSmileLeft", (0.0, 1.0), "mouthSmileLeft", "mouth", "mouthSmileRight"),
            RigTarget("mouthSmileRight", (0.0, 1.0), "mouthSmileRight", "mouth", "mouthSmileLeft"),
            RigTarget("browInnerUp", (0.0, 1.0), "browInnerUp", "brows"),
            RigTarget("cheekPuff", (0.0, 1.0), "cheekPuff"),
            RigTarget("lipCornerTwist", (-1.0, 1.0)),
        )
    )


def arkit_rig(count: int = 50) -> Rig:
    """The first `count` ARKit curves as a rig, paired Left/Right where both are in it."""
    names = ARKIT_NAMES[:count]
    region = {"eye": "eyes", "bro": "brows", "jaw": "jaw", "mou": "mouth"}

    def pair(name):
        other = name.replace("Left", "Right") if name.endswith("Left") else name.replace("Right", "Left")
        return other if other != name and other in names else None

    return Rig(tuple(RigTarget(n, (0.0, 1.0), n, region.get(n[:3], "rest"), pair(n)) for n in names))


def solver_header(seq, timecode=None, subject=SUBJECT, **kw):
    return header(seq, SOLVER_STREAM, timecode, version=V11, subject=subject, **kw)


def describe_v11() -> DescribeReply:
    rng = np.random.default_rng(3)
    return DescribeReply(
        solver_header(0),
        MODEL_ID,
        SMALL_TOPO,
        "cm",
        SMALL_TRIANGLES,
        verts(4),
        rng.standard_normal((3, 3 * SMALL_V)).astype("<f4"),
        rng.standard_normal(3 * SMALL_V).astype("<f4"),
        np.array([1, 1, 0, 1], dtype="u1"),
        (100, 150, 800, 600),
        (1200, 1600),
        (240, 320),
        {"mouth": np.array([0, 1], dtype="<u4"), "eyes": np.array([3], dtype="<u4")},
        ["verts/f32", "verts/pca", "rig/weights"],
        {"facecap.actor": "actorA", "facecap.val_rmse_mm": "0.91"},
        small_rig(),
    )


def rig_weights(weights, rig: Rig, seq=7, timecode=TC2997DF, confidence=0.75) -> RigWeights:
    return RigWeights(
        solver_header(seq, timecode),
        np.asarray(weights, dtype="<f4"),
        solve_ns=1_310_000,
        t_publish_ns=T_CAPTURE_NS + 4_000_000,
        model_id=MODEL_ID,
        rig_hash=rig.hash,
        source_stream=CAPTURE_STREAM,
        source_seq=seq + 100,
        confidence=confidence,
    )


def supervisor_header(seq):
    return header(seq, SUPERVISOR_STREAM, t_wall_ns=0, version=V11)


def capture_header(seq):
    return header(seq, CAPTURE_STREAM, version=V11, subject=SUBJECT)


def valid_vectors() -> list[tuple[str, str, object]]:
    """(name, description, message) for every 1.1 message the decoder must accept."""
    rng = np.random.default_rng(21)
    gray = rng.integers(0, 256, (6, 8), dtype=np.uint8)
    describe = describe_v11()
    small = small_rig()
    tc_stop = Timecode.from_frame_count(TC2997DF.to_frame_count() + 1233, 30000, 1001, True)
    started = RecordReply(
        capture_header(1), True, "ok", "", True, "A012", 3, "A012_3", TC2997DF, None, 0, False, "wide, two actors", 4
    )
    return [
        ("describe_v11", "1.1 describe: subject, the rig, and parts listing every heavy array", describe),
        (
            "describe_lite",
            "describe with triangles, rest, basis and mean omitted (the reply to req_describe_omit)",
            describe.without(["triangles", "rest", "basis", "mean"]),
        ),
        (
            "verts_pca_k3",
            "verts/pca with the K = 3 of describe_v11: the manifest's `decodes` gives its vertices",
            vertex_frame("pca", PCA_COEFFS, seq=21, version=V11, subject=SUBJECT),
        ),
        (
            "rig_weights",
            "rig/weights of describe_v11's six-target rig, 29.97 drop-frame timecode",
            rig_weights([0.25, 0.5, 0.4375, 0.0, 1.0, -0.75], small),
        ),
        (
            "rig_weights_50",
            "rig/weights of 50 ARKit targets with subject and timecode: the size of a typical frame",
            rig_weights(np.linspace(0.0, 1.0, 50), arkit_rig(50), seq=123_456, timecode=TC30, confidence=0.5),
        ),
        (
            "verts_f32_subject",
            "vertex frame from subject anna: header of 7 entries, subj first (the subject prefix)",
            vertex_frame("f32", verts(30), seq=22, version=V11, subject=SUBJECT),
        ),
        (
            "frame_subject",
            "capture frame from subject anna",
            Frame(capture_header(60), gray, (100, 150, 800, 600), (1200, 1600), take="A012_3"),
        ),
        (
            "heartbeat_subject",
            "solver heartbeat from subject anna",
            Heartbeat(solver_header(22), "solver", "waiting-for-frames"),
        ),
        (
            "req_describe_omit",
            "describe request leaving out every heavy part",
            Request(supervisor_header(1), "describe", ("triangles", "rest", "basis", "mean")),
        ),
        (
            "req_describe_part",
            "request for the first 1 MiB of the basis",
            DescribePartRequest(supervisor_header(2), "basis", 0, MAX_CHUNK_BYTES),
        ),
        (
            "describe_part",
            "reply: bytes 48..95 of describe_v11's 144-byte basis (its second row)",
            DescribePart(solver_header(2), MODEL_ID, SMALL_TOPO, "basis", 48, 144, describe.part_bytes("basis")[48:96]),
        ),
        (
            "req_record_start",
            "start slate A012 take 3 with a description",
            RecordStart(supervisor_header(3), "A012", 3, "wide, two actors"),
        ),
        (
            "req_record_start_auto",
            "start slate A012 with the node's proposed take number, no description",
            RecordStart(supervisor_header(4), "A012"),
        ),
        ("req_record_stop", "stop the take that is recording", Request(supervisor_header(5), "record.stop")),
        ("req_record_state", "ask the recording state", Request(supervisor_header(6), "record.state")),
        ("req_record_circle", "circle slate A012 take 3", RecordCircle(supervisor_header(7), "A012", 3)),
        ("record_started", "start accepted: recording A012_3 from 00:01:00;02", started),
        (
            "record_refused",
            "start refused: a take is recording (the reply describes it)",
            dataclasses.replace(
                started,
                header=capture_header(2),
                accepted=False,
                code="already-recording",
                reason="take A012_3 is recording; stop it first",
                frames=240,
            ),
        ),
        (
            "record_stopped",
            "stop accepted: A012_3 closed with 1234 frames",
            dataclasses.replace(started, header=capture_header(3), recording=False, tc_end=tc_stop, frames=1234),
        ),
        (
            "record_circled",
            "circle accepted",
            dataclasses.replace(
                started, header=capture_header(4), recording=False, tc_end=tc_stop, frames=1234, circled=True
            ),
        ),
        (
            "record_state_idle",
            "state of a node that recorded nothing yet",
            RecordReply(capture_header(5), True, "ok", "", False, next_take=1),
        ),
        (
            "tc_rate_half_to_even",
            "timecode at 51/2 = 25.5 fps: nominal rate 26 (an exact half goes to even), so frame 25 exists",
            Frame(header(61, timecode=Timecode(0, 0, 1, 25, 51, 2), version=V11), gray, (0, 0, 8, 6), (8, 6)),
        ),
        (
            "tc_df_unreduced_rate",
            "29.97 drop-frame given as the unreduced pair [60000, 2002]: rates compare by value, kept as sent",
            Frame(
                header(62, timecode=Timecode(0, 1, 0, 2, 60000, 2002, True), version=V11), gray, (0, 0, 8, 6), (8, 6)
            ),
        ),
    ]


def _nested(levels: int):
    value: object = 0
    for _ in range(levels):
        value = [value]
    return value


def hand_built_valid_vectors() -> list[tuple[str, str, bytes, object]]:
    """(name, description, bytes, the message it must decode to) for accepted bytes the encoder never writes."""
    f32 = vertex_frame("f32", verts(31), seq=23, version=V11, subject=SUBJECT)
    hdr = wire(f32)["hdr"]
    reversed_hdr = dict(reversed(list(hdr.items())))
    body = wire(f32)["body"]
    conf32 = msgpack.packb(0.75, use_single_float=True)
    body_pairs = list(body.items())  # conf is the last entry
    body_with_f32_conf = (
        bytes([0x80 | len(body_pairs)])
        + b"".join(pack(k) + pack(v) for k, v in body_pairs[:-1])
        + pack("conf")
        + conf32
    )
    return [
        (
            "nesting_32",
            "an unknown header entry nesting lists so the message is exactly 32 containers deep: readers accept it",
            with_fields(f32, hdr={"future": _nested(30)}),
            f32,
        ),
        (
            "header_any_order",
            "header entries in reverse order, subj last: readers look keys up by name",
            message_bytes("verts/f32", pack(reversed_hdr), pack(body)),
            f32,
        ),
        (
            "conf_float32",
            "confidence written as a msgpack float32 (readers accept float32 and float64)",
            message_bytes("verts/f32", pack(hdr), body_with_f32_conf),
            f32,
        ),
    ]


def _tc(**entries):
    tc = {"h": 0, "m": 0, "s": 1, "f": 0, "rate": [30, 1], "df": False}
    tc.update(entries)
    return {key: value for key, value in tc.items() if value is not _DROP}


_DROP = object()


def _array(dtype, shape, data):
    return {"dtype": dtype, "shape": list(shape), "data": data}


def _replace_target(describe, index, **entries):
    rig = wire(describe)["body"]["rig"]
    rig["targets"][index].update(entries)
    return with_fields(describe, body={"rig": rig})


def invalid_vectors() -> list[tuple[str, str, bytes, str]]:
    """(name, description, bytes, error_field) for every 1.1 message the decoder must reject."""
    frame = Frame(header(70, version=V11), np.zeros((6, 8), np.uint8), (0, 0, 8, 6), (8, 6))
    f32 = vertex_frame("f32", verts(32), seq=24, version=V11, subject=SUBJECT)
    f32_hdr = wire(f32)["hdr"]
    f32_body = wire(f32)["body"]
    describe = describe_v11()
    lite = describe.without(["basis"])
    small = small_rig()
    weights = rig_weights([0.25, 0.5, 0.4375, 0.0, 1.0, -0.75], small)
    part = DescribePart(solver_header(3), MODEL_ID, SMALL_TOPO, "basis", 128, 144, bytes(16))
    part_request = DescribePartRequest(supervisor_header(8), "basis", 0, 4096)
    start = RecordStart(supervisor_header(9), "A012", 3)
    circle = RecordCircle(supervisor_header(10), "A012", 3)
    reply = RecordReply(
        capture_header(6), True, "ok", "", True, "A012", 3, "A012_3", TC2997DF, None, 10, False, None, 4
    )
    rig_wire = wire(describe)["body"]["rig"]
    hdr_pairs = list(f32_hdr.items())
    body_pairs = list(f32_body.items())

    def raw_header(pairs, count):
        return bytes([0x80 | count]) + b"".join(pack(k) + pack(v) for k, v in pairs)

    return [
        # --- timecode rules (section 4)
        (
            "tc_rate_half_frame_24",
            "frame 24 at 49/2 = 24.5 fps: the nominal rate is 24 (half to even), frames are 0..23",
            with_fields(frame, hdr={"tc": _tc(rate=[49, 2], f=24)}),
            "hdr.tc.f",
        ),
        *[
            (
                f"tc_missing_{key}",
                f"timecode without {key}: all six keys are required",
                with_fields(frame, hdr={"tc": _tc(**{key: _DROP})}),
                f"hdr.tc.{key}",
            )
            for key in ("h", "m", "s", "f", "df")
        ],
        (
            "tc_frames_float",
            "frame number 2.0 (a float where an int is due)",
            with_fields(frame, hdr={"tc": _tc(f=2.0)}),
            "hdr.tc.f",
        ),
        ("tc_rate_float", "rate [30.0, 1]", with_fields(frame, hdr={"tc": _tc(rate=[30.0, 1])}), "hdr.tc.rate"),
        (
            "tc_df_unreduced_30",
            "drop-frame at [60, 2]: unreduced 30 fps is still 30, where drop-frame does not exist",
            with_fields(frame, hdr={"tc": _tc(rate=[60, 2], df=True)}),
            "hdr.tc.df",
        ),
        # --- integers (section 3)
        ("seq_float", "seq 24.0 as a float64", with_fields(f32, hdr={"seq": 24.0}), "hdr.seq"),
        (
            "stream_float",
            "stream id sent as a float64 (what a JavaScript writer does with a Number past 2**53)",
            with_fields(f32, hdr={"stream": float(SOLVER_STREAM)}),
            "hdr.stream",
        ),
        (
            "t_cap_ns_float",
            "capture time as a float64",
            with_fields(f32, hdr={"t_cap_ns": float(T_CAPTURE_NS)}),
            "hdr.t_cap_ns",
        ),
        # --- msgpack-level rules (section 3)
        (
            "duplicate_key_hdr",
            "seq twice in the header (7, then 8): a repeated key is malformed, not last-wins",
            message_bytes("verts/f32", pack_pairs(hdr_pairs + [("seq", 8)]), pack(f32_body)),
            "message",
        ),
        (
            "duplicate_key_same_value",
            "model twice in the body with the same value: still malformed",
            message_bytes("verts/f32", pack(f32_hdr), pack_pairs(body_pairs + [("model", MODEL_ID)])),
            "message",
        ),
        (
            "bin_key",
            "a body key written as msgpack bin instead of str",
            message_bytes("verts/f32", pack(f32_hdr), pack_pairs(body_pairs + [(b"extra", 1)])),
            "message",
        ),
        (
            "map_length_short",
            "header map declares 8 entries but holds 7 (it swallows the body key)",
            message_bytes("verts/f32", raw_header(hdr_pairs, 8), pack(f32_body)),
            "message",
        ),
        (
            "map_length_long",
            "header map declares 6 entries but holds 7 (the seventh becomes a top-level key)",
            message_bytes("verts/f32", raw_header(hdr_pairs, 6), pack(f32_body)),
            "message",
        ),
        (
            "utf8_invalid",
            "model id containing the byte 0xff",
            message_bytes("verts/f32", pack(f32_hdr), pack(f32_body)).replace(
                pack(MODEL_ID), b"\xb6actorA-20261201-a1b2\xff3"
            ),
            "message",
        ),
        (
            "utf8_surrogate",
            "model id containing an encoded UTF-16 surrogate (ed a0 80)",
            message_bytes("verts/f32", pack(f32_hdr), pack(f32_body)).replace(
                pack(MODEL_ID), b"\xb6actorA-20261201-a1\xed\xa0\x80"
            ),
            "message",
        ),
        (
            "utf8_overlong",
            "model id containing an overlong encoding of '/' (c0 af)",
            message_bytes("verts/f32", pack(f32_hdr), pack(f32_body)).replace(
                pack(MODEL_ID), b"\xb6actorA-20261201-a1b\xc0\xaf"
            ),
            "message",
        ),
        (
            "nesting_33",
            "33 containers deep (readers SHOULD refuse past 32; the reference readers do)",
            with_fields(f32, hdr={"future": _nested(31)}),
            "message",
        ),
        # --- topology hash (section 8)
        ("topo_uppercase", "topo in uppercase hex", with_fields(f32, body={"topo": SMALL_TOPO.upper()}), "body.topo"),
        ("topo_short", "topo of 15 hex digits", with_fields(f32, body={"topo": SMALL_TOPO[:15]}), "body.topo"),
        (
            "describe_topo_mismatch",
            "describe whose topo is well formed but not the hash of its triangles",
            with_fields(describe, body={"topo": "0123456789abcdef"}),
            "body.topo",
        ),
        # --- subject (section 4)
        ("subject_empty", "subj is the empty string", with_fields(f32, hdr={"subj": ""}), "hdr.subj"),
        ("subject_slash", "subj 'anna/ben' (not a name token)", with_fields(f32, hdr={"subj": "anna/ben"}), "hdr.subj"),
        ("subject_not_string", "subj is an integer", with_fields(f32, hdr={"subj": 7}), "hdr.subj"),
        ("subject_too_long", "subj of 65 characters", with_fields(f32, hdr={"subj": "a" * 65}), "hdr.subj"),
        # --- rig/weights (section 5)
        (
            "rig_weights_nan",
            "a NaN weight",
            with_fields(weights, body={"data": _array("f32", [6], np.array([0, np.nan, 0, 0, 0, 0], "<f4").tobytes())}),
            "body.data",
        ),
        (
            "rig_weights_inf",
            "an infinite weight",
            with_fields(weights, body={"data": _array("f32", [6], np.array([0, 0, 0, 0, np.inf, 0], "<f4").tobytes())}),
            "body.data",
        ),
        (
            "rig_weights_2d",
            "weights of shape [2, 3]",
            with_fields(weights, body={"data": _array("f32", [2, 3], bytes(24))}),
            "body.data.shape",
        ),
        (
            "rig_weights_f16",
            "weights in f16",
            with_fields(weights, body={"data": _array("f16", [6], bytes(12))}),
            "body.data.dtype",
        ),
        ("rig_weights_bad_hash", "rig hash 'jaw'", with_fields(weights, body={"rig": "jaw"}), "body.rig"),
        (
            "rig_weights_missing_model",
            "weights without model id",
            with_fields(weights, drop_body=["model"]),
            "body.model",
        ),
        # --- the rig in describe (section 5)
        (
            "rig_duplicate_name",
            "two targets named jawOpen",
            _replace_target(describe, 4, name="jawOpen", arkit=None),
            "body.rig.targets.name",
        ),
        (
            "rig_empty_name",
            "a target with an empty name",
            _replace_target(describe, 5, name=""),
            "body.rig.targets.name",
        ),
        (
            "rig_range_reversed",
            "range [1, 0]",
            _replace_target(describe, 0, range=[1.0, 0.0]),
            "body.rig.targets.range",
        ),
        (
            "rig_range_nan",
            "range [0, NaN]",
            _replace_target(describe, 0, range=[0.0, float("nan")]),
            "body.rig.targets.range",
        ),
        ("rig_range_one_value", "range [1]", _replace_target(describe, 0, range=[1.0]), "body.rig.targets.range"),
        (
            "rig_unknown_arkit",
            "ARKit name 'JawOpen' (names are case-sensitive camelCase)",
            _replace_target(describe, 0, arkit="JawOpen"),
            "body.rig.targets.arkit",
        ),
        (
            "rig_duplicate_arkit",
            "two targets mapped to ARKit cheekPuff",
            _replace_target(describe, 3, arkit="cheekPuff"),
            "body.rig.targets.arkit",
        ),
        (
            "rig_pair_unknown",
            "pair names no target",
            _replace_target(describe, 0, pair="jawClose"),
            "body.rig.targets.pair",
        ),
        (
            "rig_pair_one_way",
            "cheekPuff pairs with jawOpen, which does not pair back",
            _replace_target(describe, 4, pair="jawOpen"),
            "body.rig.targets.pair",
        ),
        (
            "rig_hash_mismatch",
            "rig hash of well-formed hex that is not the hash of the names",
            with_fields(describe, body={"rig": {**rig_wire, "hash": "0123456789abcdef"}}),
            "body.rig.hash",
        ),
        (
            "rig_no_targets",
            "a rig of zero targets",
            with_fields(describe, body={"rig": {**rig_wire, "targets": []}}),
            "body.rig.targets",
        ),
        (
            "rig_target_not_map",
            "a target given as a string",
            with_fields(describe, body={"rig": {**rig_wire, "targets": ["jawOpen"]}}),
            "body.rig.targets",
        ),
        # --- describe in parts (section 8)
        (
            "describe_omitted_not_listed",
            "describe without basis and without a parts entry for it",
            with_fields(lite, body={"parts": {k: v for k, v in wire(lite)["body"]["parts"].items() if k != "basis"}}),
            "body.basis",
        ),
        (
            "describe_parts_disagree",
            "basis present as [3, 12] while parts lists [4, 12]",
            with_fields(
                describe,
                body={"parts": {**wire(describe)["body"]["parts"], "basis": {"dtype": "f32", "shape": [4, 12]}}},
            ),
            "body.parts.basis",
        ),
        (
            "describe_parts_wrong_dtype",
            "parts lists rest as f16",
            with_fields(
                lite, body={"parts": {**wire(lite)["body"]["parts"], "rest": {"dtype": "f16", "shape": [4, 3]}}}
            ),
            "body.parts.rest.dtype",
        ),
        (
            "describe_parts_width",
            "omitted basis listed as [3, 11] for 4 vertices (needs 12 columns)",
            with_fields(
                lite, body={"parts": {**wire(lite)["body"]["parts"], "basis": {"dtype": "f32", "shape": [3, 11]}}}
            ),
            "body.parts.basis.shape",
        ),
        (
            "req_describe_omit_not_strings",
            "omit lists integers",
            with_fields(Request(supervisor_header(11), "describe"), body={"omit": [1, 2]}),
            "body.omit",
        ),
        (
            "req_describe_omit_not_list",
            "omit is a string",
            with_fields(Request(supervisor_header(12), "describe"), body={"omit": "basis"}),
            "body.omit",
        ),
        ("describe_part_count_zero", "count 0", with_fields(part_request, body={"count": 0}), "body.count"),
        (
            "describe_part_count_over",
            "count 1 MiB + 1 (servers serve at most 1 MiB a chunk)",
            with_fields(part_request, body={"count": MAX_CHUNK_BYTES + 1}),
            "body.count",
        ),
        (
            "describe_part_missing_name",
            "part request without name",
            with_fields(part_request, drop_body=["name"]),
            "body.name",
        ),
        (
            "describe_part_past_end",
            "32 bytes at offset 128 of a 144-byte part",
            with_fields(part, body={"data": bytes(32)}),
            "body.data",
        ),
        (
            "describe_part_offset_past_total",
            "offset 145 of a 144-byte part",
            with_fields(part, body={"offset": 145, "data": b""}),
            "body.offset",
        ),
        # --- record control (section 8)
        ("record_start_bad_slate", "slate '../x'", with_fields(start, body={"slate": "../x"}), "body.slate"),
        ("record_start_missing_slate", "start without slate", with_fields(start, drop_body=["slate"]), "body.slate"),
        ("record_start_take_zero", "take 0 (takes count from 1)", with_fields(start, body={"take": 0}), "body.take"),
        (
            "record_start_description_too_long",
            "a description of 4097 bytes",
            with_fields(start, body={"description": "x" * 4097}),
            "body.description",
        ),
        ("record_circle_missing_take", "circle without take", with_fields(circle, drop_body=["take"]), "body.take"),
        ("record_circle_not_bool", "circled is 1", with_fields(circle, body={"circled": 1}), "body.circled"),
        (
            "record_reply_code_mismatch",
            "accepted with code already-recording",
            with_fields(reply, body={"code": "already-recording"}),
            "body.code",
        ),
        (
            "record_reply_missing_recording",
            "reply without recording",
            with_fields(reply, drop_body=["recording"]),
            "body.recording",
        ),
        (
            "record_reply_bad_tc",
            "tc_start frame 30 at 30 fps",
            with_fields(reply, body={"tc_start": _tc(f=30)}),
            "body.tc_start.f",
        ),
    ]


def pca_pair() -> tuple[str, str, np.ndarray]:
    """(describe vector, frame vector, vertices): mean + coeffs . basis accumulated in double, rounded once."""
    describe = describe_v11()
    assert describe.mean is not None and describe.basis is not None  # describe_v11 carries every part
    exact = describe.mean.astype(np.float64)
    for c, row in zip(PCA_COEFFS.astype(np.float64), describe.basis.astype(np.float64), strict=True):
        exact = exact + c * row  # k in order, each product exact in double, rounded to float once at the end
    return "describe_v11", "verts_pca_k3", exact.astype("<f4").reshape(SMALL_V, 3)
