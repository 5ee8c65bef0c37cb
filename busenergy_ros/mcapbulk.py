"""Bulk reading of MCAP files: every message of a channel at once, as numpy arrays.

rosbags yields one message at a time (about 60 µs each with its generic machinery); a trip
bag of a 36-minute trip holds 50 000 of them. This reader walks the file's records once,
takes the message offsets of each chunk from its MessageIndex records (one ``np.frombuffer``
per channel), and hands each channel's messages over as one byte buffer and an offset array, so
that fixed-layout CDR messages decode with numpy in one go (:mod:`busenergy_ros.cdr`).

It reads only what it fully understands: uncompressed, zstd or lz4 chunks with message indexes,
a well-formed footer (the caller checks the message counts against the rosbag2 metadata, so
an index that misses messages is noticed). Anything else (no indexes,
another compression, messages outside chunks, a truncated or damaged file) returns ``None``
and the caller falls back to rosbags, which reports what is wrong. MCAP format:
https://mcap.dev/spec (records: opcode u8, length u64, content; little-endian).
"""
from __future__ import annotations

import mmap
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = (
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07)
#: Bytes of a Message record before its data: opcode, length, channel id, sequence, log time,
#: publish time.
MESSAGE_PREFIX = 1 + 8 + 2 + 4 + 8 + 8

_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_RECORD = struct.Struct('<BQ')


class _Unsupported(Exception):
    """Not a file this reader handles (the caller falls back to rosbags)."""


@dataclass
class ChannelMessages:
    """All messages of one channel, in log-time order (ties: file order).

    Attributes:
        topic: Topic name.
        msgtype: Schema name (e.g. ``std_msgs/msg/Float64``).
        encoding: Message encoding (``cdr``).
        log_time_ns: Log times [ns since the epoch].
        buffer: Bytes holding every message's data (one buffer for all channels of a file).
        data_offset: Offset of each message's data (CDR, with its 4-byte header) in ``buffer``.
        data_length: Length of each message's data.
    """

    topic: str
    msgtype: str
    encoding: str
    log_time_ns: npt.NDArray[np.int64]
    buffer: npt.NDArray[np.uint8]
    data_offset: npt.NDArray[np.int64]
    data_length: npt.NDArray[np.int64]

    def raw(self, k: int) -> bytes:
        """The data of message ``k`` (for a per-message fallback decoder)."""
        start = int(self.data_offset[k])
        return self.buffer[start:start + int(self.data_length[k])].tobytes()


@dataclass
class _Parts:
    topic: str = ''
    msgtype: str = ''
    encoding: str = ''
    #: Per chunk with messages of the channel: (chunk number, log times, data offsets in the
    #: chunk, data lengths).
    chunks: list[tuple[int, npt.NDArray[np.int64], npt.NDArray[np.int64],
                       npt.NDArray[np.int64]]] = field(default_factory=list)


