"""Ways to damage an MCAP log, and foreign MCAPs that only look like ours.

Every mutator takes the pristine file's bytes and a ``numpy.random.Generator`` and returns a
:class:`Mutant`: the damaged bytes and one line saying what was done, so a failing case can be
replayed and understood. They know the file's layout only through its top-level records
(:func:`records`), the way damage on a disk or in a copy would hit it: a flipped byte, a lost
run of bytes, a cut, a chunk twice or missing, a broken opcode, CRC or length field, a channel
that is not ours spliced in.

``foreign_logs()`` are whole MCAP files written with ``mcap``'s own writer that a joint-calib
reader must refuse with one line (or, for channels it does not know, read as times only).

Use them for a longer campaign: ``python -m tests.fuzz.campaign probe_log_reader --inputs 5000``.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Schema
from mcap.writer import Writer
from mcap_protobuf.schema import build_file_descriptor_set

from joint_calib.collect.log_format import MagneticReading, TrackerState

MAGIC = 8
HEADER = 9


@dataclass
class Mutant:
    data: bytes
    kind: str
    detail: str
    refuse: bool = False  # a reader must refuse it (a foreign file that is not ours)
    extra_topics: tuple[str, ...] = ()  # channels the mutation added (read as times only)


@dataclass
class Record:
    offset: int
    opcode: int
    length: int  # of the body

    @property
    def end(self) -> int:
        return self.offset + HEADER + self.length


def records(data: bytes) -> list[Record]:
    """The top-level records of a well-formed (possibly truncated) MCAP file, summary included."""
    out = []
    p = MAGIC
    while p + HEADER <= len(data):
        op, length = struct.unpack_from("<BQ", data, p)
        if p + HEADER + length > len(data):
            break
        out.append(Record(p, op, length))
        if op == Opcode.FOOTER:
            break
        p += HEADER + length
    return out


def _chunks(data: bytes) -> list[Record]:
    return [r for r in records(data) if r.opcode == Opcode.CHUNK]


def _with_indexes(data: bytes, chunk: Record) -> tuple[int, int]:
    """The byte span of a chunk and the message indexes that follow it."""
    end = chunk.end
    for r in records(data):
        if r.offset == end and r.opcode == Opcode.MESSAGE_INDEX:
            end = r.end
    return chunk.offset, end


def _pick(rng: np.random.Generator, items: list) -> object:
    return items[int(rng.integers(len(items)))]


# ---- damage ------------------------------------------------------------------------------------


def flip_bytes(data: bytes, rng: np.random.Generator) -> Mutant:
    buf = bytearray(data)
    k = int(rng.integers(1, 9))
    at = sorted(int(x) for x in rng.integers(0, len(buf), k))
    for a in at:
        buf[a] ^= int(rng.integers(1, 256))
    return Mutant(bytes(buf), "flip_bytes", f"{k} bytes flipped at {at}")


def flip_in_chunk(data: bytes, rng: np.random.Generator) -> Mutant:
    c = _pick(rng, _chunks(data))
    at = int(rng.integers(c.offset + HEADER + 40, c.end))
    buf = bytearray(data)
    buf[at] ^= 1 << int(rng.integers(8))
    return Mutant(bytes(buf), "flip_in_chunk", f"one bit at byte {at}, in the chunk at {c.offset}")


def truncate(data: bytes, rng: np.random.Generator) -> Mutant:
    cut = int(rng.integers(0, len(data)))
    return Mutant(data[:cut], "truncate", f"cut at byte {cut} of {len(data)}")


def zero_run(data: bytes, rng: np.random.Generator) -> Mutant:
    n = int(rng.choice([16, 512, 4096, 65536]))
    a = int(rng.integers(MAGIC, max(MAGIC + 1, len(data) - n)))
    buf = bytearray(data)
    buf[a : a + n] = bytes(min(n, len(buf) - a))
    return Mutant(bytes(buf), "zero_run", f"{n} bytes zeroed at {a} (a lost sector)")


def duplicate_chunk(data: bytes, rng: np.random.Generator) -> Mutant:
    c = _pick(rng, _chunks(data))
    a, b = _with_indexes(data, c)
    where = int(rng.choice([0, 1]))
    if where == 0:  # right after itself
        out = data[:b] + data[a:b] + data[b:]
        detail = f"the chunk at {a} repeated right after itself"
    else:  # after another chunk
        d = _pick(rng, _chunks(data))
        _, e = _with_indexes(data, d)
        out = data[:e] + data[a:b] + data[e:]
        detail = f"the chunk at {a} repeated after the chunk at {d.offset}"
    return Mutant(out, "duplicate_chunk", detail)


def remove_chunk(data: bytes, rng: np.random.Generator) -> Mutant:
    c = _pick(rng, _chunks(data))
    a, b = _with_indexes(data, c)
    return Mutant(data[:a] + data[b:], "remove_chunk", f"the chunk at {a} and its indexes removed")


def swap_chunks(data: bytes, rng: np.random.Generator) -> Mutant:
    cs = _chunks(data)
    if len(cs) < 2:
        return flip_bytes(data, rng)
    i = int(rng.integers(len(cs) - 1))
    a1, b1 = _with_indexes(data, cs[i])
    a2, b2 = _with_indexes(data, cs[i + 1])
    if b1 != a2:
        return flip_bytes(data, rng)
    out = data[:a1] + data[a2:b2] + data[a1:b1] + data[b2:]
    return Mutant(out, "swap_chunks", f"chunks at {a1} and {a2} swapped")


def flip_opcode(data: bytes, rng: np.random.Generator) -> Mutant:
    r = _pick(rng, records(data))
    new = int(rng.integers(0, 256))
    if new == r.opcode:
        new ^= 0x40
    buf = bytearray(data)
    buf[r.offset] = new
    return Mutant(
        bytes(buf),
        "flip_opcode",
        f"opcode of the record at {r.offset}: 0x{r.opcode:02x} → 0x{new:02x}",
    )


def damage_crc(data: bytes, rng: np.random.Generator) -> Mutant:
    c = _pick(rng, _chunks(data))
    at = c.offset + HEADER + 24  # start, end, uncompressed size, then the CRC
    buf = bytearray(data)
    buf[at + int(rng.integers(4))] ^= int(rng.integers(1, 256))
    return Mutant(bytes(buf), "damage_crc", f"the CRC field of the chunk at {c.offset}")


def damage_length(data: bytes, rng: np.random.Generator) -> Mutant:
    r = _pick(rng, records(data))
    choice = int(rng.integers(4))
    new = [
        r.length + int(rng.integers(1, 64)),
        max(0, r.length - int(rng.integers(1, 64))),
        int(rng.integers(0, 2**63)),
        r.length ^ (1 << int(rng.integers(0, 40))),
    ][choice]
    buf = bytearray(data)
    struct.pack_into("<Q", buf, r.offset + 1, new)
    return Mutant(
        bytes(buf), "damage_length", f"length of the record at {r.offset}: {r.length} → {new}"
    )


def damage_metadata(data: bytes, rng: np.random.Generator) -> Mutant:
    metas = [r for r in records(data) if r.opcode == Opcode.METADATA]
    if not metas:
        return flip_bytes(data, rng)
    r = _pick(rng, metas)
    at = int(rng.integers(r.offset + HEADER, r.end))
    buf = bytearray(data)
    buf[at] ^= 1 << int(rng.integers(8))
    return Mutant(
        bytes(buf), "damage_metadata", f"one bit at byte {at}, in the metadata at {r.offset}"
    )


# ---- foreign channels spliced in ---------------------------------------------------------------


def _encode(*recs: object) -> bytes:
    """Records written by mcap's own record classes."""
    builder = RecordBuilder()
    for r in recs:
        r.write(builder)  # type: ignore[attr-defined]
    return builder.end()


