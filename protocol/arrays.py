"""Arrays on the wire: {"dtype", "shape", "data"} with little-endian raw bytes in msgpack bin.

Decoding validates everything before it allocates: dtype from a closed list, at most 4 dims,
the byte count equal to prod(shape) * itemsize, and a hard cap on the total size.
"""

import math

import numpy as np

from protocol.errors import ProtocolError

# Wire dtype name -> numpy little-endian dtype. Closed list: a reader rejects anything else.
WIRE_DTYPES: dict[str, np.dtype] = {
    "u8": np.dtype("u1"),
    "u16": np.dtype("<u2"),
    "u32": np.dtype("<u4"),
    "i32": np.dtype("<i4"),
    "f16": np.dtype("<f2"),
    "f32": np.dtype("<f4"),
}
_NAME_OF = {dt: name for name, dt in WIRE_DTYPES.items()}
MAX_DIMS = 4
MAX_ARRAY_BYTES = 64 * 1024 * 1024


def wire_dtype_name(dtype) -> str:
    dt = np.dtype(dtype)
    if dt in _NAME_OF and dt.byteorder in "=<|":  # the usual case, without newbyteorder's cost (~5 us)
        return _NAME_OF[dt]
    dt = dt.newbyteorder("<") if dt.itemsize > 1 else dt
    try:
        return _NAME_OF[dt]
    except KeyError:
        raise ProtocolError("dtype", f"{np.dtype(dtype)} cannot travel; allowed: {sorted(WIRE_DTYPES)}") from None


def encode_array(array: np.ndarray) -> dict:
    array = np.asarray(array)
    name = wire_dtype_name(array.dtype)
    little = np.ascontiguousarray(array, dtype=WIRE_DTYPES[name])
    return {"dtype": name, "shape": list(little.shape), "data": little.tobytes()}


def decode_array(obj, field: str, *, dtypes=None, ndim=None, shape=None) -> np.ndarray:
    """Rebuild an array from its wire map, read-only and without copying the payload.

    `dtypes`, `ndim` and `shape` (None entries are wildcards) constrain what the field may hold.
    """
    if not isinstance(obj, dict):
        raise ProtocolError(field, f"expected an array map {{dtype, shape, data}}, got {type(obj).__name__}")
    for key in ("dtype", "shape", "data"):
        if key not in obj:
            raise ProtocolError(f"{field}.{key}", "missing")
    name = obj["dtype"]
    if not isinstance(name, str) or name not in WIRE_DTYPES:
        raise ProtocolError(f"{field}.dtype", f"expected one of {sorted(WIRE_DTYPES)}, got {name!r}")
    if dtypes is not None and name not in dtypes:
        raise ProtocolError(f"{field}.dtype", f"expected one of {sorted(dtypes)}, got {name!r}")
    dims = obj["shape"]
    if not isinstance(dims, list | tuple) or not all(isinstance(d, int) and not isinstance(d, bool) for d in dims):
        raise ProtocolError(f"{field}.shape", f"expected a list of integers, got {dims!r}")
    if len(dims) > MAX_DIMS or any(d < 0 for d in dims):
        raise ProtocolError(f"{field}.shape", f"expected at most {MAX_DIMS} non-negative dims, got {list(dims)}")
    # Each dim on its own is capped too: with a zero elsewhere the product stays small, yet numpy
    # refuses (ValueError) or overflows on a dim beyond its index range.
    if any(d > MAX_ARRAY_BYTES for d in dims):
        raise ProtocolError(f"{field}.shape", f"dims must be at most {MAX_ARRAY_BYTES}, got {list(dims)}")
    if ndim is None and shape is not None:
        ndim = len(shape)
    if ndim is not None and len(dims) != ndim:
        raise ProtocolError(f"{field}.shape", f"expected {ndim} dims, got {list(dims)}")
    if shape is not None:
        for axis, (want, got) in enumerate(zip(shape, dims, strict=True)):
            if want is not None and want != got:
                raise ProtocolError(f"{field}.shape", f"axis {axis} must be {want}, got {list(dims)}")
    data = obj["data"]
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"{field}.data", f"expected msgpack bin, got {type(data).__name__}")
    dtype = WIRE_DTYPES[name]
    expected = math.prod(dims) * dtype.itemsize
    if expected > MAX_ARRAY_BYTES:
        raise ProtocolError(
            f"{field}.shape", f"{list(dims)} x {name} is {expected} bytes, over the {MAX_ARRAY_BYTES} limit"
        )
    if len(data) != expected:
        raise ProtocolError(f"{field}.data", f"expected {expected} bytes for {list(dims)} x {name}, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(dims)
