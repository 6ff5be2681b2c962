"""Protobuf fields of many messages at once, as byte matrices.

Each message is a row of a ``uint8`` matrix; a field that is shorter in some messages (a varint,
a field proto3 leaves out when it holds its default) keeps a fixed set of columns and a mask of
the bytes in use. Joining fields is stacking matrices side by side, so building a message is a
few 2-D copies however many fields it has; the rows become byte strings once, at the end
(:meth:`Masked.rows`: the masked bytes, row by row). The wire format is that of :mod:`.wire`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .wire import I32, I64, LEN, VARINT, Rows, tag, varint_bytes

_U8 = np.uint8
_U64 = np.uint64
# a value needs k + 1 varint bytes when it is at least 2**(7 k)
_VARINT_STEPS = np.array([1 << (7 * k) for k in range(1, 10)], dtype=_U64)


@dataclass
class Masked:
    """``n`` byte strings: row ``i`` of ``mat`` where ``mask`` is set (every byte if None)."""

    mat: np.ndarray  # (n, w) uint8
    mask: np.ndarray | None = None  # (n, w) bool

    @property
    def n(self) -> int:
        return self.mat.shape[0]

    @property
    def width(self) -> int:
        return self.mat.shape[1]

    def lengths(self) -> np.ndarray:
        if self.mask is None:
            return np.full(self.n, self.width, dtype=np.int64)
        return self.mask.sum(axis=1, dtype=np.int64)

    def full_mask(self) -> np.ndarray:
        return np.ones(self.mat.shape, bool) if self.mask is None else self.mask

    def rows(self) -> Rows:
        """The byte strings, back to back."""
        if self.mask is None:
            return Rows(self.lengths(), np.ascontiguousarray(self.mat).reshape(-1))
        return Rows(self.lengths(), self.mat[self.mask])

    def padded(self, width: int) -> Masked:
        """The same strings in ``width`` columns (unused ones masked out)."""
        if width == self.width:
            return self
        mat = np.zeros((self.n, width), dtype=_U8)
        mat[:, : self.width] = self.mat
        mask = np.zeros((self.n, width), dtype=bool)
        mask[:, : self.width] = self.full_mask()
        return Masked(mat, mask)

    def take(self, order: np.ndarray) -> Masked:
        return Masked(self.mat[order], None if self.mask is None else self.mask[order])


def empty(n: int) -> Masked:
    return Masked(np.zeros((n, 0), dtype=_U8))


def hstack(parts: list[Masked]) -> Masked:
    """Row ``i`` of the result is row ``i`` of every part, one after the other."""
    n = parts[0].n
    parts = [p for p in parts if p.width]
    if not parts:
        return empty(n)
    mat = np.concatenate([p.mat for p in parts], axis=1)
    if all(p.mask is None for p in parts):
        return Masked(mat)
    return Masked(mat, np.concatenate([p.full_mask() for p in parts], axis=1))


def vstack(parts: list[Masked]) -> Masked:
    """The rows of every part, one part after the other (padded to the widest)."""
    width = max(p.width for p in parts)
    parts = [p.padded(width) for p in parts]
    mat = np.concatenate([p.mat for p in parts])
    if all(p.mask is None for p in parts):
        return Masked(mat)
    return Masked(mat, np.concatenate([p.full_mask() for p in parts]))


def interleave(parts: list[Masked]) -> Masked:
    """Rows ``a0, b0, c0, a1, b1, …`` from parts ``a, b, c`` of ``n`` rows each."""
    width = max(p.width for p in parts)
    parts = [p.padded(width) for p in parts]
    mat = np.stack([p.mat for p in parts], axis=1).reshape(-1, width)
    if all(p.mask is None for p in parts):
        return Masked(mat)
    return Masked(mat, np.stack([p.full_mask() for p in parts], axis=1).reshape(-1, width))


def const(n: int, value: bytes) -> Masked:
    row = np.frombuffer(value, dtype=_U8)
    return Masked(np.broadcast_to(row, (n, row.size)))


def varints(values: np.ndarray) -> Masked:
    """Each value (read as uint64) as a base-128 varint, one per row."""
    v = np.asarray(values).astype(_U64, copy=False).reshape(-1)
    if v.size == 0:
        return empty(0)
    nbytes = np.searchsorted(_VARINT_STEPS, v, side="right") + 1
    w = int(nbytes.max())
    if w == 1:
        return Masked(v.astype(_U8).reshape(-1, 1))
    shifts = np.arange(w, dtype=_U64) * np.uint64(7)
    groups = ((v[:, None] >> shifts) & np.uint64(0x7F)).astype(_U8)
    groups[np.arange(w) < (nbytes[:, None] - 1)] |= 0x80
    if bool((nbytes == w).all()):
        return Masked(groups)
    return Masked(groups, np.arange(w) < nbytes[:, None])


def as_varint_u64(values: np.ndarray, kind: str) -> np.ndarray:
    """The uint64 a field's values are written as (negative ints sign-extended to 64 bits)."""
    a = np.asarray(values)
    if kind in ("int32", "int64", "enum"):
        return a.astype(np.int64).view(_U64)
    if kind == "bool":
        return a.astype(bool).astype(_U64)
    return a.astype(_U64)


