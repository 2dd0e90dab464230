"""Wire format of the AFMTune bridge protocol (see docs/bridge-protocol.md).

Every message is one frame::

    magic   4 bytes  b"AFMB"
    version 1 byte   PROTOCOL_VERSION
    hlen    4 bytes  uint32 little-endian, length of the JSON header
    plen    4 bytes  uint32 little-endian, length of the binary payload
    header  hlen bytes UTF-8 JSON object with at least "type"
    payload plen bytes: the arrays listed in header["arrays"], concatenated, each raw
            little-endian float32 (dtype "<f4") in the order listed

``header["arrays"]`` is a list of ``{"name": str, "n": int}``; arrays are 1-D.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct

import numpy as np

PROTOCOL_VERSION = 1
MAGIC = b"AFMB"
_PREFIX = struct.Struct("<4sBII")
MAX_HEADER_BYTES = 64 * 1024
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
MAX_ARRAY_LEN = 16 * 1024 * 1024

# message types
HELLO = "hello"
HELLO_ACK = "hello_ack"
CONFIGURE = "configure"
CONFIGURE_ACK = "configure_ack"
RUN_BLOCK = "run_block"  # upload + arm + trigger in one message
BLOCK_DATA = "block_data"
HEARTBEAT = "heartbeat"
HEARTBEAT_ACK = "heartbeat_ack"
SAFE = "safe"  # ramp outputs to 0 V and hold
SAFE_ACK = "safe_ack"
STATUS = "status"
STATUS_ACK = "status_ack"
ERROR = "error"

MESSAGE_TYPES = {
    HELLO,
    HELLO_ACK,
    CONFIGURE,
    CONFIGURE_ACK,
    RUN_BLOCK,
    BLOCK_DATA,
    HEARTBEAT,
    HEARTBEAT_ACK,
    SAFE,
    SAFE_ACK,
    STATUS,
    STATUS_ACK,
    ERROR,
}


class ProtocolError(ValueError):
    """A frame that does not follow the protocol."""


def _finite(header: dict) -> None:
    def walk(v, path):
        if isinstance(v, float) and not math.isfinite(v):
            raise ProtocolError(f"header field {path}: non-finite number")
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{path}.{k}")
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")

    walk(header, "header")


def encode(header: dict, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """Serialize one message. Arrays are sent as little-endian float32."""
    if header.get("type") not in MESSAGE_TYPES:
        raise ProtocolError(f"type: unknown message type {header.get('type')!r}")
    h = dict(header)
    chunks = []
    meta = []
    for name, arr in (arrays or {}).items():
        a = np.ascontiguousarray(np.asarray(arr, dtype="<f4").ravel())
        if not np.all(np.isfinite(a)):
            raise ProtocolError(f"array {name}: non-finite sample")
        meta.append({"name": name, "n": int(a.size)})
        chunks.append(a.tobytes())
    h["arrays"] = meta
    _finite(h)
    hb = json.dumps(h, allow_nan=False, separators=(",", ":")).encode()
    payload = b"".join(chunks)
    return _PREFIX.pack(MAGIC, PROTOCOL_VERSION, len(hb), len(payload)) + hb + payload


def decode_prefix(prefix: bytes) -> tuple[int, int]:
    magic, version, hlen, plen = _PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise ProtocolError("bad magic: not an AFMTune bridge frame")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version} not supported (need {PROTOCOL_VERSION})")
    if hlen > MAX_HEADER_BYTES or plen > MAX_PAYLOAD_BYTES:
        raise ProtocolError("frame too large")
    return hlen, plen


def decode_body(hbytes: bytes, payload: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        header = json.loads(hbytes.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"header: invalid JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("type") not in MESSAGE_TYPES:
        raise ProtocolError(
            f"type: unknown message type {header.get('type') if isinstance(header, dict) else None!r}"
        )
    arrays: dict[str, np.ndarray] = {}
    off = 0
    for item in header.get("arrays", []):
        name, n = item.get("name"), item.get("n")
        if not isinstance(name, str) or not isinstance(n, int) or not (0 <= n <= MAX_ARRAY_LEN):
            raise ProtocolError("arrays: each entry needs a name and a length n")
        nbytes = 4 * n
        if off + nbytes > len(payload):
            raise ProtocolError(f"array {name}: payload too short")
        arrays[name] = np.frombuffer(payload, dtype="<f4", count=n, offset=off).astype(float)
        off += nbytes
    if off != len(payload):
        raise ProtocolError("payload length does not match the arrays listed")
    return header, arrays


def _reject_constant(name: str):
    raise ProtocolError(f"header: {name} is not allowed")


def decode(frame: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Parse one complete frame (tests and the blocking client use this)."""
    if len(frame) < _PREFIX.size:
        raise ProtocolError("frame shorter than its prefix")
    hlen, plen = decode_prefix(frame[: _PREFIX.size])
    body = frame[_PREFIX.size :]
    if len(body) != hlen + plen:
        raise ProtocolError("frame length does not match its prefix")
    return decode_body(body[:hlen], body[hlen:])


async def read_message(reader: asyncio.StreamReader) -> tuple[dict, dict[str, np.ndarray]]:
    prefix = await reader.readexactly(_PREFIX.size)
    hlen, plen = decode_prefix(prefix)
    hb = await reader.readexactly(hlen)
    payload = await reader.readexactly(plen) if plen else b""
    return decode_body(hb, payload)


def read_message_sync(sock) -> tuple[dict, dict[str, np.ndarray]]:
    """Blocking read of one message from a socket."""
    prefix = _recv_exact(sock, _PREFIX.size)
    hlen, plen = decode_prefix(prefix)
    body = _recv_exact(sock, hlen + plen)
    return decode_body(body[:hlen], body[hlen:])


def _recv_exact(sock, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("bridge link closed")
        buf.extend(chunk)
    return bytes(buf)
