"""Walking an MCAP file's records, whatever state the file is in.

MCAP (https://mcap.dev/spec) is a magic, then records ``opcode (u8), length (u64), body``: a data
section (header, chunks each followed by their message indexes, metadata, attachments, a data
end with the data section's CRC), then a summary (schemas, channels, statistics, chunk, metadata
and attachment indexes, guarded by a CRC in the footer), the footer and the magic again. A chunk
holds the records of its messages compressed, with a CRC of the uncompressed bytes.

The scanner reads the data section front to back, one record at a time, and checks each record's
structure against its length. What it cannot trust it does not take, and it says so:

* a record that does not parse, or an opcode no record has: the scanner searches forward for the
  next record that parses and whose successor parses too (resynchronisation), and reports the
  bytes it passed over;
* a record whose opcode is damaged but whose body is a whole chunk, metadata or attachment is
  read as what it is (the chunk's CRC still vouches for its content), and reported;
* a chunk's content is checked later against its CRC by the reader; a chunk identical to an
  earlier one is ignored and reported;
* a file that ends inside a record (a crash) ends the walk there.

The summary, when its CRC holds, gives the statistics the reader compares its counts with, so it
can say exactly how many messages of each channel were lost.
"""

from __future__ import annotations

import bisect
import io
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import MAGIC_SIZE
from mcap.writer import MCAP0_MAGIC

RECORD_HEADER = 9  # opcode u8 + length u64
FOOTER_BODY = 20  # summary start u64, summary offset start u64, summary CRC u32
_DATA_OPCODES = {
    Opcode.HEADER,
    Opcode.SCHEMA,
    Opcode.CHANNEL,
    Opcode.MESSAGE,
    Opcode.CHUNK,
    Opcode.MESSAGE_INDEX,
    Opcode.ATTACHMENT,
    Opcode.METADATA,
    Opcode.DATA_END,
}
_SEARCH_WINDOW = 1 << 20
MAX_RECORD = 1 << 32  # no record of a joint-calib log comes near 4 GiB; a bigger length is damage


class MissingCodec(Exception):
    """The file needs a decompressor that is not installed."""


class RecordError(Exception):
    """A record body that does not parse as the record it claims to be."""


class _Body:
    """Bounded little-endian reads over one record body."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.at = 0

    def take(self, n: int) -> bytes:
        if n < 0 or self.at + n > len(self.data):
            raise RecordError
        out = self.data[self.at : self.at + n]
        self.at += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self.take(8))[0]

    def text(self) -> str:
        try:
            return self.take(self.u32()).decode("utf-8")
        except UnicodeDecodeError:
            raise RecordError from None

    def strmap(self) -> dict[str, str]:
        n = self.u32()
        end = self.at + n
        if end > len(self.data):
            raise RecordError
        out: dict[str, str] = {}
        while self.at < end:
            k = self.text()
            out[k] = self.text()
        if self.at != end:
            raise RecordError
        return out

    def done(self) -> None:
        if self.at != len(self.data):
            raise RecordError


@dataclass
class ChunkRecord:
    """A chunk as found in the file; its content is checked by the reader."""

    offset: int
    length: int  # the whole record, header included
    start_time: int
    end_time: int
    uncompressed_size: int
    crc: int
    compression: str
    data: bytes
    indexes: dict[int, np.ndarray] = field(default_factory=dict)  # channel -> (k, 2) time, offset
    note: str | None = None  # a repaired header field

    def key(self) -> tuple:
        """What makes two chunks the same chunk."""
        extra = hash(self.data) if self.crc == 0 else 0
        return (
            self.crc,
            self.uncompressed_size,
            self.start_time,
            self.end_time,
            len(self.data),
            extra,
        )

    def messages_indexed(self) -> dict[int, int]:
        return {cid: len(ix) for cid, ix in self.indexes.items()}


@dataclass
class Problem:
    """Something the scanner or reader found wrong, in file order."""

    offset: int
    kind: str  # "skipped", "opcode", "crc", "chunk", "duplicate", "length", "record", "index"
    text: str
    nbytes: int = 0  # bytes passed over
    lost: dict[int, int] | None = None  # channel id -> messages, when the chunk's index tells


@dataclass
class IndexedChunk:
    """A chunk as the summary's chunk index lists it."""

    offset: int
    length: int
    start_time: int
    end_time: int
    compressed_size: int
    uncompressed_size: int

    def key(self) -> tuple[int, int, int, int]:
        return (self.start_time, self.end_time, self.uncompressed_size, self.compressed_size)


