"""The simulator's camera frame stream, as both ends of it agree: the one definition of its header.

The simulator (`sitl_mock.wire.frame_stream`) writes it and the companion's
camera (`companion.camera`, source `sim:HOST:PORT`) reads it; both import this
module, which is pure and needs nothing but the standard library.

Wire format, version 1
----------------------
The stream is a sequence of frames, each a header immediately followed by its
payload, with nothing in between. All integers are little-endian, unsigned.

    offset  size  field        meaning
    0       4     magic        the bytes b"MPLF"
    4       2     version      1
    6       2     header_len   bytes from the start of the header to the payload;
                               30 in version 1, larger if fields were appended
    8       4     seq          frame counter, wraps at 2**32
    12      8     t_sim_us     simulated capture time, microseconds since the
                               simulator's boot (same timeline as MAVLink
                               time_boot_ms, so t_sim_us // 1000 matches it)
    20      2     width        pixels
    22      2     height       pixels
    24      1     channels     3 (B, G, R) or 1 (grey)
    25      1     encoding     0 = raw: 8 bits per channel, rows top to bottom,
                               pixels left to right, channels interleaved
    26      4     payload_len  payload bytes; width * height * channels for raw

A reader must reject a different magic or version, and must skip
header_len - 30 bytes after the fields above (fields appended later in
version 1 go there). The stream never carries a partial frame: a consumer that
reads too slowly misses whole frames (seq jumps), the frames it gets are intact.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

MAGIC = b"MPLF"
VERSION = 1
ENCODING_RAW_U8 = 0
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 5600

_HEADER = struct.Struct("<4sHHIQHHBBI")
HEADER_LEN = _HEADER.size  # 30: the version-1 fields, without any appended ones


class FrameStreamError(Exception):
    """The byte stream is not a valid frame stream."""


@dataclass(frozen=True)
class FrameHeader:
    seq: int
    t_sim_us: int
    width: int
    height: int
    channels: int
    payload_len: int
    encoding: int = ENCODING_RAW_U8
    header_len: int = HEADER_LEN


def encode_header(header: FrameHeader) -> bytes:
    """Header bytes; any header_len beyond the version-1 fields is zero-filled."""
    if header.header_len < HEADER_LEN:
        raise ValueError(f"header_len must be at least {HEADER_LEN}")
    fixed = _HEADER.pack(MAGIC, VERSION, header.header_len, header.seq, header.t_sim_us, header.width,
                         header.height, header.channels, header.encoding, header.payload_len)
    return fixed + bytes(header.header_len - HEADER_LEN)


def decode_header(data: bytes) -> FrameHeader:
    """Parse the first HEADER_LEN bytes of a header (bytes appended by header_len are the caller's to skip)."""
    if len(data) < HEADER_LEN:
        raise FrameStreamError(f"header needs {HEADER_LEN} bytes, got {len(data)}")
    magic, version, header_len, seq, t_sim_us, width, height, channels, encoding, payload_len = \
        _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameStreamError(f"bad magic {magic!r}, expected {MAGIC!r}: not a frame stream or out of sync")
    if version != VERSION:
        raise FrameStreamError(f"unsupported frame stream version {version}, expected {VERSION}")
    if header_len < HEADER_LEN:
        raise FrameStreamError(f"header_len {header_len} is shorter than the {HEADER_LEN} version-{VERSION} bytes")
    return FrameHeader(seq, t_sim_us, width, height, channels, payload_len, encoding, header_len)