def _omit(present: np.ndarray, m: Masked) -> Masked:
    """Leave the field out of the messages where ``present`` is False."""
    if bool(present.all()):
        return m
    return Masked(m.mat, m.full_mask() & present[:, None])


def scalar_varint(number: int, values: np.ndarray, kind: str) -> Masked:
    """A singular varint field (left out where the value is 0)."""
    v = as_varint_u64(values, kind).reshape(-1)
    field = hstack([const(v.size, tag(number, VARINT)), varints(v)])
    return _omit(v != 0, field)


def scalar_fixed(number: int, values: np.ndarray, dtype: str, *, always: bool = False) -> Masked:
    """A singular float/double field, left out where all its bits are zero (as +0.0 is) unless
    the field has explicit presence (``optional``, ``always``) and is set."""
    a = np.ascontiguousarray(values, dtype=dtype).reshape(-1)
    size = a.dtype.itemsize
    t = np.frombuffer(tag(number, I64 if size == 8 else I32), dtype=_U8)
    mat = np.empty((a.size, t.size + size), dtype=_U8)
    mat[:, : t.size] = t
    mat[:, t.size :] = a.view(_U8).reshape(-1, size)
    if always:
        return Masked(mat)
    return _omit(a.view(np.uint64 if size == 8 else np.uint32) != 0, Masked(mat))


def packed_fixed(number: int, mat: np.ndarray, dtype: str) -> Masked:
    """A packed repeated float/double field, ``W`` values per message (left out if W == 0)."""
    a = np.ascontiguousarray(mat, dtype=dtype)
    n, w = a.shape
    if w == 0:
        return empty(n)
    head = np.frombuffer(tag(number, LEN) + varint_bytes(w * a.dtype.itemsize), dtype=_U8)
    out = np.empty((n, head.size + w * a.dtype.itemsize), dtype=_U8)
    out[:, : head.size] = head
    out[:, head.size :] = a.view(_U8).reshape(n, -1)
    return Masked(out)


def packed_varint(number: int, mat: np.ndarray, kind: str) -> Masked:
    """A packed repeated varint field, ``W`` values per message (left out if W == 0)."""
    a = np.asarray(mat)
    n, w = a.shape
    if w == 0:
        return empty(n)
    v = varints(as_varint_u64(a, kind).reshape(-1))
    body = Masked(
        v.mat.reshape(n, -1), None if v.mask is None else v.mask.reshape(n, -1)
    )  # each message's W varints, side by side
    return length_delimited(number, body)


def length_delimited(number: int, content: Masked, *, omit_empty: bool = False) -> Masked:
    """A LEN field around each row (a sub-message, string or packed body)."""
    lengths = content.lengths()
    field = hstack([const(content.n, tag(number, LEN)), varints(lengths), content])
    return _omit(lengths > 0, field) if omit_empty else field


def const_field(n: int, number: int, value: bytes) -> Masked:
    """The same LEN field in every message (a frame name, a joint name)."""
    return const(n, tag(number, LEN) + varint_bytes(len(value)) + value)