@dataclass
class Summary:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    statistics: Statistics | None = None
    chunks: list[IndexedChunk] = field(default_factory=list)  # in file order


@dataclass
class Footer:
    offset: int  # where the footer record starts
    summary_start: int
    summary_offset_start: int
    summary_crc: int


class Scanner:
    """One pass over the records of an open MCAP file."""

    def __init__(self, fh: BinaryIO, size: int) -> None:
        self.fh = fh
        self.size = size
        self.problems: list[Problem] = []
        self.summary: Summary | None = None
        self.summary_problem: str | None = None
        self.summary_moved: tuple[int, int] | None = None  # (where the footer says, where it is)
        self.footer: Footer | None = None
        self.data_end: int | None = None  # offset just past the DataEnd record
        self.data_crc: int | None = None  # the CRC the DataEnd record holds
        self.crc_ok: bool | None = None  # None: not checkable (no CRC, or bytes skipped)
        self.truncated_at: int | None = None  # a record runs past the end of the file here
        self.bytes_good = MAGIC_SIZE
        self._crc = zlib.crc32(MCAP0_MAGIC)
        self._crc_before = self._crc
        self._crc_valid = True
        self._read_footer()

    # -- raw access
    def _read(self, offset: int, n: int) -> bytes:
        self.fh.seek(offset)
        return self.fh.read(n)

    # -- summary and footer
    def _read_footer(self) -> None:
        tail = RECORD_HEADER + FOOTER_BODY + MAGIC_SIZE
        if self.size < MAGIC_SIZE + tail:
            return
        data = self._read(self.size - tail, tail)
        if data[-MAGIC_SIZE:] != MCAP0_MAGIC:
            return
        op, length = struct.unpack_from("<BQ", data)
        if op != Opcode.FOOTER or length != FOOTER_BODY:
            return
        start, offset_start, crc = struct.unpack_from("<QQI", data, RECORD_HEADER)
        at = self.size - tail
        self.footer = Footer(at, start, offset_start, crc)
        if start == 0:
            return  # a file without a summary
        if not MAGIC_SIZE <= start <= at:
            self.summary_problem = "the footer points outside the file"
            return
        problem = self._load_summary(start)
        if problem:
            self.summary_problem = problem

    def _load_summary(self, start: int) -> str | None:
        """Read the summary at ``start`` (None if it holds and parses)."""
        assert self.footer is not None
        at = self.footer.offset
        summary = self._read(start, at - start)
        if self.footer.summary_crc != 0:
            prefix = self._read(at, RECORD_HEADER + 16)
            if zlib.crc32(prefix, zlib.crc32(summary)) != self.footer.summary_crc:
                return "the summary fails its CRC"
        try:
            self.summary = _parse_summary(summary)
        except RecordError:
            return "the summary does not parse"
        return None

    def find_moved_summary(self) -> None:
        """After the walk: a summary the footer misplaces (the data section grew or shrank) may
        still sit right after the data end, whole; its CRC says whether it is the one."""
        if self.summary is not None or self.footer is None or self.data_end is None:
            return
        if self.data_end == self.footer.summary_start or self.data_end >= self.footer.offset:
            return
        if self._load_summary(self.data_end) is None:
            self.summary_problem = None
            self.summary_moved = (self.footer.summary_start, self.data_end)

    @property
    def limit(self) -> int:
        """Where the data section must end."""
        if self.footer is not None and self.summary_problem is None and self.footer.summary_start:
            return self.footer.summary_start
        if self.footer is not None:
            return self.footer.offset
        return self.size

    # -- the walk
    def records(self) -> Iterator[object]:
        """Schemas, channels, metadata, attachments, :class:`TopMessage` s and
        :class:`ChunkRecord` s (with their message indexes), in file order."""
        p = MAGIC_SIZE
        limit = self.limit
        pending: ChunkRecord | None = None
        while p < limit:
            head = self._read(p, RECORD_HEADER)
            if len(head) < RECORD_HEADER:
                self.truncated_at = p
                break
            op, length = struct.unpack("<BQ", head)
            end = p + RECORD_HEADER + length
            item: object | None = None
            raw: bytes | None = None
            if length <= MAX_RECORD and end <= limit:
                body = self._read(p + RECORD_HEADER, length)
                raw = head + body
                item = self._parse(p, op, body)
            if item is None:
                item, fixed_end = self._repair_length(p, op, limit)
                if item is not None:
                    end, raw = fixed_end, None
            if item is None:
                q = self._resync(p + 1, limit)
                what = _opcode_name(op)
                if q is None and end > limit and raw is None:
                    self.truncated_at = p  # the file ends inside this record: a crash
                    break
                if q is None:
                    self._skip(p, limit, f"an unreadable {what} record and all after it")
                    break
                self._skip(p, q, f"an unreadable {what} record")
                p = q
                continue
            self._good(p, end, raw)
            if isinstance(item, _MessageIndex):
                if pending is not None and item.channel not in pending.indexes:
                    pending.indexes[item.channel] = item.entries
                p = end
                continue
            if pending is not None:
                yield pending
                pending = None
            if isinstance(item, ChunkRecord):
                pending = item
            elif isinstance(item, _DataEnd):
                self.data_end = end
                self.data_crc = item.crc
                if item.crc and self._crc_valid:
                    self.crc_ok = self._crc_before == item.crc
                break
            elif isinstance(item, bytes):
                yield TopMessage(p, head + item)
            elif not isinstance(item, _Header):
                yield item
            p = end
        if pending is not None:
            yield pending

    def _good(self, start: int, end: int, raw: bytes | None) -> None:
        self.bytes_good += end - start
        if self._crc_valid:
            self._crc_before = self._crc
            data = raw if raw is not None else self._read(start, end - start)
            self._crc = zlib.crc32(data, self._crc)

    def _skip(self, start: int, end: int, what: str) -> None:
        self._crc_valid = False
        self.problems.append(
            Problem(start, "skipped", f"bytes {start}–{end} ({what}) skipped", nbytes=end - start)
        )

    def _parse(self, p: int, op: int, body: bytes) -> object | None:
        """The record at ``p``, or None if its body is not what its opcode says."""
        own = _PARSERS.get(op)
        if op == Opcode.CHUNK:
            own = lambda b: _chunk(p, b)  # noqa: E731
        if own is not None:
            try:
                return own(body)
            except RecordError:
                pass
        # A damaged opcode, or a record type we do not know: read it as what its body is, if it
        # is one of the records that carry data (a chunk's content is still checked by its CRC).
        for kind, parse in (
            ("chunk", lambda b: _chunk(p, b)),
            ("metadata", _metadata),
            ("attachment", _attachment),
        ):
            if parse is own:
                continue
            try:
                item = parse(body)
            except RecordError:
                continue
            self.problems.append(
                Problem(
                    p,
                    "opcode",
                    f"the {kind} at byte {p} has a damaged opcode (0x{op:02x}); read as a {kind}",
                )
            )
            return item
        if own is None and self._plausible_next(p + RECORD_HEADER + len(body), self.limit):
            self.problems.append(
                Problem(
                    p,
                    "record",
                    f"a record of unknown opcode 0x{op:02x} at byte {p} "
                    f"({len(body)} bytes) skipped",
                    nbytes=len(body),
                )
            )
            return _Header()  # nothing to take from it
        return None

    def _repair_length(self, p: int, op: int, limit: int) -> tuple[object | None, int]:
        """A chunk whose outer length is damaged can be measured from its inner fields."""
        if op != Opcode.CHUNK:
            return None, 0
        fixed = self._read(p + RECORD_HEADER, 8 * 3 + 4 + 4 + 16)
        if len(fixed) < 32:
            return None, 0
        comp_len = struct.unpack_from("<I", fixed, 28)[0]
        if comp_len > 16 or len(fixed) < 32 + comp_len + 8:
            return None, 0
        data_len = struct.unpack_from("<Q", fixed, 32 + comp_len)[0]
        length = 32 + comp_len + 8 + data_len
        end = p + RECORD_HEADER + length
        if data_len > MAX_RECORD or end > limit or not self._plausible_next(end, limit):
            return None, 0
        try:
            item = _chunk(p, self._read(p + RECORD_HEADER, length))
        except RecordError:
            return None, 0
        item.note = "its length field was damaged"
        self.problems.append(
            Problem(
                p,
                "length",
                f"the chunk at byte {p} has a damaged length field; measured from its content",
            )
        )
        return item, end

    def _plausible_next(self, q: int, limit: int) -> bool:
        """Whether a record could start at ``q`` (or the data section ends there)."""
        if q == limit:
            return True
        head = self._read(q, RECORD_HEADER)
        if len(head) < RECORD_HEADER:
            return q == self.size
        op, length = struct.unpack("<BQ", head)
        return op in _DATA_OPCODES and q + RECORD_HEADER + length <= limit

    def _resync(self, start: int, limit: int) -> int | None:
        """The first offset ≥ ``start`` where a whole record parses and is followed by another
        (or by the end of the data section). The summary's chunk index, when there is one, says
        where the next chunk should start: the search goes no further than that, and takes the
        chunk there if it is whole."""
        known = self._next_indexed_chunk(start)
        if known is not None and known < limit:
            q = self._search(start, known)
            if q is not None:
                return q
            if self._whole_chunk_at(known, limit):
                return known
            start = known + 1
        return self._search(start, limit)

    def _next_indexed_chunk(self, start: int) -> int | None:
        if self.summary is None or not self.summary.chunks:
            return None
        offsets = [c.offset for c in self.summary.chunks]
        k = bisect.bisect_left(offsets, start)
        return offsets[k] if k < len(offsets) else None

    def _whole_chunk_at(self, q: int, limit: int) -> bool:
        head = self._read(q, RECORD_HEADER)
        if len(head) < RECORD_HEADER:
            return False
        op, length = struct.unpack("<BQ", head)
        end = q + RECORD_HEADER + length
        if op != Opcode.CHUNK or end > limit or not self._plausible_next(end, limit):
            return False
        try:
            _chunk(q, self._read(q + RECORD_HEADER, length))
        except RecordError:
            return False
        return True

    def _search(self, start: int, limit: int) -> int | None:
        """The byte search behind :meth:`_resync`, over ``[start, limit)``; a record found
        must fit before the data section's end, not before ``limit``."""
        end_of_data = self.limit
        p = start
        while p < limit:
            window = self._read(p, min(_SEARCH_WINDOW, limit - p) + RECORD_HEADER)
            buf = np.frombuffer(window, dtype=np.uint8)
            n = min(buf.size - RECORD_HEADER + 1, limit - p)
            if n <= 0:
                break
            ops = buf[:n]
            cand = np.flatnonzero(np.isin(ops, np.array(sorted(_DATA_OPCODES), dtype=np.uint8)))
            if cand.size:
                lens = buf[cand[:, None] + 1 + np.arange(8)].copy().view("<u8").reshape(-1)
                room = (end_of_data - (p + cand + RECORD_HEADER)).clip(0).astype(np.uint64)
                cand = cand[lens <= room]
            for c in cand.tolist():
                q = p + c
                op, length = struct.unpack("<BQ", self._read(q, RECORD_HEADER))
                end = q + RECORD_HEADER + length
                if not self._plausible_next(end, end_of_data):
                    continue
                body = self._read(q + RECORD_HEADER, length)
                try:
                    if op == Opcode.CHUNK:
                        _chunk(q, body)
                    else:
                        _PARSERS[op](body)
                except RecordError:
                    continue
                return q
            p += max(n, 1)
        return None


