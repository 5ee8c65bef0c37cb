"""CDR (XCDR1, little-endian) of the trip-bag message types: by hand, one and many at a time.

The layouts (ROS 2 Jazzy, ``rmw`` CDR with a 4-byte encapsulation header ``00 01 00 00``;
alignment relative to the byte after that header):

- ``std_msgs/msg/Float64``: ``float64 data`` at offset 4 (12 bytes in all);
- ``std_msgs/msg/Header`` first (``int32 sec``, ``uint32 nanosec`` at 4 and 8, ``string
  frame_id`` as ``uint32`` length with the NUL at 12, the bytes after it), then, aligned to 8,
  the first float64 of the message: ``twist.linear.x`` of ``geometry_msgs/msg/TwistStamped``,
  the value of ``sensor_msgs/msg/Temperature`` / ``FluidPressure`` / ``RelativeHumidity``.

Single-message functions (:func:`decode_float64`, :func:`decode_header_and_first_f64`) and
the vectorised twins over many messages in one buffer (:func:`decode_float64_many`,
:func:`decode_header_and_first_f64_many`) perform the same reads; a test checks both against
rosbags' deserializer. Big-endian payloads are not decoded here (the callers use rosbags).
"""
from __future__ import annotations

import struct

import numpy as np
import numpy.typing as npt

CDR_LE = b'\x00\x01\x00\x00'
_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')
_F64 = struct.Struct('<d')

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


class CdrError(ValueError):
    """A payload is not the little-endian CDR of the expected type (too short, big-endian)."""


def align8(offset: int) -> int:
    """Align a buffer offset to 8 bytes relative to the CDR body (after the 4-byte header)."""
    return 4 + ((offset - 4 + 7) & ~7)


def decode_float64(raw: bytes | memoryview) -> float:
    """The value of a little-endian CDR ``std_msgs/msg/Float64``.

    Raises:
        CdrError: Not little-endian CDR, or too short.
    """
    if len(raw) < 12 or raw[1] != 1:
        raise CdrError('not a little-endian CDR Float64')
    return float(_F64.unpack_from(raw, 4)[0])


def decode_header_and_first_f64(raw: bytes | memoryview) -> tuple[int, int, float]:
    """``(stamp_sec, stamp_nanosec, value)`` of a header-first message (module docstring).

    Raises:
        CdrError: Not little-endian CDR, or too short.
    """
    if len(raw) < 16 or raw[1] != 1:
        raise CdrError('not a little-endian CDR stamped message')
    sec, nsec = _STAMP.unpack_from(raw, 4)
    (strlen,) = _U32.unpack_from(raw, 12)
    offset = align8(16 + strlen)
    if offset + 8 > len(raw):
        raise CdrError('stamped message too short')
    (value,) = _F64.unpack_from(raw, offset)
    return sec, nsec, float(value)


def _gather(buffer: npt.NDArray[np.uint8], offsets: IntArray, dtype: str) -> npt.NDArray[
        np.generic]:
    width = np.dtype(dtype).itemsize
    picked = buffer[offsets[:, None] + np.arange(width)]
    return np.ascontiguousarray(picked).view(dtype).reshape(-1)


def little_endian(buffer: npt.NDArray[np.uint8], offsets: IntArray,
                  lengths: IntArray) -> npt.NDArray[np.bool_]:
    """Which payloads (at ``offsets``, ``lengths`` long) are little-endian CDR."""
    ok: npt.NDArray[np.bool_] = lengths >= 4
    ok[ok] = buffer[offsets[ok] + 1] == 1
    return ok


def decode_float64_many(buffer: npt.NDArray[np.uint8], offsets: IntArray,
                        lengths: IntArray) -> FloatArray:
    """Values of many ``std_msgs/msg/Float64`` payloads in one buffer (vectorised).

    Raises:
        CdrError: A payload is too short or not little-endian.
    """
    if len(offsets) == 0:
        return np.zeros(0, np.float64)
    if np.any(lengths < 12) or not np.all(little_endian(buffer, offsets, lengths)):
        raise CdrError('not little-endian CDR Float64 payloads')
    return _gather(buffer, offsets + 4, '<f8').astype(np.float64)


def decode_header_and_first_f64_many(buffer: npt.NDArray[np.uint8], offsets: IntArray,
                                     lengths: IntArray
                                     ) -> tuple[IntArray, IntArray, FloatArray]:
    """``(stamp_sec, stamp_nanosec, value)`` arrays of many header-first payloads.

    Raises:
        CdrError: A payload is too short or not little-endian.
    """
    if len(offsets) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty.copy(), np.zeros(0, np.float64)
    if np.any(lengths < 16) or not np.all(little_endian(buffer, offsets, lengths)):
        raise CdrError('not little-endian CDR stamped payloads')
    sec = _gather(buffer, offsets + 4, '<i4').astype(np.int64)
    nsec = _gather(buffer, offsets + 8, '<u4').astype(np.int64)
    strlen = _gather(buffer, offsets + 12, '<u4').astype(np.int64)
    value_at = 4 + ((16 + strlen - 4 + 7) & ~7)
    if np.any(value_at + 8 > lengths):
        raise CdrError('stamped payloads too short')
    value = _gather(buffer, offsets + value_at, '<f8').astype(np.float64)
    return sec, nsec, value


def encode_float64(value: float) -> bytes:
    """Serialize ``std_msgs/msg/Float64`` as little-endian CDR."""
    return CDR_LE + _F64.pack(value)


def encode_float64_many(values: FloatArray) -> list[bytes]:
    """Serialize many ``std_msgs/msg/Float64`` (one numpy pass, then split)."""
    arr = np.ascontiguousarray(values, dtype='<f8')
    out = np.zeros((len(arr), 12), dtype=np.uint8)
    out[:, 1] = 1
    out[:, 4:] = arr.view(np.uint8).reshape(-1, 8)
    blob = out.tobytes()
    return [blob[12 * k:12 * k + 12] for k in range(len(arr))]


def encode_header(stamp_ns: int, frame_id: str) -> bytes:
    """The encapsulation header and a ``std_msgs/msg/Header`` (unpadded)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    name = frame_id.encode() + b'\x00'
    return CDR_LE + _STAMP.pack(sec, nsec) + _U32.pack(len(name)) + name


def pad8(buf: bytes) -> bytes:
    """``buf`` padded with zeros to the next 8-byte alignment of the CDR body."""
    return buf + b'\x00' * (align8(len(buf)) - len(buf))


def encode_twist_stamped(stamp_ns: int, speed_mps: float, frame_id: str) -> bytes:
    """Serialize ``geometry_msgs/msg/TwistStamped`` with ``linear.x`` = speed, the rest 0."""
    return pad8(encode_header(stamp_ns, frame_id)) + struct.pack('<6d', speed_mps, 0, 0, 0, 0,
                                                                 0)


def encode_scalar_with_variance(stamp_ns: int, value: float, frame_id: str,
                                variance: float = 0.0) -> bytes:
    """Serialize a Temperature / FluidPressure / RelativeHumidity message (same layout)."""
    return pad8(encode_header(stamp_ns, frame_id)) + struct.pack('<2d', value, variance)
