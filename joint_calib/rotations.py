"""Rotation conventions shared by every stage.

Conventions (one place, so no stage has to guess):

* Quaternions are scalar-last ``(x, y, z, w)``, as in :mod:`scipy.spatial.transform` and
  Foxglove's ``Quaternion`` message.
* Joint angles ``q = (q0, q1, q2)`` (rad) map to a rotation through the rig's Euler sequence, a
  :mod:`scipy` sequence string applied to ``q`` in order. The robot's convention is ``"xyz"``
  (lower case = extrinsic): ``R = Rz(q2) · Ry(q1) · Rx(q0)``.
* The 6D representation (Zhou et al., 2019) is the first two *columns* of ``R`` stacked:
  ``[R00, R10, R20, R01, R11, R21]``; Gram–Schmidt maps it back to ``SO(3)``.

Everything is vectorised: leading dimensions are batch/time.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

ROBOT_EULER = "xyz"
"""The robot's Euler sequence: R = Rz(q2)·Ry(q1)·Rx(q0)."""

_VALID_SEQ = set("xyzXYZ")


def check_euler_sequence(seq: str) -> str:
    """Return ``seq`` if it is a valid scipy Euler sequence (3 axes, no repeat adjacent)."""
    if (
        len(seq) != 3
        or not set(seq) <= _VALID_SEQ
        or not (seq.islower() or seq.isupper())
        or seq[0].lower() == seq[1].lower()
        or seq[1].lower() == seq[2].lower()
    ):
        raise ValueError(
            f"invalid Euler sequence {seq!r}; expected 3 axes like 'xyz' (extrinsic) "
            "or 'ZYX' (intrinsic)"
        )
    return seq


def euler_to_rotation(q: np.ndarray, seq: str = ROBOT_EULER) -> Rotation:
    """Joint angles ``(..., 3)`` in rad → :class:`Rotation` (flattened over leading dims)."""
    q = np.asarray(q, dtype=float)
    return Rotation.from_euler(seq, q.reshape(-1, 3))


def rotation_to_euler(rot: Rotation, seq: str = ROBOT_EULER) -> np.ndarray:
    """:class:`Rotation` → joint angles ``(N, 3)`` in rad, in the rig's order."""
    out = rot.as_euler(seq)
    return np.atleast_2d(out)


def euler_to_quat(q: np.ndarray, seq: str = ROBOT_EULER) -> np.ndarray:
    """Joint angles ``(..., 3)`` → quaternions ``(..., 4)`` (x, y, z, w), ``w >= 0``."""
    q = np.asarray(q, dtype=float)
    quat = canonical_quat(euler_to_rotation(q, seq).as_quat())
    return quat.reshape(q.shape[:-1] + (4,))


def quat_to_euler(quat: np.ndarray, seq: str = ROBOT_EULER) -> np.ndarray:
    """Quaternions ``(..., 4)`` (x, y, z, w) → joint angles ``(..., 3)``."""
    quat = np.asarray(quat, dtype=float)
    out = Rotation.from_quat(quat.reshape(-1, 4)).as_euler(seq)
    return out.reshape(quat.shape[:-1] + (3,))


def canonical_quat(quat: np.ndarray) -> np.ndarray:
    """Flip quaternions to the hemisphere ``w >= 0`` (same rotation, unique sign)."""
    quat = np.array(quat, dtype=float, copy=True)
    flip = quat[..., 3] < 0
    quat[flip] *= -1.0
    return quat


def continuous_quat(quat: np.ndarray) -> np.ndarray:
    """Choose each quaternion's sign so consecutive samples are in the same hemisphere.

    ``q`` and ``-q`` are the same rotation; interpolation and filtering need a continuous sign.
    Vectorised: a sign flip is needed where the dot product with the previous sample is negative,
    and flips accumulate along the time axis (axis 0).
    """
    quat = np.asarray(quat, dtype=float)
    if len(quat) < 2:
        return quat.copy()
    dots = np.einsum("...i,...i->...", quat[1:], quat[:-1])
    flips = np.concatenate(
        [np.zeros((1,) + dots.shape[1:], dtype=int), np.cumsum(dots < 0, axis=0)]
    )
    sign = np.where(flips % 2 == 1, -1.0, 1.0)
    return quat * sign[..., None]


def geodesic_angle(a: Rotation, b: Rotation) -> np.ndarray:
    """Angle (rad) of the rotation taking ``a`` to ``b``, per element, in ``[0, π]``."""
    return (a.inv() * b).magnitude()