# ---- record bodies -----------------------------------------------------------------------------


@dataclass
class _Header:
    pass


@dataclass
class _DataEnd:
    crc: int


@dataclass
class _MessageIndex:
    channel: int
    entries: np.ndarray  # (k, 2) uint64: log time, offset in the chunk's records


@dataclass
class TopMessage:
    """A message record outside any chunk (an unchunked file)."""

    offset: int
    record: bytes


def _header(body: bytes) -> _Header:
    b = _Body(body)
    b.text(), b.text()
    b.done()
    return _Header()


def parse_schema(body: bytes) -> Schema:
    b = _Body(body)
    sid, name, enc = b.u16(), b.text(), b.text()
    data = b.take(b.u32())
    b.done()
    if sid == 0:
        raise RecordError  # id 0 means "no schema" and is never a record
    return Schema(id=sid, name=name, encoding=enc, data=data)


def parse_channel(body: bytes) -> Channel:
    b = _Body(body)
    cid, sid, topic, enc = b.u16(), b.u16(), b.text(), b.text()
    meta = b.strmap()
    b.done()
    return Channel(id=cid, topic=topic, message_encoding=enc, metadata=meta, schema_id=sid)


def _message(body: bytes) -> bytes:
    if len(body) < 22:
        raise RecordError
    return body


