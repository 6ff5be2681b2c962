"""Protobuf's wire format, vectorised: many messages of one type encoded or decoded at once.

The encoding (https://protobuf.dev/programming-guides/encoding/): a message is a sequence of
fields, each a tag varint ``number << 3 | wire type`` and a value: VARINT (0) a base-128 varint,
I64 (1) 8 little-endian bytes, LEN (2) a length varint and that many bytes (strings,
sub-messages, packed repeated scalars), I32 (5) 4 bytes. proto3 leaves out a singular scalar
equal to its default (0, a float with all bits zero, False, "") and an empty repeated field.

Variable-length byte strings, one per message, are held as one flat ``uint8`` array plus the
length of each (:class:`Rows`). Every operation here is a few numpy passes over such arrays; the
only Python loops run over fields and distinct tags, never over messages.

Decoding takes the messages that follow the canonical layout (each field once, packed repeated
scalars, known fields with their declared wire types, ASCII strings) and marks every other one
``bad``, so the caller can hand those to protobuf itself: the fast path never guesses.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from google.protobuf.descriptor import FieldDescriptor

VARINT, I64, LEN, I32 = 0, 1, 2, 5

_U8 = np.uint8
_I64 = np.int64
_U64 = np.uint64


# ---- rows of bytes ----------------------------------------------------------------------------


def ragged_index(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The concatenation of ``arange(s, s + n)`` for every (s, n), as one index array."""
    lengths = np.asarray(lengths, dtype=_I64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=_I64)
    ends = np.cumsum(lengths)
    shift = np.asarray(starts, dtype=_I64) - (ends - lengths)
    return np.arange(total, dtype=_I64) + np.repeat(shift, lengths)


@dataclass
class Rows:
    """``len(lengths)`` byte strings stored back to back in ``data``."""

    lengths: np.ndarray  # (N,) int64
    data: np.ndarray  # (sum(lengths),) uint8

    def __len__(self) -> int:
        return len(self.lengths)

    @property
    def nbytes(self) -> int:
        return int(self.data.size)

    @staticmethod
    def fixed(mat: np.ndarray) -> Rows:
        """One row per line of an ``(N, w)`` byte matrix."""
        mat = np.ascontiguousarray(mat, dtype=_U8)
        return Rows(np.full(mat.shape[0], mat.shape[1], dtype=_I64), mat.reshape(-1))

    @staticmethod
    def const(n: int, value: bytes) -> Rows:
        row = np.frombuffer(value, dtype=_U8)
        return Rows(np.full(n, row.size, dtype=_I64), np.tile(row, n))

    @staticmethod
    def empty(n: int) -> Rows:
        return Rows(np.zeros(n, dtype=_I64), np.zeros(0, dtype=_U8))

    def starts(self) -> np.ndarray:
        return np.cumsum(self.lengths) - self.lengths

    def width(self) -> int | None:
        """The common row length, if every row has the same."""
        if len(self.lengths) == 0:
            return 0
        w = int(self.lengths[0])
        return w if bool(np.all(self.lengths == w)) else None

    def slice(self, i: int, j: int) -> Rows:
        starts = self.starts()
        a = int(starts[i]) if i < len(self) else self.nbytes
        b = int(starts[j]) if j < len(self) else self.nbytes
        return Rows(self.lengths[i:j], self.data[a:b])

    def take(self, order: np.ndarray) -> Rows:
        """The rows in another order."""
        lengths = self.lengths[order]
        return Rows(lengths, self.data[ragged_index(self.starts()[order], lengths)])

    def tolist(self) -> list[bytes]:
        starts = self.starts().tolist()
        raw = self.data.tobytes()
        return [raw[s : s + n] for s, n in zip(starts, self.lengths.tolist(), strict=True)]


