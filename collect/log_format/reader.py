"""Reading a log into columns: :func:`read_log`.

The file is walked once (:mod:`.scanner`); its chunks are checked against their CRCs and decoded
in groups of a few MB, so memory follows the columns, not the file. Within a group, message
offsets come from the chunks' message indexes where those agree with the chunk (else from a walk
of its records), and each channel's messages are decoded field by field across the group
(:mod:`.decode`). What the file lacks or could not give is in :attr:`Log.recovery`.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Metadata, MetadataIndex, Schema
from mcap.writer import MCAP0_MAGIC

from joint_calib.errors import LogError
from joint_calib.files import check_regular_file, parse_json

from .container import MESSAGE_HEADER, MESSAGE_HEADER_SIZE
from .decode import CODECS, CONSTANT_COLUMNS, ChannelDecoder, ShapeError
from .scanner import (
    RECORD_HEADER,
    ChunkRecord,
    MissingCodec,
    Problem,
    RecordError,
    Scanner,
    TopMessage,
    decompress,
    parse_channel,
    parse_schema,
)
from .schema import FORMAT_NAME, FORMAT_VERSION, TOPIC_SCHEMAS, schema_problem

GROUP_BYTES = 16 << 20  # uncompressed bytes decoded together: large enough for numpy to pay off
MAX_CHUNK_BYTES = 256 << 20  # a chunk claiming more is damaged (ours hold 256 KiB, mcap's 1 MiB)
# Decoded records per byte on disk: our zstd chunks of sensor readings shrink 3-6×; a log that
# expands 64× is repeated records (a decompression bomb), whose columns would fill the memory.
MAX_EXPANSION = 64
MIN_DECODED_BUDGET = 64 << 20  # whatever the ratio, a small file may decode to this much
DEFAULT_MAX_DECODED_MB = 4096  # the ceiling on what one log may decode to, overridable:
MAX_DECODED_ENV = "JOINT_CALIB_MAX_DECODED_MB"


def decoded_budget(file_size: int) -> int:
    """How many bytes of records a log of ``file_size`` bytes may decode to: ``MAX_EXPANSION``
    times its size (at least ``MIN_DECODED_BUDGET``), never more than the ceiling, which
    ``$JOINT_CALIB_MAX_DECODED_MB`` sets (default ``DEFAULT_MAX_DECODED_MB``)."""
    raw = os.environ.get(MAX_DECODED_ENV, "")
    try:
        ceiling_mb = float(raw) if raw.strip() else DEFAULT_MAX_DECODED_MB
    except ValueError:
        raise LogError(f"${MAX_DECODED_ENV}={raw[:40]!r}: expected a number of megabytes") from None
    ceiling = int(max(ceiling_mb, 1) * (1 << 20))
    return min(ceiling, max(MAX_EXPANSION * file_size, MIN_DECODED_BUDGET))


_MSG_FIELDS = 22  # channel u16, sequence u32, log time u64, publish time u64


@dataclass
class Stream:
    """One channel as columns: times plus named arrays with the same first dimension."""

    topic: str
    schema: str
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]


@dataclass
class Recovery:
    """How much of a log was readable, and what was wrong with the rest."""

    complete: bool  # the file has its footer (the writer finished it)
    bytes_total: int
    bytes_read: int  # bytes of the records that were read whole and checked
    error: str | None = None  # what stopped or spoiled the read, first; None if intact
    damage: list[str] = field(default_factory=list)  # one line per problem, in file order
    chunks_read: int = 0
    bad_chunks: list[int] = field(default_factory=list)  # byte offsets: failed a check, skipped
    duplicate_chunks: list[int] = field(default_factory=list)  # repeats of earlier ones, ignored
    bytes_skipped: int = 0  # unreadable bytes passed over to reach the next good record
    messages_lost: dict[str, int] = field(default_factory=dict)  # per topic, where known
    metadata_suspect: bool = False  # the data section's CRC failed where the chunks passed

    @property
    def chunks_bad(self) -> int:
        return len(self.bad_chunks)

    @property
    def chunks_duplicate(self) -> int:
        return len(self.duplicate_chunks)

    @property
    def fraction(self) -> float:
        return self.bytes_read / self.bytes_total if self.bytes_total else 0.0

    @property
    def intact(self) -> bool:
        """Finished, and nothing in it found damaged."""
        return self.complete and not self.damage

    def describe(self) -> str:
        """One line for the user: complete, truncated, or damaged and what was lost."""
        if self.intact:
            return "complete"
        parts = []
        if not self.complete:
            parts.append(self.error or "no summary and footer")
        if self.bad_chunks:
            at = ", ".join(str(o) for o in self.bad_chunks[:3])
            more = ", …" if len(self.bad_chunks) > 3 else ""
            parts.append(f"{len(self.bad_chunks)} damaged chunk(s) skipped (at byte {at}{more})")
        if self.duplicate_chunks:
            parts.append(f"{len(self.duplicate_chunks)} repeated chunk(s) ignored")
        if self.bytes_skipped:
            parts.append(f"{self.bytes_skipped} unreadable bytes skipped")
        if self.messages_lost:
            total = sum(self.messages_lost.values())
            per = ", ".join(f"{t} {n}" for t, n in sorted(self.messages_lost.items()))
            parts.append(f"lost {total} messages ({per})")
        elif self.bad_chunks or self.bytes_skipped:
            parts.append("what they held is lost")
        counted = len(self.bad_chunks) + len(self.duplicate_chunks) + bool(self.bytes_skipped)
        if self.complete and len(self.damage) > counted:
            first = next(
                (d for d in self.damage if not d.startswith(("the chunk at", "bytes "))), None
            )
            if first:
                parts.append(first)
        parts.append(f"read {100 * self.fraction:.1f} % of the file")
        return "; ".join(parts)


@dataclass
class Log:
    """A whole log, read into memory as columns. Build with :func:`read_log`."""

    path: Path
    streams: dict[str, Stream]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    recovery: Recovery
    channel_schemas: dict[str, str]

    def stream(self, topic: str) -> Stream:
        """A stream by topic, or a :class:`LogError` naming the missing channel."""
        try:
            return self.streams[topic]
        except KeyError:
            have = ", ".join(sorted(self.streams)) or "none"
            raise LogError(
                f"log has no {topic} channel (channels: {have}); "
                "record it with joint-calib collect",
                path=self.path,
            ) from None

    def meta_json(self, name: str, key: str = "json") -> Any:
        """A metadata entry that holds JSON, decoded (``None`` if absent); one line if damaged."""
        raw = self.metadata.get(name, {}).get(key)
        if raw is None:
            return None
        return parse_json(raw, path=self.path, what=f"metadata {name}.{key}", error=LogError)

    @property
    def rig(self):  # -> joint_calib.rig.Rig
        from joint_calib.rig import rig_from_dict

        data = self.meta_json("rig")
        if data is None:
            raise LogError(
                "log has no 'rig' metadata; it was not written by joint-calib collect",
                path=self.path,
            )
        if not isinstance(data, dict):
            raise LogError(
                "metadata rig.json is not a JSON object; the log is damaged", path=self.path
            )
        return rig_from_dict(data, source=f"{self.path} (rig metadata)")

    @property
    def is_simulated(self) -> bool:
        return "/sim/truth" in self.streams or "sim_truth" in self.metadata

    @property
    def duration_s(self) -> float:
        starts = [s.log_time_ns[0] for s in self.streams.values() if len(s)]
        ends = [s.log_time_ns[-1] for s in self.streams.values() if len(s)]
        return (max(ends) - min(starts)) / 1e9 if starts else 0.0


# ---- the read ---------------------------------------------------------------------------------


@dataclass
class _Parts:
    """What one channel has gathered so far, group by group."""

    log_time: list[np.ndarray] = field(default_factory=list)
    publish_time: list[np.ndarray] = field(default_factory=list)
    columns: list[dict[str, np.ndarray]] = field(default_factory=list)


class _Reader:
    def __init__(
        self, path: Path, fh: Any, size: int, topics: set[str] | None, vectorised: bool
    ) -> None:
        self.path = path
        self.scanner = Scanner(fh, size)
        self.topics = topics
        self.vectorised = vectorised
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.decoders: dict[int, ChannelDecoder | None] = {}
        self.parts: dict[int, _Parts] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.seen_chunks: dict[tuple, int] = {}
        self.problems: list[Problem] = []
        self.chunks_read = 0
        self.orphans: dict[int, int] = {}  # messages on a channel id never defined
        self.read_counts: dict[int, int] = {}  # messages decoded per channel
        self.undecodable: dict[int, int] = {}  # messages per channel that did not decode
        self.group_bytes = GROUP_BYTES
        self.bound: int | None = None  # rows before this log time were given out (windows)
        self.late = 0  # rows that came after the window their time belongs to was given out
        self.outside_chunks = False  # messages outside chunks: no index says when they are
        self.found_chunks: set[tuple[int, int, int, int]] = set()  # every chunk met, good or not
        self.found_offsets: set[int] = set()
        self._buf = np.empty(0, dtype=np.uint8)
        self.file_size = size
        self.budget = decoded_budget(size)
        self.decoded = 0  # bytes of records decompressed so far
        if self.scanner.summary is not None:
            for s in self.scanner.summary.schemas.values():
                self.schemas.setdefault(s.id, s)
            for c in self.scanner.summary.channels.values():
                self._add_channel(c)

    # -- definitions
    def _add_channel(self, ch: Channel) -> None:
        known = self.channels.get(ch.id)
        if known is not None:
            return
        self.channels[ch.id] = ch

    def _decoder(self, cid: int) -> ChannelDecoder | None:
        if cid in self.decoders:
            return self.decoders[cid]
        ch = self.channels[cid]
        dec: ChannelDecoder | None = None
        if self.topics is None or ch.topic in self.topics:
            schema = self.schemas.get(ch.schema_id)
            sname = schema.name if schema is not None else ""
            problem = schema_problem(
                ch.topic,
                ch.message_encoding,
                sname,
                schema.encoding if schema is not None else "",
                schema.data if schema is not None else b"",
            )
            if problem:
                raise LogError(
                    f"channel {ch.topic} {problem}; this is not a joint-calib log channel",
                    path=self.path,
                )
            codec = CODECS.get(sname)
            dec = ChannelDecoder(codec, vectorised=self.vectorised) if codec is not None else None
            self.parts.setdefault(cid, _Parts())
        self.decoders[cid] = dec
        return dec

    # -- the walk
    def run(self) -> None:
        for _ in self.walk():
            pass

    def walk(self, flush: Callable[[ChunkRecord], bool] | None = None) -> Iterator[None]:
        """Read the file's records in order, decoding chunks group by group into :attr:`parts`;
        yields after each group. ``flush(chunk)``, asked of every chunk met, ends a group early
        (a time window is due)."""
        group: list[tuple[ChunkRecord | None, bytes]] = []
        size = 0
        top: list[bytes] = []
        for item in self.scanner.records():
            if isinstance(item, ChunkRecord):
                due = flush is not None and flush(item)
                data = self._open_chunk(item)
                if data is not None:
                    group.append((item, data))
                    size += len(data)
                if group and (size >= self.group_bytes or due):
                    self._group(group)
                    group, size = [], 0
                    yield
            elif isinstance(item, TopMessage):
                self.outside_chunks = True
                self._spend(len(item.record))
                top.append(item.record)
                if len(top) >= 4096:
                    group.append((None, b"".join(top)))
                    top = []
            elif isinstance(item, Schema):
                self.schemas.setdefault(item.id, item)
            elif isinstance(item, Channel):
                self._add_channel(item)
            elif isinstance(item, Metadata):
                self.metadata[item.name] = dict(item.metadata)
            elif isinstance(item, Attachment):
                self.attachments[item.name] = bytes(item.data)
        if top:
            group.append((None, b"".join(top)))
        if group:
            self._group(group)
            yield

    def _open_chunk(self, chunk: ChunkRecord) -> bytes | None:
        """The chunk's records if it is whole and new; else None, with the reason noted."""
        lost = chunk.messages_indexed() or None
        self.found_chunks.add((chunk.start_time, chunk.end_time, chunk.uncompressed_size,
                               len(chunk.data)))  # fmt: skip
        self.found_offsets.add(chunk.offset)
        if chunk.uncompressed_size > self.budget - self.decoded:
            self._spend(chunk.uncompressed_size)  # refused before it is decompressed
        try:
            data = decompress(chunk, MAX_CHUNK_BYTES)
        except MissingCodec as exc:
            raise LogError(str(exc), path=self.path) from None
        except ValueError as exc:
            self.problems.append(
                Problem(
                    chunk.offset,
                    "chunk",
                    f"the chunk at byte {chunk.offset} does not decompress ({exc}); skipped",
                    nbytes=chunk.length,
                    lost=lost,
                )
            )
            return None
        if chunk.crc != 0:
            import zlib

            if zlib.crc32(data) != chunk.crc:
                self.problems.append(
                    Problem(
                        chunk.offset,
                        "crc",
                        f"the chunk at byte {chunk.offset} fails its CRC; skipped",
                        nbytes=chunk.length,
                        lost=lost,
                    )
                )
                return None
        key = chunk.key()
        first = self.seen_chunks.get(key)
        if first is not None:
            self.problems.append(
                Problem(
                    chunk.offset,
                    "duplicate",
                    f"the chunk at byte {chunk.offset} repeats the one at byte {first}; ignored",
                )
            )
            return None
        self.seen_chunks[key] = chunk.offset
        self.chunks_read += 1
        self._spend(len(data))
        return data

    def _spend(self, nbytes: int) -> None:
        """Count decoded bytes against :func:`decoded_budget`: one line, before the columns of a
        decompression bomb fill the memory."""
        self.decoded += nbytes
        if self.decoded > self.budget:
            raise LogError(
                f"decodes to more than {self.budget >> 20} MB of records from "
                f"{self.file_size / (1 << 20):.1f} MB on disk (at most {MAX_EXPANSION}× its size, "
                f"ceiling ${MAX_DECODED_ENV}); repeated records, not a recording: refused (raise "
                f"${MAX_DECODED_ENV} if it is a real log)",
                path=self.path,
            )

    # -- a group of chunks
    def _group(self, group: list[tuple[ChunkRecord | None, bytes]]) -> None:
        total = sum(len(d) for _, d in group)
        if self._buf.size < total:
            self._buf = np.empty(max(total, 2 * self._buf.size), dtype=np.uint8)
        buf = self._buf
        spans = []
        base = 0
        for chunk, data in group:
            n = len(data)
            buf[base : base + n] = np.frombuffer(data, dtype=np.uint8)
            spans.append((base, n, chunk))
            base += n
        at, head = self._message_offsets(buf, spans)
        if at.size == 0:
            return
        length = head["len"].astype(np.int64)
        chan = head["channel"].astype(np.int64)
        log_t = head["log"].astype(np.int64)
        pub_t = head["pub"].astype(np.int64)
        pay_start = at + RECORD_HEADER + _MSG_FIELDS
        pay_end = at + RECORD_HEADER + length
        order = np.argsort(chan, kind="stable")
        bounds = np.flatnonzero(np.diff(chan[order])) + 1
        for sel in np.split(order, bounds):
            cid = int(chan[sel[0]])
            if cid not in self.channels:
                self.orphans[cid] = self.orphans.get(cid, 0) + sel.size
                continue
            dec = self._decoder(cid)
            if cid not in self.parts:
                continue  # a channel the caller did not ask for
            parts = self.parts[cid]
            cols: dict[str, np.ndarray] = {}
            keep = None
            if dec is not None:
                try:
                    res = dec.decode(buf, pay_start[sel], pay_end[sel])
                except ShapeError as exc:
                    topic = self.channels[cid].topic
                    raise LogError(
                        f"channel {topic}: the message at log time {int(log_t[sel][exc.row])} ns "
                        f"{exc}; this is not a joint-calib log channel",
                        path=self.path,
                    ) from None
                cols, keep = res.columns, res.keep
                if not keep.all():
                    self.undecodable[cid] = self.undecodable.get(cid, 0) + int((~keep).sum())
            lt, pt = log_t[sel], pub_t[sel]
            if keep is not None and not keep.all():
                lt, pt = lt[keep], pt[keep]
            parts.log_time.append(lt)
            parts.publish_time.append(pt)
            parts.columns.append(cols)

    def _message_offsets(
        self, buf: np.ndarray, spans: list[tuple[int, int, ChunkRecord | None]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where each Message record of the group starts, in file order, and its header.

        A chunk's message index is a hint: its offsets are taken when every one holds a Message
        record of that channel and the records tile the chunk (with only Schema and Channel
        records between them); otherwise the chunk's records are walked one by one.
        """
        offs, cids, which = [], [], []
        walked: dict[int, np.ndarray] = {}
        for k, (base, n, chunk) in enumerate(spans):
            if chunk is None or not chunk.indexes:
                walked[k] = self._walk(buf, base, n, chunk)
                continue
            for channel_id, entries in chunk.indexes.items():
                offs.append(entries[:, 1].astype(np.int64) + base)
                cids.append(np.full(len(entries), channel_id, dtype=np.int64))
                which.append(np.full(len(entries), k, dtype=np.int64))
        if offs:
            at = np.concatenate(offs)
            cid = np.concatenate(cids)
            chunk_no = np.concatenate(which)
            order = np.argsort(at, kind="stable")
            at, cid, chunk_no = at[order], cid[order], chunk_no[order]
            lo = np.array([s[0] for s in spans], dtype=np.int64)[chunk_no]
            hi = lo + np.array([s[1] for s in spans], dtype=np.int64)[chunk_no]
            fits = (at >= lo) & (at + MESSAGE_HEADER_SIZE <= hi)
            bad_chunks = set(np.unique(chunk_no[~fits]).tolist())
            head = np.zeros(at.size, dtype=MESSAGE_HEADER)
            head[fits] = _headers(buf, at[fits])
            end = at + RECORD_HEADER + head["len"].astype(np.int64)
            wrong = (
                ~fits
                | (head["op"] != Opcode.MESSAGE)
                | (head["len"] < _MSG_FIELDS)
                | (end > hi)
                | (head["channel"] != cid)
            )
            bad_chunks |= set(np.unique(chunk_no[wrong]).tolist())
            # what lies between consecutive messages of a chunk must be Schema/Channel records
            nxt = np.concatenate((at[1:], [0]))
            last = np.concatenate((chunk_no[1:] != chunk_no[:-1], [True]))
            nxt[last] = hi[last]
            gap = np.flatnonzero(end != nxt)
            first = np.concatenate(([True], chunk_no[1:] != chunk_no[:-1]))
            lead = np.flatnonzero(first & (at > lo))
            for a, b, k in [(lo[i], at[i], chunk_no[i]) for i in lead.tolist()] + [
                (end[i], nxt[i], chunk_no[i]) for i in gap.tolist()
            ]:
                if int(k) not in bad_chunks and not self._definitions(buf, int(a), int(b)):
                    bad_chunks.add(int(k))
            indexed = {k for k in range(len(spans)) if k not in walked}
            for k in bad_chunks:
                base, n, chunk = spans[k]
                walked[k] = self._walk(buf, base, n, chunk)
            keep = ~np.isin(chunk_no, list(bad_chunks)) if bad_chunks else np.ones(at.size, bool)
            at, head = at[keep], head[keep]
            indexed -= bad_chunks
        else:
            at, head = np.zeros(0, np.int64), np.zeros(0, dtype=MESSAGE_HEADER)
        if walked:
            extra = np.concatenate(list(walked.values()))
            at = np.concatenate((at, extra))
            head = np.concatenate((head, _headers(buf, extra)))
            order = np.argsort(at, kind="stable")
            at, head = at[order], head[order]
        return at, head

    def _definitions(self, buf: np.ndarray, a: int, b: int) -> bool:
        """Read the Schema/Channel records filling ``buf[a:b]`` exactly; False if it holds
        anything else (a message the index does not list, overlapping records)."""
        raw = buf.data
        p = a
        while p < b:
            if p + RECORD_HEADER > b:
                return False
            op, ln = struct.unpack_from("<BQ", raw, p)
            q = p + RECORD_HEADER + ln
            if q > b or op == Opcode.MESSAGE:
                return False
            if not self._inner_record(op, bytes(raw[p + RECORD_HEADER : q])):
                return False
            p = q
        return True

    def _walk(self, buf: np.ndarray, base: int, n: int, chunk: ChunkRecord | None) -> np.ndarray:
        """Every record of a chunk, one by one (a chunk without a usable message index)."""
        raw = buf.data[base : base + n]
        out: list[int] = []
        p = 0
        while p < n:
            if p + RECORD_HEADER > n:
                break
            op, length = struct.unpack_from("<BQ", raw, p)
            end = p + RECORD_HEADER + length
            if end > n or (op == Opcode.MESSAGE and length < _MSG_FIELDS):
                break
            if op == Opcode.MESSAGE:
                out.append(p)
            else:
                self._inner_record(op, bytes(raw[p + RECORD_HEADER : end]))
            p = end
        if p != n and chunk is not None:
            self.problems.append(
                Problem(
                    chunk.offset,
                    "inner",
                    f"the chunk at byte {chunk.offset} holds a broken "
                    f"record at its byte {p}; its remaining {n - p} bytes skipped",
                )
            )
        return base + np.asarray(out, dtype=np.int64)

    def _inner_record(self, op: int, body: bytes) -> bool:
        try:
            if op == Opcode.SCHEMA:
                s = parse_schema(body)
                self.schemas.setdefault(s.id, s)
                return True
            if op == Opcode.CHANNEL:
                self._add_channel(parse_channel(body))
                return True
        except RecordError:
            return False
        return False

    # -- the result
    def _selected(self) -> list[tuple[str, int, str]]:
        """The decoded channels as (topic, channel id, schema name), one per topic."""
        out: list[tuple[str, int, str]] = []
        by_topic: dict[str, int] = {}
        for cid, ch in self.channels.items():
            if self.topics is not None and ch.topic not in self.topics:
                continue
            if ch.topic in by_topic:
                if ch.topic in TOPIC_SCHEMAS:
                    raise LogError(
                        f"two channels carry {ch.topic} (ids {by_topic[ch.topic]} and {cid}); "
                        "a joint-calib log has one per topic",
                        path=self.path,
                    )
                continue
            by_topic[ch.topic] = cid
            self._decoder(cid)
            schema = self.schemas.get(ch.schema_id)
            out.append((ch.topic, cid, schema.name if schema else ""))
        return out

    def channel_schemas(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for ch in self.channels.values():
            schema = self.schemas.get(ch.schema_id)
            out.setdefault(ch.topic, schema.name if schema else "")
        return out

    def take(self, bound: int | None = None) -> dict[str, Stream]:
        """The rows decoded so far with a log time before ``bound`` (all of them when None), one
        stream per channel that has any, each in log-time order; later rows stay for the next
        call. Rows that sort before an earlier call's bound (a chunk that starts before the
        summary's index says) come in this call, counted in :attr:`late`."""
        streams: dict[str, Stream] = {}
        for topic, cid, sname in self._selected():
            dec = self.decoders.get(cid)
            parts = self.parts.get(cid)
            if parts is None or not parts.log_time:
                continue
            log_t = _cat(parts.log_time, np.int64)
            pub_t = _cat(parts.publish_time, np.int64)
            columns: dict[str, np.ndarray] = {}
            if dec is not None:
                columns = _join_columns(parts.columns, dec)
            if log_t.size > 1 and bool(np.any(log_t[1:] < log_t[:-1])):
                order = np.argsort(log_t, kind="stable")
                log_t, pub_t = log_t[order], pub_t[order]
                columns = {
                    k: (v if k in CONSTANT_COLUMNS else v[order]) for k, v in columns.items()
                }
            rest = _Parts()
            if bound is not None:
                n = int(np.searchsorted(log_t, bound, side="left"))
                if n < log_t.size:  # copies: a view would keep the whole group's arrays alive
                    rest.log_time.append(log_t[n:].copy())
                    rest.publish_time.append(pub_t[n:].copy())
                    rest.columns.append(
                        {k: v[n:].copy() for k, v in columns.items() if k not in CONSTANT_COLUMNS}
                    )
                log_t, pub_t = log_t[:n], pub_t[:n]
                columns = {k: (v if k in CONSTANT_COLUMNS else v[:n]) for k, v in columns.items()}
            self.parts[cid] = rest
            if self.bound is not None:
                self.late += int(np.searchsorted(log_t, self.bound, side="left"))
            if log_t.size == 0:
                continue
            self.read_counts[cid] = self.read_counts.get(cid, 0) + log_t.size
            streams[topic] = Stream(topic, sname, log_t, pub_t, columns)
        if bound is not None:
            self.bound = bound if self.bound is None else max(self.bound, bound)
        return streams

    def streams(self, taken: dict[str, Stream] | None = None) -> dict[str, Stream]:
        """Every decoded channel: what :meth:`take` has left (an empty stream for a channel
        without rows); one line for a channel none of whose messages decode."""
        rows = self.take(None) if taken is None else taken
        streams: dict[str, Stream] = {}
        for topic, cid, sname in self._selected():
            dec = self.decoders.get(cid)
            undecodable = self.undecodable.get(cid, 0)
            if undecodable and not self.read_counts.get(cid):
                raise LogError(
                    f"channel {topic}: none of its {undecodable} messages decode as "
                    f"{sname}; this is not a joint-calib log channel",
                    path=self.path,
                )
            if undecodable:
                self.problems.append(
                    Problem(
                        0,
                        "record",
                        f"{undecodable} messages on {topic} do not decode as {sname}; skipped",
                    )
                )
            got = rows.get(topic)
            if got is None:
                empty = np.zeros(0, np.int64)
                columns = _join_columns([], dec) if dec is not None else {}
                got = Stream(topic, sname, empty, empty.copy(), columns)
            streams[topic] = got
            self.read_counts.setdefault(cid, 0)
        return streams


def _headers(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The Message record headers at ``at`` (each whole within ``buf``), as a structured array."""
    rows = np.lib.stride_tricks.sliding_window_view(buf, MESSAGE_HEADER_SIZE)[at]
    return rows.view(MESSAGE_HEADER).reshape(-1)


def _cat(parts: list[np.ndarray], dtype: Any) -> np.ndarray:
    if not parts:
        return np.zeros(0, dtype=dtype)
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def _join_columns(parts: list[dict[str, np.ndarray]], dec: ChannelDecoder) -> dict[str, np.ndarray]:
    constants = dec.empty_constants()
    parts = [p for p in parts if p]
    if not parts:
        empty = dec.codec.slow([], dec.width or 0)
        return {**empty, **constants}
    out = {k: _cat([p[k] for p in parts], parts[0][k].dtype) for k in parts[0]}
    return {**out, **constants}


def read_log(
    path: str | Path,
    topics: Iterable[str] | None = None,
    *,
    require: Iterable[str] = (),
    vectorised: bool = True,
) -> Log:
    """Read a log into columns. Truncated or damaged logs are read as far as they can be, and
    :attr:`Log.recovery` says what was lost.

    ``topics`` limits decoding to those channels (faster); ``require`` names channels that must be
    present, else a one-line :class:`LogError`. ``vectorised=False`` decodes every message with
    protobuf one at a time (the reference the vectorised path is tested against).
    """
    path = check_regular_file(path, what="log file (.mcap)", error=LogError)
    with open(path, "rb") as fh:
        _check_magic(fh, path)
        size = fh.seek(0, 2)
        reader = _Reader(path, fh, size, set(topics) if topics is not None else None, vectorised)
        reader.run()
        reader.scanner.find_moved_summary()
        streams = reader.streams()
    log = _finish(reader, size, streams, path)
    for topic in require:
        log.stream(topic)
    return log


# ---- the read in time windows ------------------------------------------------------------------

WINDOW_S = 60.0  # log seconds a window holds by default (viz's memory against its speed)


@dataclass
class Window:
    """Every decoded message of a log with a log time in ``[start_ns, end_ns)``, as streams: the
    channels with a row there; the last window holds every decoded channel (empty where it has
    no row left), as :func:`read_log` lists them. ``None`` bounds are open: the first window
    starts with the log, the last one ends with it."""

    start_ns: int | None
    end_ns: int | None
    streams: dict[str, Stream]
    last: bool = False


class LogWindows:
    """A log read in windows of log time: ``for window in LogWindows(path): ...``, then
    :attr:`log` is the :class:`Log` without its rows (its ``streams`` empty): metadata,
    attachments, :class:`Recovery` and the channels' schemas, as :func:`read_log` gives them.

    Memory holds one window's rows and the chunks that reach into the next one, not the log.
    The windows partition the log: each row comes in exactly one, in log-time order, and the
    windows of a channel, concatenated, are what :func:`read_log` reads (same rows, same order,
    same checks: damage recovery, :func:`decoded_budget`). A window is due when the summary's
    chunk index says that no chunk still to come starts before its end; a file without a
    usable summary and chunk index, or with a chunk the index does not list, is held and given
    whole in the last window. :attr:`metadata` is the file's metadata before the first window
    (through the summary's metadata index; else from the walk, when the log comes whole).
    """

    def __init__(
        self,
        path: str | Path,
        topics: Iterable[str] | None = None,
        *,
        window_s: float = WINDOW_S,
        vectorised: bool = True,
    ) -> None:
        self.path = check_regular_file(path, what="log file (.mcap)", error=LogError)
        self.window_ns = max(1, int(window_s * 1e9))
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed when the windows end
        try:
            _check_magic(self._fh, self.path)
            self.size = self._fh.seek(0, 2)
            self._reader = _Reader(
                self.path, self._fh, self.size, set(topics) if topics is not None else None,
                vectorised,
            )  # fmt: skip
            self._plan = self._chunk_plan()
            indexed = self._indexed_metadata() if self._plan is not None else None
            if indexed is None:
                self._plan = None
            self.metadata: dict[str, dict[str, str]] = indexed or {}
            _check_version(self.metadata, self.path)
        except BaseException:
            self._fh.close()
            raise
        self.log: Log | None = None

    @property
    def windowed(self) -> bool:
        """Whether windows come before the end (else the log comes whole, in the last one)."""
        return self._plan is not None

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages per topic as the summary's statistics count them (empty without them)."""
        sc = self._reader.scanner
        stats = sc.summary.statistics if sc.summary is not None else None
        if stats is None:
            return {}
        out: dict[str, int] = {}
        for cid, n in stats.channel_message_counts.items():
            ch = self._reader.channels.get(cid)
            if ch is not None:
                out[ch.topic] = out.get(ch.topic, 0) + n
        return out

    @property
    def channel_schemas(self) -> dict[str, str]:
        """Each channel's schema name, as far as the file has defined them (the summary's
        channels before the first window, all of them after the last)."""
        return self._reader.channel_schemas()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> LogWindows:
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()

    def _chunk_plan(self) -> tuple[np.ndarray, np.ndarray, dict[int, tuple]] | None:
        """The summary's chunks as (offsets, the earliest start at or after each, keys)."""
        sc = self._reader.scanner
        if sc.summary is None or not sc.summary.chunks or sc.summary.statistics is None:
            return None
        chunks = sc.summary.chunks  # in file order
        offsets = np.array([c.offset for c in chunks], dtype=np.int64)
        starts = np.array([c.start_time for c in chunks], dtype=np.int64)
        later = np.minimum.accumulate(starts[::-1])[::-1]
        later = np.concatenate((later, [np.iinfo(np.int64).max]))
        return offsets, later, {c.offset: c.key() for c in chunks}

    def _indexed_metadata(self) -> dict[str, dict[str, str]] | None:
        """The metadata records the summary's metadata index points to (None if any of them
        cannot be read: then the log comes whole, metadata from the walk)."""
        sc = self._reader.scanner
        assert sc.footer is not None
        start, end = sc.footer.summary_start, sc.footer.offset
        raw = sc._read(start, end - start)
        out: dict[str, dict[str, str]] = {}
        indexed = 0
        p = 0
        try:
            while p + RECORD_HEADER <= len(raw):
                op, length = struct.unpack_from("<BQ", raw, p)
                body = raw[p + RECORD_HEADER : p + RECORD_HEADER + length]
                p += RECORD_HEADER + length
                if op != Opcode.METADATA_INDEX:
                    continue
                indexed += 1
                index = MetadataIndex.read(ReadDataStream(io.BytesIO(body)))
                record = sc._read(index.offset, index.length)
                rop, rlen = struct.unpack_from("<BQ", record, 0)
                if rop != Opcode.METADATA or RECORD_HEADER + rlen != len(record):
                    return None
                meta = Metadata.read(ReadDataStream(io.BytesIO(record[RECORD_HEADER:])))
                out[meta.name] = dict(meta.metadata)
        except Exception:  # noqa: BLE001 - struct and mcap errors on a damaged index
            return None
        stats = sc.summary.statistics if sc.summary is not None else None
        if stats is None or stats.metadata_count != indexed:
            return None  # a writer that does not index its metadata
        return out

    def _due(self, chunk: ChunkRecord) -> bool:
        """Whether a window ends before ``chunk``: no chunk from it on starts before the next
        window's end. A chunk the summary does not list holds every row to the end."""
        plan = self._plan
        if plan is None:
            return False
        offsets, later, keys = plan
        found = (chunk.start_time, chunk.end_time, chunk.uncompressed_size, len(chunk.data))
        if keys.get(chunk.offset) != found or self._reader.outside_chunks:
            self._plan = None
            return False
        k = int(np.searchsorted(offsets, chunk.offset, side="right"))
        return int(later[k]) >= self._next_end()

    def _next_end(self) -> int:
        r = self._reader
        if r.bound is not None:
            return r.bound + self.window_ns
        assert self._plan is not None
        return int(self._plan[1][0]) + self.window_ns

    def _watermark(self) -> int | None:
        """The log time before which every row has been decoded, after the last group."""
        plan = self._plan
        if plan is None or self._reader.outside_chunks:
            return None
        offsets, later, _ = plan
        k = int(np.searchsorted(offsets, self._last, side="right"))
        return int(later[k])

    def __iter__(self) -> Iterator[Window]:
        r = self._reader
        self._last = -1
        start: int | None = None

        def flush(chunk: ChunkRecord) -> bool:
            self._last = chunk.offset  # a group decoded now ends with this chunk
            return self._due(chunk)

        try:
            for _ in r.walk(flush):
                mark = self._watermark()
                if mark is not None and mark >= self._next_end():
                    streams = r.take(mark)
                    yield Window(start, mark, streams)
                    start = mark
                    del streams
            r.scanner.find_moved_summary()
            streams = r.streams(r.take(None))
            self.log = _finish(r, self.size, {}, self.path)
            yield Window(start, None, streams, last=True)
        finally:
            self._fh.close()


def _check_magic(fh: Any, path: Path) -> None:
    head = fh.read(len(MCAP0_MAGIC))
    if len(head) == 0:
        raise LogError("file is empty; expected an MCAP log from joint-calib collect", path=path)
    if head != MCAP0_MAGIC:
        raise LogError(
            "not an MCAP file (bad magic); expected a log from joint-calib collect", path=path
        )


def _check_version(metadata: dict[str, dict[str, str]], path: Path) -> None:
    fmt = metadata.get("format", {})
    if fmt and fmt.get("name") == FORMAT_NAME and fmt.get("version") != FORMAT_VERSION:
        raise LogError(
            f"log format version {fmt.get('version')} is not supported (this joint-calib reads "
            f"{FORMAT_VERSION}); upgrade joint-calib",
            path=path,
        )


def _finish(reader: _Reader, size: int, streams: dict[str, Stream], path: Path) -> Log:
    """The :class:`Log` of a finished walk, with the checks every read ends with."""
    rec = _recovery(reader, size)
    if not reader.channels and not rec.complete and reader.scanner.bytes_good <= 8 + 64:
        raise LogError(
            "MCAP file holds no complete record; it was cut off before any data", path=path
        )
    _check_version(reader.metadata, path)
    return Log(path, streams, reader.metadata, reader.attachments, rec, reader.channel_schemas())


def _recovery(reader: _Reader, size: int) -> Recovery:
    sc = reader.scanner
    problems = sorted(sc.problems + reader.problems, key=lambda p: p.offset)
    topic = {cid: ch.topic for cid, ch in reader.channels.items()}
    complete = sc.footer is not None  # the writer finished the file
    lines = []
    for p in problems:
        text = p.text
        if p.lost:
            per = ", ".join(
                f"{topic.get(c, f'channel {c}')} {k}" for c, k in sorted(p.lost.items())
            )
            text += f" ({sum(p.lost.values())} messages: {per})"
        lines.append(text)
    skipped = sum(p.nbytes for p in problems if p.kind == "skipped")
    if complete and sc.truncated_at is not None:
        lines.append(
            f"bytes {sc.truncated_at}–{sc.limit} unreadable (a record runs past the data "
            "section); skipped"
        )
        skipped += sc.limit - sc.truncated_at
    if reader.late:
        lines.append(
            f"{reader.late} messages lie in a chunk that starts before the time the summary's "
            "index gives it; they were given after the time window they belong to"
        )
    if reader.orphans:
        n = sum(reader.orphans.values())
        lines.append(f"{n} messages on channels the file never defines skipped")
    if sc.summary is not None and sc.summary.chunks:
        # by content; by position too where the data section kept its length (a chunk whose
        # header fields were damaged still sits where the index says)
        offsets = reader.found_offsets if sc.summary_moved is None else set()
        missing = [
            c
            for c in sc.summary.chunks
            if c.key() not in reader.found_chunks and c.offset not in offsets
        ]
        if missing:
            lines.append(
                f"{len(missing)} chunk(s) the summary's index lists are not in the file (the "
                f"first at byte {missing[0].offset}, {missing[0].length} bytes)"
            )
    if sc.summary_moved is not None:
        was, now = sc.summary_moved
        lines.append(
            f"the footer points to byte {was} for the summary, which is at byte {now}: the data "
            "section changed length"
        )
    elif sc.summary_problem:
        lines.append(f"{sc.summary_problem}; the data section was read record by record")
    bad = [p for p in problems if p.kind in ("crc", "chunk")]
    if sc.crc_ok is False and not bad:
        lines.append(
            "the data section fails its CRC although every chunk's content passed its own: bytes "
            "no other check covers (metadata, an index, a chunk's header fields or the file "
            "header) are damaged"
        )
    # what was lost, exactly, where the summary's statistics tell
    lost: dict[str, int] = {}
    stats = sc.summary.statistics if sc.summary is not None else None
    if stats is not None:
        for cid, want in stats.channel_message_counts.items():
            name = topic.get(cid)
            if name is None or (reader.topics is not None and name not in reader.topics):
                continue
            got = reader.read_counts.get(cid)
            if got is not None and want > got:
                lost[name] = want - got
    truncated = None
    if not complete:
        if sc.truncated_at is not None:
            truncated = (
                f"truncated: the file ends at byte {size} inside a record that starts at byte "
                f"{sc.truncated_at} (cut off, as a crash leaves it); read up to its last "
                "complete chunk"
            )
        elif sc.data_end is not None:
            truncated = (
                f"the summary and footer after byte {sc.data_end} are damaged or missing; the "
                "data section before them was read whole"
            )
        else:
            truncated = (
                f"truncated: the file ends at byte {size} without its summary and footer (the "
                "writer was stopped between two chunks)"
            )
    bytes_read = sc.bytes_good - sum(p.nbytes for p in bad)
    if complete:
        bytes_read += size - (sc.data_end or sc.limit)
    return Recovery(
        complete=complete,
        bytes_total=size,
        bytes_read=min(size, bytes_read),
        error=truncated or (lines[0] if lines else None),
        damage=lines,
        chunks_read=reader.chunks_read,
        bad_chunks=[p.offset for p in bad],
        duplicate_chunks=[p.offset for p in problems if p.kind == "duplicate"],
        bytes_skipped=skipped,
        messages_lost=lost,
        metadata_suspect=sc.crc_ok is False,
    )