def _message_index(body: bytes) -> _MessageIndex:
    if len(body) < 6:
        raise RecordError
    cid, n = struct.unpack_from("<HI", body)
    if n % 16 or len(body) != 6 + n:
        raise RecordError
    return _MessageIndex(cid, np.frombuffer(body, dtype="<u8", offset=6).reshape(-1, 2))


def _attachment(body: bytes) -> Attachment:
    b = _Body(body)
    log_time, create_time = b.u64(), b.u64()
    name, media = b.text(), b.text()
    data = b.take(b.u64())
    crc_at = b.at
    crc = b.u32()
    b.done()
    if crc and zlib.crc32(body[:crc_at]) != crc:
        raise RecordError
    return Attachment(
        create_time=create_time, log_time=log_time, name=name, media_type=media, data=data
    )


def _metadata(body: bytes) -> Metadata:
    b = _Body(body)
    name = b.text()
    meta = b.strmap()
    b.done()
    return Metadata(name=name, metadata=meta)


def _data_end(body: bytes) -> _DataEnd:
    b = _Body(body)
    crc = b.u32()
    b.done()
    return _DataEnd(crc)


def _chunk(p: int, body: bytes) -> ChunkRecord:
    b = _Body(body)
    start, end, size, crc = b.u64(), b.u64(), b.u64(), b.u32()
    comp = b.text()
    if len(comp) > 16:
        raise RecordError
    n = b.u64()
    data = b.take(n)
    b.done()
    return ChunkRecord(p, RECORD_HEADER + len(body), start, end, size, crc, comp, data)