def join(parts: list[Rows]) -> Rows:
    """Row ``i`` of the result is row ``i`` of every part, concatenated in order."""
    n = len(parts[0])
    parts = [p for p in parts if p.nbytes]
    if not parts:
        return Rows.empty(n)
    lens = np.stack([p.lengths for p in parts], axis=1)
    total = lens.sum(axis=1)
    row_start = np.cumsum(total) - total
    within = np.cumsum(lens, axis=1) - lens
    out = np.empty(int(total.sum()), dtype=_U8)
    for k, p in enumerate(parts):
        dest = row_start + within[:, k]
        w = p.width()
        if w is not None:
            out[dest[:, None] + np.arange(w)] = p.data.reshape(n, w)
        else:
            out[ragged_index(dest, p.lengths)] = p.data
    return Rows(total, out)


# ---- encoding (one value; whole messages at once are in .encode) ---------------------------


@functools.lru_cache(maxsize=4096)
def varint_bytes(value: int) -> bytes:
    """One non-negative integer as a varint."""
    out = bytearray()
    while True:
        low = value & 0x7F
        value >>= 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def tag(number: int, wire_type: int) -> bytes:
    return varint_bytes(number << 3 | wire_type)


# ---- decoding ---------------------------------------------------------------------------------


def read_varints(
    buf: np.ndarray, pos: np.ndarray, limit: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Varints starting at ``pos`` (each ending before ``limit``): values, byte counts, ok."""
    n = pos.size
    if n == 0:
        return np.zeros(0, _U64), np.zeros(0, _I64), np.zeros(0, bool)
    inside = pos < limit
    first = buf[np.minimum(pos, buf.size - 1)]
    if bool(inside.all()) and int(first.max()) < 0x80:
        return first.astype(_U64), np.ones(n, _I64), np.ones(n, bool)
    idx = pos[:, None] + np.arange(10)
    valid = idx < limit[:, None]
    b = buf[np.minimum(idx, buf.size - 1)]
    term = (b < 0x80) & valid
    ok = term.any(axis=1)
    nbytes = np.argmax(term, axis=1) + 1
    use = np.arange(10) < nbytes[:, None]
    parts = (b & 0x7F).astype(_U64) << (np.arange(10, dtype=_U64) * np.uint64(7))
    values = np.bitwise_or.reduce(np.where(use, parts, np.uint64(0)), axis=1)
    # a 10th byte may only carry bit 63; anything more is not a 64-bit varint
    ok &= ~((nbytes == 10) & (b[:, 9] > 1))
    return values, np.where(ok, nbytes, 0), ok


@dataclass(frozen=True)
class FieldSpec:
    number: int
    name: str
    wire: int  # the wire type a canonical message uses for it
    repeated: bool
    packed: bool  # a repeated scalar, written as one LEN field
    kind: str  # "uint32", "int64", "bool", "float", "double", "string", "message", …
    message: Layout | None = None


_KINDS = {
    FieldDescriptor.TYPE_UINT32: ("uint32", VARINT),
    FieldDescriptor.TYPE_UINT64: ("uint64", VARINT),
    FieldDescriptor.TYPE_INT32: ("int32", VARINT),
    FieldDescriptor.TYPE_INT64: ("int64", VARINT),
    FieldDescriptor.TYPE_BOOL: ("bool", VARINT),
    FieldDescriptor.TYPE_ENUM: ("enum", VARINT),
    FieldDescriptor.TYPE_FLOAT: ("float", I32),
    FieldDescriptor.TYPE_DOUBLE: ("double", I64),
    FieldDescriptor.TYPE_FIXED32: ("fixed32", I32),
    FieldDescriptor.TYPE_FIXED64: ("fixed64", I64),
    FieldDescriptor.TYPE_STRING: ("string", LEN),
    FieldDescriptor.TYPE_BYTES: ("bytes", LEN),
    FieldDescriptor.TYPE_MESSAGE: ("message", LEN),
}


@dataclass
class Layout:
    """A message type's fields by tag, derived from its protobuf descriptor."""

    name: str
    by_tag: dict[int, FieldSpec]
    by_name: dict[str, FieldSpec]

    @staticmethod
    def of(descriptor: Any, _cache: dict[str, Layout] | None = None) -> Layout:
        cache = {} if _cache is None else _cache
        if descriptor.full_name in cache:
            return cache[descriptor.full_name]
        layout = Layout(descriptor.full_name, {}, {})
        cache[descriptor.full_name] = layout
        for f in descriptor.fields:
            kind, wire = _KINDS.get(f.type, ("unsupported", -1))
            packed = f.is_repeated and wire in (VARINT, I32, I64)
            sub = Layout.of(f.message_type, cache) if f.message_type is not None else None
            spec = FieldSpec(
                f.number,
                f.name,
                LEN if packed else wire,
                f.is_repeated,
                packed,
                kind,
                sub,
            )
            if spec.wire >= 0:
                layout.by_tag[f.number << 3 | spec.wire] = spec
            layout.by_name[f.name] = spec
        return layout


@dataclass
class Decoded:
    """The fields of ``n`` messages of one layout, found by :func:`decode`."""

    buf: np.ndarray
    layout: Layout
    n: int
    bad: np.ndarray  # (n,) bool: not canonical; decode these with protobuf
    values: dict[str, np.ndarray] = field(default_factory=dict)  # singular scalars, raw uint64
    present: dict[str, np.ndarray] = field(default_factory=dict)
    ranges: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # LEN fields
    entries: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    subs: dict[str, Decoded] = field(default_factory=dict)
    mat: np.ndarray | None = None  # a template part: one message per row, fields at fixed columns
    fixed: dict[str, tuple[int, int]] = field(default_factory=dict)  # LEN field -> (column, bytes)

    # -- singular scalars
    def scalar(self, name: str, dtype: Any) -> np.ndarray:
        """A singular field's values (the default where absent), cast as protobuf reads it."""
        spec = self.layout.by_name[name]
        raw = self.values.get(name)
        if raw is None:
            return np.zeros(self.n, dtype=dtype)
        if spec.kind == "double":
            return raw.view(np.float64).astype(dtype, copy=False)
        if spec.kind == "float":
            return raw.astype(np.uint32).view(np.float32).astype(dtype, copy=False)
        self._check_range(spec.kind, raw, self.present[name])
        if spec.kind == "bool":
            return (raw != 0).astype(dtype)
        if spec.kind in ("int32", "enum"):
            return raw.astype(np.uint32).view(np.int32).astype(dtype, copy=False)
        if spec.kind == "int64":
            return raw.view(np.int64).astype(dtype, copy=False)
        return raw.astype(dtype, copy=False)

    def _check_range(self, kind: str, raw: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Varints that a 32-bit or bool field would have to truncate go to protobuf."""
        if kind == "bool":
            out = raw > 1
        elif kind == "uint32":
            out = raw > 0xFFFFFFFF
        elif kind in ("int32", "enum"):
            out = (raw > 0x7FFFFFFF) & (raw < np.uint64(0xFFFFFFFF80000000))
        else:
            return
        if rows is None:
            self.bad |= out
        else:
            self.bad[np.flatnonzero(rows)[out[rows]]] = True

    # -- packed repeated scalars
    def packed(self, name: str, width: int, dtype: Any) -> np.ndarray:
        """An ``(n, width)`` array of a packed repeated field; other counts are marked bad."""
        spec = self.layout.by_name[name]
        if self.mat is not None:
            fast = self._packed_fixed_columns(spec, width, dtype)
            if fast is not None:
                return fast
        out = np.zeros((self.n, width), dtype=dtype)
        start, end = self.ranges.get(name, (np.zeros(self.n, _I64), np.zeros(self.n, _I64)))
        nbytes = end - start
        if spec.kind in ("float", "double", "fixed32", "fixed64"):
            size = 8 if spec.kind in ("double", "fixed64") else 4
            ok = nbytes == width * size
            self.bad |= ~ok
            sel = np.flatnonzero(~self.bad)
            if width and sel.size:
                raw = self.buf[start[sel, None] + np.arange(width * size)]
                src = {"float": "<f4", "double": "<f8", "fixed32": "<u4", "fixed64": "<u8"}
                out[sel] = raw.view(src[spec.kind]).astype(dtype, copy=False)
            return out
        counts, flat, row_ok = _packed_varints(self.buf, start, nbytes)
        self.bad |= ~row_ok | (counts != width)
        sel = np.flatnonzero(~self.bad)
        if width and sel.size:
            first = np.cumsum(counts) - counts
            raw = flat[first[sel, None] + np.arange(width)]
            bad_vals = _out_of_range(spec.kind, raw)
            if bad_vals.any():
                self.bad[sel[bad_vals.any(axis=1)]] = True
            out[sel] = _cast_varints(raw, spec.kind, dtype)
        return out

    def _packed_fixed_columns(self, spec: FieldSpec, width: int, dtype: Any) -> np.ndarray | None:
        """A template part's packed field, straight from its columns (None: take the general
        way)."""
        assert self.mat is not None
        if spec.name not in self.fixed:
            if width:
                self.bad[:] = True  # the field is absent in every message of the part
            return np.zeros((self.n, width), dtype=dtype)
        at, nbytes = self.fixed[spec.name]
        cols = self.mat[:, at : at + nbytes]
        if spec.kind in ("float", "double"):
            size = 8 if spec.kind == "double" else 4
            if nbytes != width * size:
                self.bad[:] = True
                return np.zeros((self.n, width), dtype=dtype)
            raw = np.ascontiguousarray(cols).view("<f8" if size == 8 else "<f4")
            return raw.astype(dtype, copy=False)
        if spec.kind in ("uint32", "int32", "bool", "enum", "uint64", "int64") and nbytes == width:
            if bool((cols < 0x80).all()):  # one byte per value
                raw = cols.astype(_U64)
                if spec.kind == "bool" and bool((raw > 1).any()):
                    self.bad[(raw > 1).any(axis=1)] = True
                return _cast_varints(raw, spec.kind, dtype)
        return None

    def check_varints(self, name: str) -> None:
        """Mark messages whose packed varint field would not parse as protobuf reads it."""
        spec = self.layout.by_name[name]
        start, end = self.ranges.get(name, (np.zeros(self.n, _I64), np.zeros(self.n, _I64)))
        counts, flat, row_ok = _packed_varints(self.buf, start, end - start)
        self.bad |= ~row_ok
        out = _out_of_range(spec.kind, flat)
        if out.any():
            owner = np.repeat(np.arange(self.n), counts)
            self.bad[owner[out]] = True

    def count(self, name: str) -> np.ndarray:
        """How many entries a repeated field has per message."""
        spec = self.layout.by_name[name]
        if spec.packed:
            start, end = self.ranges.get(name, (np.zeros(self.n, _I64), np.zeros(self.n, _I64)))
            if spec.kind in ("float", "double", "fixed32", "fixed64"):
                size = 8 if spec.kind in ("double", "fixed64") else 4
                return (end - start) // size
            counts, _, _ = _packed_varints(self.buf, start, end - start)
            return counts
        owner = self.entries.get(name, (np.zeros(0, _I64),) * 3)[0]
        return np.bincount(owner, minlength=self.n)

    # -- sub-messages
    def sub(self, name: str) -> Decoded:
        return self.subs[name]

    def repeated_sub(self, name: str, width: int) -> tuple[Decoded, np.ndarray]:
        """A repeated message field with ``width`` entries per message (others marked bad): the
        entries, decoded, and an ``(n, width)`` index of each message's entries into them."""
        counts = self.count(name)
        self.bad |= counts != width
        first = np.cumsum(counts) - counts
        index = np.where(self.bad[:, None], 0, first[:, None] + np.arange(width))
        return self.subs[name], index


def _out_of_range(kind: str, raw: np.ndarray) -> np.ndarray:
    if kind == "bool":
        return raw > 1
    if kind == "uint32":
        return raw > 0xFFFFFFFF
    if kind in ("int32", "enum"):
        return (raw > 0x7FFFFFFF) & (raw < np.uint64(0xFFFFFFFF80000000))
    return np.zeros(raw.shape, dtype=bool)


def _cast_varints(raw: np.ndarray, kind: str, dtype: Any) -> np.ndarray:
    if kind == "bool":
        return (raw != 0).astype(dtype)
    if kind in ("int32", "enum"):
        return raw.astype(np.uint32).view(np.int32).astype(dtype, copy=False)
    if kind == "int64":
        return raw.view(np.int64).astype(dtype, copy=False)
    return raw.astype(dtype, copy=False)


def _packed_varints(
    buf: np.ndarray, start: np.ndarray, nbytes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Packed varint bodies: entries per row, all values flat, and rows that parse."""
    n = start.size
    b = buf[ragged_index(start, nbytes)]
    if b.size == 0:
        return np.zeros(n, _I64), np.zeros(0, _U64), np.ones(n, bool)
    term = b < 0x80
    if bool(term.all()):
        return nbytes.astype(_I64), b.astype(_U64), np.ones(n, bool)
    row_end = np.cumsum(nbytes)
    nonempty = nbytes > 0
    last = row_end[nonempty] - 1
    row_ok = np.ones(n, bool)
    row_ok[nonempty] = term[last]
    split = term.copy()
    split[last] = True  # a varint never runs on into the next message's bytes
    begins = np.flatnonzero(np.concatenate(([True], split[:-1])))
    vid = np.cumsum(split) - split
    k = np.arange(b.size) - begins[vid]
    too_long = k >= 10
    if too_long.any():
        owner = np.searchsorted(row_end, np.flatnonzero(too_long), side="right")
        row_ok[owner] = False
        k = np.minimum(k, 9)
    parts = (b & 0x7F).astype(_U64) << (k.astype(_U64) * np.uint64(7))
    values = np.bitwise_or.reduceat(parts, begins)
    csum = np.concatenate(([0], np.cumsum(split)))
    counts = csum[row_end] - csum[row_end - nbytes]
    return counts.astype(_I64), values, row_ok


def decode(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, layout: Layout) -> Decoded:
    """Walk the fields of ``n`` messages ``buf[starts[i]:ends[i]]`` of one layout together."""
    n = starts.size
    starts = starts.astype(_I64, copy=False)
    ends = ends.astype(_I64, copy=False)
    d = Decoded(buf, layout, n, np.zeros(n, bool))
    bad = d.bad
    pos = starts.copy()
    seen: dict[str, np.ndarray] = {}
    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    while True:
        act = np.flatnonzero((pos < ends) & ~bad)
        if act.size == 0:
            break
        p, lim = pos[act], ends[act]
        tags, tn, ok = read_varints(buf, p, lim)
        if not ok.all():
            bad[act[~ok]] = True
            act, p, lim, tags, tn = act[ok], p[ok], lim[ok], tags[ok], tn[ok]
        p = p + tn
        lo, hi = (int(tags.min()), int(tags.max())) if tags.size else (0, 0)
        for t in [lo] if lo == hi else np.unique(tags).tolist():
            m = slice(None) if lo == hi else tags == t
            rows, at, lm = act[m], p[m], lim[m]
            spec = layout.by_tag.get(int(t))
            if spec is None:  # unknown field, or a known one in another wire type
                bad[rows] = True
                continue
            if not spec.repeated or spec.packed:
                mask = seen.setdefault(spec.name, np.zeros(n, bool))
                dup = mask[rows]
                if dup.any():  # protobuf would merge or concatenate: let it
                    bad[rows[dup]] = True
                    keep = ~dup
                    rows, at, lm = rows[keep], at[keep], lm[keep]
                mask[rows] = True
            if spec.wire == VARINT:
                v, vn, ok = read_varints(buf, at, lm)
                _store(d, spec.name, rows[ok], v[ok])
                nxt = at + vn
            elif spec.wire in (I64, I32):
                size = 8 if spec.wire == I64 else 4
                ok = at + size <= lm
                good = rows[ok]
                raw = buf[at[ok][:, None] + np.arange(size)]
                v = raw.view("<u8" if size == 8 else "<u4").reshape(-1).astype(_U64)
                _store(d, spec.name, good, v)
                nxt = at + size
            else:  # LEN
                ln, lnn, ok = read_varints(buf, at, lm)
                cs = at + lnn
                ok &= ln <= (lm - cs).clip(0).astype(_U64)
                ce = cs + np.where(ok, ln, 0).astype(_I64)
                good = ok
                if spec.repeated and not spec.packed:
                    parts.setdefault(spec.name, []).append((rows[good], cs[good], ce[good]))
                else:
                    st, en = d.ranges.setdefault(spec.name, (np.zeros(n, _I64), np.zeros(n, _I64)))
                    st[rows[good]] = cs[good]
                    en[rows[good]] = ce[good]
                nxt = ce
            bad[rows[~ok]] = True
            pos[rows] = np.where(ok, nxt, ends[rows])
    for name, chunks in parts.items():
        owner = np.concatenate([c[0] for c in chunks])
        order = np.argsort(owner, kind="stable")  # each message's entries in their file order
        merged = [np.concatenate([c[k] for c in chunks])[order] for k in range(3)]
        d.entries[name] = (merged[0], merged[1], merged[2])
    for spec in layout.by_name.values():
        if spec.kind == "string":
            _check_ascii(d, spec)
        elif spec.kind == "message" and spec.message is not None:
            if spec.repeated:
                owner, st, en = d.entries.get(spec.name, (np.zeros(0, _I64),) * 3)
                sub = decode(buf, st, en, spec.message)
                bad[owner[sub.bad]] = True
            else:
                st, en = d.ranges.get(spec.name, (np.zeros(n, _I64), np.zeros(n, _I64)))
                sub = decode(buf, st, en, spec.message)
                bad |= sub.bad
            d.subs[spec.name] = sub
    return d


def _store(d: Decoded, name: str, rows: np.ndarray, values: np.ndarray) -> None:
    if name not in d.values:
        d.values[name] = np.zeros(d.n, _U64)
        d.present[name] = np.zeros(d.n, bool)
    d.values[name][rows] = values
    d.present[name][rows] = True


def _check_ascii(d: Decoded, spec: FieldSpec) -> None:
    """Strings are checked by protobuf for valid UTF-8; plain ASCII needs no check."""
    if spec.repeated:
        owner, st, en = d.entries.get(spec.name, (np.zeros(0, _I64),) * 3)
    else:
        st, en = d.ranges.get(spec.name, (np.zeros(d.n, _I64), np.zeros(d.n, _I64)))
        owner = np.arange(d.n)
    lengths = en - st
    b = d.buf[ragged_index(st, lengths)]
    if b.size and int(b.max()) >= 0x80:
        high = np.flatnonzero(b >= 0x80)
        d.bad[owner[np.searchsorted(np.cumsum(lengths), high, side="right")]] = True


# ---- templates: messages laid out byte for byte like a sample message -------------------------


@dataclass
class _Slot:
    """One field of a template message, at fixed offsets from the message's start."""

    spec: FieldSpec
    tag_at: int
    body_at: int  # the value, or a LEN field's content
    body_len: int
    children: list[_Slot] | None = None  # a singular sub-message's fields


def _varint_at(data: bytes, p: int, end: int) -> tuple[int, int] | None:
    value, shift, q = 0, 0, p
    while q < end and q - p < 10:
        b = data[q]
        value |= (b & 0x7F) << shift
        q += 1
        if b < 0x80:
            return value, q - p
        shift += 7
    return None


def _walk_template(data: bytes, start: int, end: int, layout: Layout) -> list[_Slot] | None:
    """The fields of one canonical message at its byte offsets; None if it is not canonical."""
    slots: list[_Slot] = []
    seen: set[str] = set()
    p = start
    while p < end:
        t = _varint_at(data, p, end)
        if t is None:
            return None
        spec = layout.by_tag.get(t[0])
        if spec is None:
            return None
        if not spec.repeated or spec.packed:
            if spec.name in seen:
                return None
            seen.add(spec.name)
        tag_at, p = p, p + t[1]
        if spec.wire == VARINT:
            v = _varint_at(data, p, end)
            if v is None:
                return None
            slots.append(_Slot(spec, tag_at, p, v[1]))
            p += v[1]
        elif spec.wire in (I64, I32):
            size = 8 if spec.wire == I64 else 4
            if p + size > end:
                return None
            slots.append(_Slot(spec, tag_at, p, size))
            p += size
        else:
            ln = _varint_at(data, p, end)
            if ln is None or p + ln[1] + ln[0] > end:
                return None
            body = p + ln[1]
            slot = _Slot(spec, tag_at, body, ln[0])
            if spec.kind == "message":
                assert spec.message is not None
                slot.children = _walk_template(data, body, body + ln[0], spec.message)
                if slot.children is None:
                    return None
            slots.append(slot)
            p = body + ln[0]
    return slots


def _structure(slots: list[_Slot], base: int) -> tuple[list[int], list[int]]:
    """Offsets whose bytes must equal the template's, and offsets of varint bytes that must
    keep their continuation bit as in the template (a varint's length is structure too)."""
    same: list[int] = []
    varint_bytes: list[int] = []
    for s in slots:
        same.extend(range(s.tag_at - base, s.body_at - base))
        if s.spec.wire == VARINT:
            varint_bytes.extend(range(s.body_at - base, s.body_at + s.body_len - base))
        elif s.spec.kind in ("string", "bytes"):
            same.extend(range(s.body_at - base, s.body_at + s.body_len - base))
        if s.children:
            a, b = _structure(s.children, base)
            same += a
            varint_bytes += b
    return same, varint_bytes


def _varint_columns(cols: np.ndarray) -> np.ndarray:
    """Varints of one fixed byte length, one per row of ``cols`` (n, k)."""
    b = cols.astype(_U64) & np.uint64(0x7F)
    shifts = np.arange(cols.shape[1], dtype=_U64) * np.uint64(7)
    return np.bitwise_or.reduce(b << shifts, axis=1)


def _from_template(mat: np.ndarray, slots: list[_Slot], layout: Layout) -> Decoded:
    """The Decoded of messages laid out like the template, one per row of ``mat`` (n, L)."""
    n, width = mat.shape
    flat = mat.reshape(-1)
    row0 = np.arange(n, dtype=_I64) * width
    d = Decoded(flat, layout, n, np.zeros(n, bool), mat=mat)
    entries: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    occurrences: dict[str, list[Decoded]] = {}
    for s in slots:
        spec = s.spec
        cols = mat[:, s.body_at : s.body_at + s.body_len]
        if spec.wire == VARINT:
            d.values[spec.name] = _varint_columns(cols)
            d.present[spec.name] = np.ones(n, bool)
            if s.body_len == 10:  # a 10th byte may only carry bit 63
                d.bad |= cols[:, 9] > 1
        elif spec.wire in (I64, I32):
            # a strided view of the column through a one-field record type: one copy, not two
            kind = np.dtype(
                {
                    "names": ["v"],
                    "formats": ["<u8" if s.body_len == 8 else "<u4"],
                    "offsets": [s.body_at],
                    "itemsize": width,
                }
            )
            d.values[spec.name] = mat.reshape(-1).view(kind)["v"].astype(_U64)
            d.present[spec.name] = np.ones(n, bool)
        elif spec.repeated and not spec.packed:
            st = row0 + s.body_at
            entries.setdefault(spec.name, []).append((np.arange(n), st, st + s.body_len))
            if s.children is not None:
                assert spec.message is not None
                occurrences.setdefault(spec.name, []).append(
                    _from_template(mat, s.children, spec.message)
                )
        else:
            d.fixed[spec.name] = (s.body_at, s.body_len)
            st = row0 + s.body_at
            d.ranges[spec.name] = (st, st + s.body_len)
            if s.children is not None:
                assert spec.message is not None
                d.subs[spec.name] = _from_template(mat, s.children, spec.message)
    for name, parts in entries.items():
        owner = np.concatenate([p[0] for p in parts])
        order = np.argsort(owner, kind="stable")
        merged = [np.concatenate([p[k] for p in parts])[order] for k in range(3)]
        d.entries[name] = (merged[0], merged[1], merged[2])
    for spec in layout.by_name.values():
        if spec.kind != "message" or spec.message is None or spec.name in d.subs:
            continue
        if spec.repeated:
            owner, st, en = d.entries.get(spec.name, (np.zeros(0, _I64),) * 3)
            sub = _interleave(occurrences.get(spec.name, []), flat, spec.message)
            if sub is None:
                sub = decode(flat, st, en, spec.message)
            d.bad[owner[sub.bad]] = True
        else:  # absent in the template: every field at its default
            sub = decode(flat, np.zeros(n, _I64), np.zeros(n, _I64), spec.message)
        d.subs[spec.name] = sub
    return d


def _interleave(parts: list[Decoded], flat: np.ndarray, layout: Layout) -> Decoded | None:
    """Entry ``k`` of each message, decoded per ``k`` (``parts[k]``), as one Decoded over the
    entries in message order; None where the entries hold more than scalars and strings."""
    if not parts or any(p.subs or p.entries for p in parts):
        return None
    n, k = parts[0].n, len(parts)
    d = Decoded(flat, layout, n * k, np.stack([p.bad for p in parts], axis=1).reshape(-1))
    for name in {name for p in parts for name in p.values}:
        d.values[name] = np.stack(
            [p.values.get(name, np.zeros(n, _U64)) for p in parts], axis=1
        ).reshape(-1)
        d.present[name] = np.stack(
            [p.present.get(name, np.zeros(n, bool)) for p in parts], axis=1
        ).reshape(-1)
    for name in {name for p in parts for name in p.ranges}:
        zero = (np.zeros(n, _I64), np.zeros(n, _I64))
        start, end = (
            np.stack([p.ranges.get(name, zero)[j] for p in parts], axis=1).reshape(-1)
            for j in range(2)
        )
        d.ranges[name] = (start, end)
    return d


MAX_TEMPLATES = 8


def decode_parts(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, layout: Layout
) -> list[tuple[np.ndarray, Decoded]]:
    """:func:`decode` in parts: ``(rows, Decoded of those rows)``.

    Messages of the same length as a template message (the first of that length) whose
    structural bytes (tags, lengths, varint lengths, strings) all equal the template's share its
    layout: they are copied into one ``(n, length)`` matrix and each field is a column slice of
    it. The rest are walked by :func:`decode`.
    """
    n = starts.size
    lengths = ends - starts
    rest = np.ones(n, bool)
    parts: list[tuple[np.ndarray, Decoded]] = []
    if n >= 32:
        values, first, counts = np.unique(lengths, return_index=True, return_counts=True)
        for k in np.argsort(-counts)[:MAX_TEMPLATES].tolist():
            if counts[k] < 16 or values[k] <= 0:
                break
            t, size = int(first[k]), int(values[k])
            template = buf[int(starts[t]) : int(ends[t])]
            slots = _walk_template(template.tobytes(), 0, size, layout)
            if slots is None:
                continue
            rows = np.flatnonzero(lengths == size)
            mat = np.lib.stride_tricks.sliding_window_view(buf, size)[starts[rows]]
            same, vbytes = _structure(slots, 0)
            ok = np.ones(rows.size, bool)
            if same:
                cols = np.asarray(same)
                ok &= (mat[:, cols] == template[cols]).all(axis=1)
            if vbytes:
                cols = np.asarray(vbytes)
                ok &= ((mat[:, cols] >= 0x80) == (template[cols] >= 0x80)).all(axis=1)
            if not ok.all():
                rows, mat = rows[ok], mat[ok]
            if rows.size:
                parts.append((rows, _from_template(mat, slots, layout)))
                rest[rows] = False
    left = np.flatnonzero(rest)
    if left.size:
        parts.append((left, decode(buf, starts[left], ends[left], layout)))
    return parts
