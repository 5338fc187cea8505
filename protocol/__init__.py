"""The facecap wire protocol: message types and their msgpack codec.

This package is the contract between nodes and with engine clients; PROTOCOL.md beside it is the
source of truth and this code implements it. It must never import torch, GL or any node's code.
"""

from protocol.arrays import decode_array, encode_array
from protocol.errors import ProtocolError
from protocol.messages import (
    PROTOCOL_VERSION,
    DescribeReply,
    ErrorReply,
    Frame,
    Header,
    Heartbeat,
    Pong,
    Preview,
    Request,
    StatsReply,
    VertexFrame,
    decode,
    encode,
)
from protocol.timecode import Timecode
from protocol.topology import topology_hash

__all__ = [
    "PROTOCOL_VERSION",
    "DescribeReply",
    "ErrorReply",
    "Frame",
    "Header",
    "Heartbeat",
    "Pong",
    "Preview",
    "ProtocolError",
    "Request",
    "StatsReply",
    "Timecode",
    "VertexFrame",
    "decode",
    "decode_array",
    "encode",
    "encode_array",
    "topology_hash",
]