_PARSERS: dict[int, Callable[[bytes], object]] = {
    Opcode.HEADER: _header,
    Opcode.SCHEMA: parse_schema,
    Opcode.CHANNEL: parse_channel,
    Opcode.MESSAGE: _message,
    Opcode.MESSAGE_INDEX: _message_index,
    Opcode.ATTACHMENT: _attachment,
    Opcode.METADATA: _metadata,
    Opcode.DATA_END: _data_end,
}


def _opcode_name(op: int) -> str:
    try:
        return Opcode(op).name.lower().replace("_", " ")
    except ValueError:
        return f"0x{op:02x}"


def _parse_summary(data: bytes) -> Summary:
    out = Summary()
    p = 0
    while p < len(data):
        if p + RECORD_HEADER > len(data):
            raise RecordError
        op, length = struct.unpack_from("<BQ", data, p)
        body = data[p + RECORD_HEADER : p + RECORD_HEADER + length]
        if len(body) != length:
            raise RecordError
        p += RECORD_HEADER + length
        if op == Opcode.SCHEMA:
            s = parse_schema(body)
            out.schemas[s.id] = s
        elif op == Opcode.CHANNEL:
            c = parse_channel(body)
            out.channels[c.id] = c
        elif op == Opcode.STATISTICS:
            stream = ReadDataStream(io.BytesIO(body))
            try:
                out.statistics = Statistics.read(stream)
            except Exception:  # noqa: BLE001 - struct errors on a short body
                raise RecordError from None
            if stream.count != length:
                raise RecordError
        elif op == Opcode.CHUNK_INDEX:
            out.chunks.append(_chunk_index(body))
    out.chunks.sort(key=lambda c: c.offset)
    return out


def _chunk_index(body: bytes) -> IndexedChunk:
    b = _Body(body)
    start, end, offset, length = b.u64(), b.u64(), b.u64(), b.u64()
    b.take(b.u32())  # message index offsets per channel
    b.u64()  # message index length
    b.text()  # compression
    compressed, uncompressed = b.u64(), b.u64()
    b.done()
    return IndexedChunk(offset, length, start, end, compressed, uncompressed)


def decompress(chunk: ChunkRecord, limit: int) -> bytes:
    """A chunk's records, uncompressed (raises ValueError with the reason if impossible)."""
    if chunk.compression == "":
        return chunk.data
    if chunk.compression == "zstd":
        import zstandard

        try:
            declared = zstandard.get_frame_parameters(chunk.data).content_size
        except zstandard.ZstdError as exc:
            raise ValueError(f"not a zstd frame ({exc})") from None
        size = declared if declared != zstandard.CONTENTSIZE_UNKNOWN else chunk.uncompressed_size
        if size > limit:
            raise ValueError(f"claims {size} uncompressed bytes")
        try:
            return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: {exc}") from None
    if chunk.compression == "lz4":
        try:
            import lz4.frame as lz4_frame
        except ImportError:
            raise MissingCodec(
                "its chunks are lz4-compressed; install lz4 (pip install lz4)"
            ) from None
        try:
            return lz4_frame.decompress(chunk.data)
        except Exception as exc:  # noqa: BLE001 - lz4 raises RuntimeError for bad frames
            raise ValueError(f"lz4: {exc}") from None
    raise ValueError(f"unknown compression {chunk.compression!r}")