def _string(buf: bytes | mmap.mmap, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode('utf-8'), pos + 4 + n


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == '':
        return data
    if kind == 'zstd':
        try:
            from backports import zstd  # type: ignore[import-not-found,unused-ignore]
        except ImportError:
            try:
                import zstandard as zstd  # type: ignore[import-not-found,no-redef,unused-ignore]
            except ImportError as err:
                raise _Unsupported('no zstd decoder') from err
        out: bytes = zstd.decompress(data)
    elif kind == 'lz4':
        import lz4.frame  # type: ignore[import-untyped,unused-ignore]
        out = lz4.frame.decompress(data)
    else:
        raise _Unsupported(f'chunk compression {kind!r}')
    if len(out) != size:
        raise _Unsupported('chunk size mismatch')
    return out


def read_channels(path: Path, topics: set[str]) -> dict[str, ChannelMessages] | None:
    """Every message of the channels of ``topics`` in one MCAP file; None if unsupported.

    Returns:
        ``{topic: ChannelMessages}`` for the topics found (one channel per topic), or None when
        the file is not one this reader handles (the caller then uses rosbags).
    """
    try:
        with path.open('rb') as handle, mmap.mmap(handle.fileno(), 0,
                                                  access=mmap.ACCESS_READ) as buf:
            return _read(buf, topics)
    except (_Unsupported, struct.error, UnicodeDecodeError, ValueError, OSError, IndexError):
        return None


def _read(buf: mmap.mmap, topics: set[str]) -> dict[str, ChannelMessages]:
    size = len(buf)
    if size < 2 * len(MAGIC) or buf[:8] != MAGIC or buf[size - 8:] != MAGIC:
        raise _Unsupported('not a complete MCAP file')
    schemas: dict[int, str] = {}
    channels: dict[int, _Parts] = {}
    records: list[tuple[int, int, int]] = []  # (opcode, content start, content end)
    pos = 8
    while pos < size - 8:
        op, length = _RECORD.unpack_from(buf, pos)
        start, end = pos + 9, pos + 9 + length
        if end > size - 8:
            raise _Unsupported('record beyond the end of the file')
        if op == OP_FOOTER:
            break
        records.append((op, start, end))
        pos = end
    # Schemas and channels first: a writer may put them only in the summary, after the data.
    for op, start, _ in records:
        if op == OP_SCHEMA:
            (sid,) = _U16.unpack_from(buf, start)
            schemas[sid], _ = _string(buf, start + 2)
    for op, start, _ in records:
        if op == OP_CHANNEL:
            cid, sid = struct.unpack_from('<HH', buf, start)
            topic, p = _string(buf, start + 4)
            encoding, _ = _string(buf, p)
            channels.setdefault(cid, _Parts(topic, schemas.get(sid, ''), encoding))
    chunks: list[npt.NDArray[np.uint8]] = []  # the decompressed chunks with wanted messages
    chunk: npt.NDArray[np.uint8] | None = None
    for op, start, end in records:
        if op == OP_CHUNK:
            _, _, usize, _ = struct.unpack_from('<QQQI', buf, start)
            kind, p = _string(buf, start + 28)
            (clen,) = _U64.unpack_from(buf, p)
            if p + 8 + clen > end:
                raise _Unsupported('chunk records beyond the chunk')
            chunk = np.frombuffer(_decompress(kind, bytes(buf[p + 8:p + 8 + clen]), usize),
                                  dtype=np.uint8)
        elif op == OP_MESSAGE_INDEX:
            if chunk is None:
                raise _Unsupported('message index without a chunk')
            (cid,) = _U16.unpack_from(buf, start)
            (n_bytes,) = _U32.unpack_from(buf, start + 2)
            if start + 6 + n_bytes > end or n_bytes % 16:
                raise _Unsupported('bad message index')
            # A copy, not a view of the map: a view alive in an exception's traceback keeps
            # the mmap from closing (BufferError instead of the rosbags fallback).
            entries = np.frombuffer(buf, dtype='<u8', count=n_bytes // 8,
                                    offset=start + 6).astype(np.int64).reshape(-1, 2)
            parts = channels.get(cid)
            if parts is None:
                raise _Unsupported('message index of an unknown channel')
            if parts.topic in topics and len(entries):
                if not chunks or chunks[-1] is not chunk:
                    chunks.append(chunk)
                _add_indexed(parts, len(chunks) - 1, chunk, entries)
        elif op == OP_MESSAGE:
            raise _Unsupported('message outside a chunk')
    # One buffer for every channel (the chunks interleave the channels' messages): each chunk
    # is copied once, not once per channel.
    buffer = (chunks[0] if len(chunks) == 1 else np.concatenate(chunks) if chunks
              else np.zeros(0, np.uint8))
    bases = np.concatenate(([0], np.cumsum([len(c) for c in chunks])[:-1])).astype(np.int64)
    out: dict[str, ChannelMessages] = {}
    for parts in channels.values():
        if parts.topic not in topics:
            continue
        if parts.topic in out:
            raise _Unsupported('two channels for one topic')
        out[parts.topic] = _merge(parts, buffer, bases)
    return out


def _add_indexed(parts: _Parts, number: int, data: npt.NDArray[np.uint8],
                 entries: npt.NDArray[np.int64]) -> None:
    offsets = entries[:, 1]
    if offsets.min() < 0 or offsets.max() + MESSAGE_PREFIX > len(data):
        raise _Unsupported('message offset outside the chunk')
    # Each indexed record must be a Message of this channel with the indexed log time.
    ops = data[offsets]
    lengths = _gather(data, offsets + 1, '<u8').astype(np.int64)
    log_ns = _gather(data, offsets + 15, '<u8').astype(np.int64)
    if np.any(ops != OP_MESSAGE) or np.any(log_ns != entries[:, 0]) or np.any(
            offsets + 9 + lengths > len(data)) or np.any(lengths < MESSAGE_PREFIX - 9):
        raise _Unsupported('message index does not match the chunk')
    parts.chunks.append((number, log_ns, offsets + MESSAGE_PREFIX,
                         lengths - (MESSAGE_PREFIX - 9)))


def _gather(data: npt.NDArray[np.uint8], offsets: npt.NDArray[np.int64],
            dtype: str) -> npt.NDArray[np.generic]:
    """Little-endian values of ``dtype`` at byte ``offsets`` of ``data`` (vectorised)."""
    width = np.dtype(dtype).itemsize
    picked = data[offsets[:, None] + np.arange(width)]
    return np.ascontiguousarray(picked).view(dtype).reshape(-1)


def _merge(parts: _Parts, buffer: npt.NDArray[np.uint8],
           bases: npt.NDArray[np.int64]) -> ChannelMessages:
    """A channel's messages in log-time order, as offsets into ``buffer`` (the chunks one after
    the other, chunk ``k`` from byte ``bases[k]`` on)."""
    if not parts.chunks:
        empty = np.zeros(0, np.int64)
        return ChannelMessages(parts.topic, parts.msgtype, parts.encoding, empty,
                               np.zeros(0, np.uint8), empty, empty)
    log_ns = np.concatenate([c[1] for c in parts.chunks])
    offsets = np.concatenate([c[2] + bases[c[0]] for c in parts.chunks])
    lengths = np.concatenate([c[3] for c in parts.chunks])
    order = np.lexsort((offsets, log_ns))  # log time, then file order (as rosbags)
    return ChannelMessages(parts.topic, parts.msgtype, parts.encoding, log_ns[order], buffer,
                           offsets[order], lengths[order])
