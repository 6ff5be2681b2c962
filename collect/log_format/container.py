"""An MCAP writer that takes a block of messages at once.

It writes what ``mcap.writer.Writer`` writes, byte for byte (the tests feed both the same calls
and compare the files), but builds the Message records of a block and the chunks' message
indexes with numpy instead of one Python call per message. Every other record (header, schemas,
channels, chunks, metadata, attachments, the summary and the footer) is written by the ``mcap``
package's own record classes, and opcodes and magic come from ``mcap.opcode`` and
``mcap.writer``.

A chunk closes as mcap's does: right after the record that takes it past ``chunk_size``, and on
:meth:`McapBlockWriter.flush`.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

from .encode import Masked, hstack
from .wire import Rows, join

# Message record: opcode, length, channel id, sequence, log time, publish time, then the payload.
MESSAGE_HEADER = np.dtype(
    [
        ("op", "u1"),
        ("len", "<u8"),
        ("channel", "<u2"),
        ("seq", "<u4"),
        ("log", "<u8"),
        ("pub", "<u8"),
    ]
)
MESSAGE_HEADER_SIZE = MESSAGE_HEADER.itemsize  # 31: 9 bytes of record header, 22 of fields
_INDEX_ENTRY = np.dtype([("t", "<u8"), ("off", "<u8")])


class McapBlockWriter:
    """Writes one MCAP file: zstd chunks with CRCs, message indexes, summary, data-section CRC."""

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 1024 * 1024) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._crc = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(
            attachment_count=0,
            channel_count=0,
            channel_message_counts=defaultdict(int),
            chunk_count=0,
            message_count=0,
            metadata_count=0,
            message_start_time=0,
            message_end_time=0,
            schema_count=0,
        )
        self._compressor = zstandard.ZstdCompressor()
        self._reset_chunk()

    # -- output
    def _write(self, data: bytes | memoryview) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._stream.write(data)

    def _tell(self) -> int:
        return self._stream.tell()

    def _record(self, record: object) -> int:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        self._write(data)
        return len(data)

    # -- the open chunk
    def _reset_chunk(self) -> None:
        self._pieces: list[bytes | np.ndarray] = []
        self._count = 0
        self._num_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._index: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}

    def _chunk_record(self, record: object) -> None:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        data = builder.end()
        self._pieces.append(data)
        self._count += len(data)
        if self._count > self._chunk_size:
            self._finalize_chunk()

    def start(self, profile: str, library: str) -> None:
        self._write(MCAP0_MAGIC)
        self._record(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, data=data, encoding=encoding, name=name)
        self._schemas[schema_id] = schema
        self._stats.schema_count += 1
        self._chunk_record(schema)
        return schema_id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict | None = None
    ) -> int:
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels[channel_id] = channel
        self._stats.channel_count += 1
        self._chunk_record(channel)
        return channel_id

    def add_messages(
        self,
        channel_ids: np.ndarray,
        log_time: np.ndarray,
        publish_time: np.ndarray,
        payloads: Rows | Masked,
    ) -> None:
        """Append the messages in this order (channel ids per message)."""
        m = payloads.n if isinstance(payloads, Masked) else len(payloads)
        if m == 0:
            return
        channel = np.broadcast_to(np.asarray(channel_ids, dtype=np.uint16), (m,))
        log_t = np.asarray(log_time, dtype=np.int64).astype(np.uint64)
        pub_t = np.asarray(publish_time, dtype=np.int64).astype(np.uint64)
        head = np.empty(m, dtype=MESSAGE_HEADER)
        head["op"] = Opcode.MESSAGE
        lengths = payloads.lengths() if isinstance(payloads, Masked) else payloads.lengths
        head["len"] = lengths + (MESSAGE_HEADER_SIZE - 9)
        head["channel"] = channel
        head["seq"] = 0
        head["log"] = log_t
        head["pub"] = pub_t
        head_bytes = head.view(np.uint8).reshape(m, -1)
        if isinstance(payloads, Masked):
            records = hstack([Masked(head_bytes), payloads]).rows()
        else:
            records = join([Rows.fixed(head_bytes), payloads])
        self._statistics(channel, log_t)
        ends = np.cumsum(records.lengths)
        i = 0
        while i < m:
            # the first record that takes the chunk past chunk_size closes it (as mcap does)
            over = np.searchsorted(
                ends[i:] - (ends[i - 1] if i else 0), self._chunk_size - self._count, side="right"
            )
            j = min(m, i + int(over) + 1)
            self._append(records, i, j, channel, log_t)
            if self._count > self._chunk_size:
                self._finalize_chunk()
            i = j

    def _append(
        self, records: Rows, i: int, j: int, channel: np.ndarray, log_t: np.ndarray
    ) -> None:
        part = records.slice(i, j)
        offsets = self._count + part.starts()
        ch = channel[i:j]
        lt = log_t[i:j]
        if self._num_messages == 0:
            self._chunk_start = int(lt.min())
        else:
            self._chunk_start = min(self._chunk_start, int(lt.min()))
        self._chunk_end = max(self._chunk_end, int(lt.max()))
        uniq, first = np.unique(ch, return_index=True)
        for cid in uniq[np.argsort(first)].tolist():
            sel = ch == cid
            self._index.setdefault(cid, []).append((lt[sel], offsets[sel]))
        self._pieces.append(part.data)
        self._count += part.nbytes
        self._num_messages += j - i

    def _statistics(self, channel: np.ndarray, log_t: np.ndarray) -> None:
        st = self._stats
        lo, hi = int(log_t.min()), int(log_t.max())
        st.message_start_time = lo if st.message_count == 0 else min(lo, st.message_start_time)
        st.message_end_time = max(hi, st.message_end_time)
        ids, first, counts = np.unique(channel, return_index=True, return_counts=True)
        order = np.argsort(first)  # a channel's count is listed from its first message, as mcap
        for cid, c in zip(ids[order].tolist(), counts[order].tolist(), strict=True):
            st.channel_message_counts[cid] += c
        st.message_count += len(channel)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        payload = Rows(np.array([len(data)]), np.frombuffer(data, dtype=np.uint8))
        self.add_messages(
            np.array([channel_id]), np.array([log_time]), np.array([publish_time]), payload
        )

    def _finalize_chunk(self) -> None:
        if self._num_messages == 0:
            return
        self._stats.chunk_count += 1
        raw = b"".join(p if isinstance(p, bytes) else p.tobytes() for p in self._pieces)
        compressed = self._compressor.compress(raw)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
        start = self._tell()
        length = self._record(chunk)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=length,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(compressed),
            uncompressed_size=chunk.uncompressed_size,
        )
        index_start = self._tell()
        out = []
        at = index_start
        for cid, parts in self._index.items():
            entries = np.empty(sum(len(t) for t, _ in parts), dtype=_INDEX_ENTRY)
            entries["t"] = np.concatenate([t for t, _ in parts])
            entries["off"] = np.concatenate([o for _, o in parts])
            body = entries.tobytes()
            rec = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), cid, len(body)) + body
            index.message_index_offsets[cid] = at
            at += len(rec)
            out.append(rec)
        data = b"".join(out)
        self._write(data)
        index.message_index_length = len(data)
        self._chunk_indexes.append(index)
        self._reset_chunk()

    # -- records outside chunks
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._tell()
        self._stats.metadata_count += 1
        length = self._record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        offset = self._tell()
        self._stats.attachment_count += 1
        att = Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        )
        length = self._record(att)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def flush(self) -> None:
        """Close the open chunk (if it holds a message) and push everything to the stream."""
        self._finalize_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the open chunk, then write the data end, the summary and the footer."""
        self._finalize_chunk()
        self._record(DataEnd(self._crc))
        summary_start = self._tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(opcode, summary_start + start, builder.count - start))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [self._stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for off in offsets:
            off.write(builder)
        summary = builder.end()
        start_field = summary_start if summary else 0
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, start_field, summary_offset_start), crc
        )
        self._stream.write(summary)
        builder = RecordBuilder()
        Footer(start_field, summary_offset_start, crc).write(builder)
        self._stream.write(builder.end())
        self._stream.write(MCAP0_MAGIC)
        self._stream.flush()