def _schema_id(w: Writer, cls: type) -> int:
    return w.register_schema(
        cls.DESCRIPTOR.full_name, "protobuf", build_file_descriptor_set(cls).SerializeToString()
    )


def _splice(data: bytes, extra: bytes) -> bytes:
    """``extra`` records right after the header record."""
    first = records(data)[0]
    return data[: first.end] + extra + data[first.end :]


def foreign_channel(data: bytes, rng: np.random.Generator) -> Mutant:
    """Schema, channel and message records spliced in after the header (ids above ours)."""
    kind = int(rng.integers(3))
    t0 = 1_700_000_000_000_000_000
    if kind == 0:  # JSON on /magnetic beside the real one
        extra = _encode(
            Schema(id=900, name="Mag", encoding="jsonschema", data=b"{}"),
            Channel(id=900, topic="/magnetic", message_encoding="json", metadata={}, schema_id=900),
            Message(
                channel_id=900, log_time=t0, data=b'{"x": [1, 2]}', publish_time=t0, sequence=0
            ),
        )
        return Mutant(_splice(data, extra), "foreign_channel", "JSON on /magnetic", refuse=True)
    if kind == 1:  # an unknown topic: carried as times only
        extra = _encode(
            Schema(id=901, name="vendor.Image", encoding="protobuf", data=b""),
            Channel(
                id=901, topic="/camera", message_encoding="protobuf", metadata={}, schema_id=901
            ),
            *[
                Message(
                    channel_id=901,
                    log_time=t0 + k,
                    data=b"\x08\x01",
                    publish_time=t0 + k,
                    sequence=0,
                )
                for k in range(5)
            ],
        )
        return Mutant(
            _splice(data, extra), "foreign_channel", "an unknown /camera", extra_topics=("/camera",)
        )
    extra = _encode(  # a message on a channel id the file never defines
        Message(channel_id=60000, log_time=t0, data=b"\x08\x01", publish_time=t0, sequence=0)
    )
    return Mutant(_splice(data, extra), "foreign_channel", "a message on an undefined channel")


