"""Wire format of the policy server: msgpack messages with numpy arrays, framed per transport.

Message = one msgpack map. A numpy array is the map
    {"__ndarray__": True, "dtype": <numpy dtype.str, e.g. "<f4", "|u1">, "shape": [..], "data": <raw C-order bytes>}
(numeric dtypes only: object/void/structured arrays are refused). Numpy scalars travel as plain numbers.
Transports: websocket — one binary message per msgpack message; TCP — a 4-byte big-endian unsigned length,
then that many bytes of msgpack. Request and response layouts are in docs/RUNTIME.md.

msgpack is imported on first use, so importing this module costs nothing where no server runs.
"""

from __future__ import annotations

import socket
import struct
from typing import Any, Callable

import numpy as np

MAX_FRAME_BYTES = 256 * 1024 * 1024
_LEN = struct.Struct(">I")
_ALLOWED_KINDS = set("biuf")  # bool, signed, unsigned, float


class WireError(ValueError):
    """A message that cannot be decoded or framed; the server answers it with a BadRequest error."""


def _msgpack():
    try:
        import msgpack
    except ImportError as e:  # pragma: no cover - msgpack ships with the project's dependencies
        raise ImportError("the policy server/client needs msgpack: pip install msgpack") from e
    return msgpack


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray) or (hasattr(obj, "__array__") and hasattr(obj, "dtype") and hasattr(obj, "shape")):
        arr = np.ascontiguousarray(np.asarray(obj))
        if arr.dtype.kind not in _ALLOWED_KINDS:
            raise WireError(f"cannot send an array of dtype {arr.dtype}; only bool/int/uint/float arrays travel")
        return {"__ndarray__": True, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot msgpack-encode {type(obj).__name__}")


def _decode_hook(obj: dict) -> Any:
    if obj.get("__ndarray__") is True:
        try:
            dtype = np.dtype(obj["dtype"])
            shape = tuple(int(d) for d in obj["shape"])
            data = obj["data"]
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"malformed array encoding ({e!r}); expected keys dtype, shape, data") from None
        if dtype.kind not in _ALLOWED_KINDS:
            raise WireError(f"array dtype {dtype} is not allowed on the wire")
        if not isinstance(data, (bytes, bytearray)) or len(data) != dtype.itemsize * int(
            np.prod(shape, dtype=np.int64)
        ):
            raise WireError(
                f"array data has {len(data) if isinstance(data, (bytes, bytearray)) else '?'} bytes, "
                f"shape {shape} of {dtype} needs {dtype.itemsize * int(np.prod(shape, dtype=np.int64))}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    return obj


def pack(message: Any) -> bytes:
    return _msgpack().packb(message, default=_encode_default, use_bin_type=True)


def unpack(payload: bytes) -> Any:
    msgpack = _msgpack()
    try:
        return msgpack.unpackb(payload, object_hook=_decode_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as e:  # noqa: BLE001 — msgpack raises several unrelated types for bad bytes
        raise WireError(f"payload is not valid msgpack ({type(e).__name__}: {e})") from None


def send_frame(sock: socket.socket, payload: bytes) -> None:
    if len(payload) > MAX_FRAME_BYTES:
        raise WireError(f"frame of {len(payload)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
    sock.sendall(_LEN.pack(len(payload)) + payload)


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def recv_frame(
    sock: socket.socket, max_bytes: int = MAX_FRAME_BYTES, on_length: Callable[[int], None] | None = None
) -> bytes | None:
    """One length-prefixed frame, or None when the peer closed the connection cleanly between frames.

    A header announcing more than ``max_bytes`` raises WireError before any of the payload is read;
    ``on_length(n)``, called between the header and the payload, may raise to refuse the frame likewise (the
    server's bound on bytes in flight)."""
    header = _recv_exact(sock, _LEN.size)
    if header is None:
        return None
    (n,) = _LEN.unpack(header)
    if n > max_bytes:
        raise WireError(f"frame header announces {n} bytes, over the {max_bytes}-byte limit")
    if on_length is not None:
        on_length(n)
    payload = _recv_exact(sock, n)
    if payload is None:
        raise WireError(f"connection closed mid-frame ({n} bytes announced)")
    return payload