def matrix_to_6d(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` → 6D ``(..., 6)``: first two columns, column-major."""
    matrix = np.asarray(matrix)
    return np.concatenate([matrix[..., :, 0], matrix[..., :, 1]], axis=-1)


SIXD_EPS = 1e-6
"""Below this (relative) length a 6D column carries no direction: the map falls back."""


def sixd_to_matrix(six: np.ndarray) -> np.ndarray:
    """6D ``(..., 6)`` → rotation matrices ``(..., 3, 3)`` by Gram–Schmidt (Zhou et al.).

    Total: every input gives a rotation (orthonormal, det +1). Each column is first scaled by its
    largest entry, so huge values do not overflow. Where the first column has no direction (zero,
    NaN or infinite) it falls back to the x axis; where the second has none, or is parallel
    to the first, it falls back to the coordinate axis least aligned with the first column. A
    network early in training (or a degenerate output) therefore never stops a metric or a stream.
    """
    six = np.asarray(six, dtype=float)
    a1, a2 = six[..., 0:3], six[..., 3:6]
    # the plain map first (the streaming hot path); rows without a direction are redone below
    with np.errstate(all="ignore"):
        n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
        b1 = a1 / n1
        a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
        n2 = np.linalg.norm(a2p, axis=-1, keepdims=True)
        b2 = a2p / n2
        m2 = np.abs(a2).max(axis=-1, keepdims=True)
        # NaN anywhere fails the first test, an infinite or overflowing norm the second, a zero or
        # underflowing one (squares below the smallest normal float) the third
        good = (n2 > SIXD_EPS * m2) & np.isfinite(n1 * n2) & (np.minimum(n1, m2) > _TINY)
    if not good.all():
        bad = ~good[..., 0]
        b1[bad], b2[bad] = _careful(a1[bad], a2[bad])
    return np.stack([b1, b2, _cross(b1, b2)], axis=-1)


_I, _J = np.array([1, 2, 0]), np.array([2, 0, 1])
_TINY = 1e-150  # squares of smaller values underflow: such a column is first rescaled


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of ``(..., 3)`` arrays (about 3× faster on the small arrays of a stream)."""
    return a[..., _I] * b[..., _J] - a[..., _J] * b[..., _I]


def _careful(a1: np.ndarray, a2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gram–Schmidt of ``(M, 3)`` column pairs, with the fallbacks of :func:`sixd_to_matrix`."""
    b1 = _unit_or(a1, np.broadcast_to([1.0, 0.0, 0.0], a1.shape))
    a2 = _scaled(a2)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    # the axis least aligned with b1 is at least 1/sqrt(3) away from it: always a direction
    axis = np.eye(3)[np.argmin(np.abs(b1), axis=-1)]
    axis_p = axis - np.sum(b1 * axis, axis=-1, keepdims=True) * b1
    b2 = _unit_or(a2p, axis_p, scale=False)  # a2 is scaled: |a2p| is sin(angle) × O(1)
    return b1, b2


def _scaled(v: np.ndarray) -> np.ndarray:
    """``v`` divided by its largest absolute entry (non-finite rows become 0: no direction)."""
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(v).all(axis=-1, keepdims=True)
        v = np.where(finite, v, 0.0)
        m = np.abs(v).max(axis=-1, keepdims=True)
        return v / np.where(m > 0, m, 1.0)


def _unit_or(v: np.ndarray, fallback: np.ndarray, *, scale: bool = True) -> np.ndarray:
    """``v`` normalised, or ``fallback`` normalised where ``v`` has no direction."""
    if scale:
        v = _scaled(v)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    good = n > SIXD_EPS
    fb = fallback / np.linalg.norm(fallback, axis=-1, keepdims=True)
    return np.where(good, v / np.where(good, n, 1.0), fb)


def sixd_to_matrix_single(six: np.ndarray) -> np.ndarray:
    """One 6D vector → ``(3, 3)``: :func:`sixd_to_matrix` in scalar arithmetic (the streaming hot
    path, several times faster than the vectorised call on one vector; the tests keep them
    equal)."""
    a1x, a1y, a1z, a2x, a2y, a2z = (float(x) for x in six)
    n1 = math.sqrt(a1x * a1x + a1y * a1y + a1z * a1z)
    if not _TINY < n1 < math.inf:  # zero, NaN, infinite, over- or underflowing: careful path
        return sixd_to_matrix(np.asarray(six, dtype=float))
    b1x, b1y, b1z = a1x / n1, a1y / n1, a1z / n1
    d = b1x * a2x + b1y * a2y + b1z * a2z
    px, py, pz = a2x - d * b1x, a2y - d * b1y, a2z - d * b1z
    n2 = math.sqrt(px * px + py * py + pz * pz)
    m2 = max(abs(a2x), abs(a2y), abs(a2z))
    if not (n2 < math.inf and n2 > SIXD_EPS * m2 and m2 > _TINY):
        return sixd_to_matrix(np.asarray(six, dtype=float))
    b2x, b2y, b2z = px / n2, py / n2, pz / n2
    b3x, b3y, b3z = b1y * b2z - b1z * b2y, b1z * b2x - b1x * b2z, b1x * b2y - b1y * b2x
    return np.array([[b1x, b2x, b3x], [b1y, b2y, b3y], [b1z, b2z, b3z]])


def relative_rotation(base_quat: np.ndarray, moving_quat: np.ndarray) -> np.ndarray:
    """Orientation of the moving frame in the base frame: ``R_base⁻¹ · R_moving`` (x, y, z, w)."""
    rel = Rotation.from_quat(np.asarray(base_quat).reshape(-1, 4)).inv() * Rotation.from_quat(
        np.asarray(moving_quat).reshape(-1, 4)
    )
    return rel.as_quat()


# ---- matrix / quaternion / Euler round trips (added for the estimators; torch-free) ------------


def euler_to_matrix(q: np.ndarray, seq: str = ROBOT_EULER) -> np.ndarray:
    """Joint angles ``(..., 3)`` → rotation matrices ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=float)
    return euler_to_rotation(q, seq).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_euler(matrix: np.ndarray, seq: str = ROBOT_EULER) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` → joint angles ``(..., 3)`` in the rig's order."""
    matrix = np.asarray(matrix, dtype=float)
    out = Rotation.from_matrix(matrix.reshape(-1, 3, 3)).as_euler(seq)
    return out.reshape(matrix.shape[:-2] + (3,))


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` (x, y, z, w) → rotation matrices ``(..., 3, 3)``."""
    quat = np.asarray(quat, dtype=float)
    return Rotation.from_quat(quat.reshape(-1, 4)).as_matrix().reshape(quat.shape[:-1] + (3, 3))


def matrix_to_quat(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` → quaternions ``(..., 4)`` (x, y, z, w), ``w >= 0``."""
    matrix = np.asarray(matrix, dtype=float)
    quat = canonical_quat(Rotation.from_matrix(matrix.reshape(-1, 3, 3)).as_quat())
    return quat.reshape(matrix.shape[:-2] + (4,))


def sixd_to_quat(six: np.ndarray) -> np.ndarray:
    """6D ``(..., 6)`` → quaternions ``(..., 4)`` (x, y, z, w), ``w >= 0``, via Gram–Schmidt."""
    return matrix_to_quat(sixd_to_matrix(six))


def geodesic_angle_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between rotation matrices ``(..., 3, 3)``, per element, in ``[0, π]``.

    From the trace of ``aᵀ·b`` (clipped), so it is vectorised without building Rotation objects;
    accurate to ~1e-7 rad near 0, which is far below any error this project reports.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    trace = np.einsum("...ij,...ij->...", a, b)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) to ``[-π, π)``: the difference of two Euler angles, taken the short way."""
    return (np.asarray(x, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def compose_quat(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` of ``p · q`` (apply ``q``, then ``p``): the Hamilton product,
    normalised.

    The same arithmetic, in the same order, as :class:`Rotation`'s ``*`` on rotations that hold
    ``p`` and ``q``, so the result is the same to the last bit (the tests keep them equal), at a
    fraction of its cost: scipy's composition takes about half a microsecond per rotation, which
    the simulator, composing thousands of rotations per simulated second, cannot afford.
    Broadcasts like numpy (one rotation with many).
    """
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    px, py, pz, pw = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[..., 0] = pw * qx + qw * px + (py * qz - pz * qy)
    out[..., 1] = pw * qy + qw * py + (pz * qx - px * qz)
    out[..., 2] = pw * qz + qw * pz + (px * qy - py * qx)
    out[..., 3] = pw * qw - px * qx - py * qy - pz * qz
    x, y, z, w = out[..., 0], out[..., 1], out[..., 2], out[..., 3]
    out /= np.sqrt(x * x + y * y + z * z + w * w)[..., None]
    return out


def compose(*rotations: Rotation) -> Rotation:
    """``a * b * c …`` of :class:`Rotation` objects (each single or of one common length N),
    through :func:`compose_quat`: the same result to the last bit, at about half the cost of
    scipy's ``*`` on long arrays (calibration composes a few hundred thousand rotations a pass)."""
    quat = rotations[0].as_quat()
    for r in rotations[1:]:
        quat = compose_quat(quat, r.as_quat())
    if all(r.single for r in rotations):
        return Rotation(quat, normalize=False)
    return rotation_of_quat(quat)


def rotation_of_quat(quat: np.ndarray) -> Rotation:
    """A :class:`Rotation` holding exactly the unit quaternions ``quat`` ``(N, 4)``, e.g. those of
    :func:`compose_quat` (``Rotation.from_quat`` would normalise them once more, which can move the
    last bit and so every result computed from them)."""
    return Rotation(np.asarray(quat, dtype=float).reshape(-1, 4), normalize=False)