MUTATORS: list[Callable[[bytes, np.random.Generator], Mutant]] = [
    flip_bytes,
    flip_in_chunk,
    truncate,
    zero_run,
    duplicate_chunk,
    remove_chunk,
    swap_chunks,
    flip_opcode,
    damage_crc,
    damage_length,
    damage_metadata,
    foreign_channel,
]


# ---- whole foreign files -----------------------------------------------------------------------


def _file(write: Callable[[Writer], None]) -> bytes:
    out = io.BytesIO()
    w = Writer(out)
    w.start(profile="other")
    write(w)
    w.finish()
    return out.getvalue()


def _joint_states(n_joints: int) -> bytes:
    def write(w: Writer) -> None:
        cid = w.register_channel("/target", "protobuf", _schema_id(w, JointStates))
        for k in range(50):
            m = JointStates()
            for j in range(n_joints):
                m.joints.add(name=f"j{j}", position=0.1 * j + k)
            w.add_message(cid, 10 + k, m.SerializeToString(), 10 + k)

    return _file(write)


def _trackers(n: int) -> bytes:
    def write(w: Writer) -> None:
        cid = w.register_channel("/tracker/state", "protobuf", _schema_id(w, TrackerState))
        for k in range(50):
            m = TrackerState(
                role=["r"] * n,
                serial=["s"] * n,
                pose_valid=[True] * n,
                connected=[True] * n,
                tracking_result=[200] * n,
            )
            w.add_message(cid, 10 + k, m.SerializeToString(), 10 + k)

    return _file(write)


def _json_magnetic() -> bytes:
    def write(w: Writer) -> None:
        sid = w.register_schema("jointcalib.MagneticReading", "jsonschema", b"{}")
        cid = w.register_channel("/magnetic", "json", sid)
        for k in range(50):
            w.add_message(cid, 10 + k, json.dumps({"x": [k, 1, 2]}).encode(), 10 + k)

    return _file(write)


def _retyped_magnetic() -> bytes:
    """Our schema name, but x declared double: the same bytes would decode as other numbers."""
    fds = build_file_descriptor_set(MagneticReading)
    for f in fds.file[0].message_type[0].field:
        if f.name == "x":
            f.type = f.TYPE_DOUBLE

    def write(w: Writer) -> None:
        sid = w.register_schema("jointcalib.MagneticReading", "protobuf", fds.SerializeToString())
        cid = w.register_channel("/magnetic", "protobuf", sid)
        for k in range(50):
            m = MagneticReading(sensor_id=[0], x=[1.0], y=[2.0], z=[3.0], status=[0])
            w.add_message(cid, 10 + k, m.SerializeToString(), 10 + k)

    return _file(write)


def _garbage_magnetic() -> bytes:
    """Our schema, but payloads that are not MagneticReading messages."""

    def write(w: Writer) -> None:
        cid = w.register_channel("/magnetic", "protobuf", _schema_id(w, MagneticReading))
        for k in range(50):
            w.add_message(cid, 10 + k, b"\xff" * 7, 10 + k)

    return _file(write)


def _unknown_only() -> bytes:
    def write(w: Writer) -> None:
        sid = w.register_schema("vendor.Thing", "protobuf", b"")
        cid = w.register_channel("/vendor/thing", "protobuf", sid)
        for k in range(50):
            w.add_message(cid, 10 + k, b"\x08\x01", 10 + k)

    return _file(write)


def foreign_logs() -> list[Mutant]:
    """Whole files that are MCAP but not joint-calib logs (or carry only channels we skip)."""
    return [
        Mutant(_json_magnetic(), "foreign_file", "JSON on /magnetic", refuse=True),
        Mutant(_joint_states(2), "foreign_file", "/target with 2 joints", refuse=True),
        Mutant(_joint_states(6), "foreign_file", "/target with 6 joints", refuse=True),
        Mutant(_trackers(3), "foreign_file", "/tracker/state with 3 trackers", refuse=True),
        Mutant(_retyped_magnetic(), "foreign_file", "/magnetic with x as double", refuse=True),
        Mutant(
            _garbage_magnetic(), "foreign_file", "/magnetic payloads that do not parse", refuse=True
        ),
        Mutant(
            _unknown_only(),
            "foreign_file",
            "only an unknown channel",
            extra_topics=("/vendor/thing",),
        ),
    ]
