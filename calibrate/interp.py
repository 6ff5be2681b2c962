"""Interpolation of orientation streams at arbitrary times (vectorised SLERP) and small helpers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.rotations import compose


def bracket(
    t_src: np.ndarray, t_query: np.ndarray, max_gap_ns: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each query time: index ``i`` with ``t_src[i] <= t < t_src[i+1]``, fraction, and ok.

    ``ok`` is ``False`` outside the source's time span and where the bracketing samples are more
    than ``max_gap_ns`` apart (never interpolate across a gap). A query that hits a source time
    exactly is fine (fraction 0, or 1 at the very last sample).
    """
    t_src = np.asarray(t_src, np.int64)
    t_query = np.asarray(t_query, np.int64)
    n = len(t_src)
    if n < 2:
        z = np.zeros(len(t_query), np.int64)
        ok = (n == 1) & (t_query == (t_src[0] if n else 0))
        return z, np.zeros(len(t_query)), ok
    i = np.searchsorted(t_src, t_query, side="right") - 1
    last = t_query == t_src[-1]
    i = np.where(last, n - 2, i)
    inside = (i >= 0) & (i <= n - 2)
    ic = np.clip(i, 0, n - 2)
    span = (t_src[ic + 1] - t_src[ic]).astype(np.float64)
    frac = np.where(span > 0, (t_query - t_src[ic]) / np.where(span > 0, span, 1.0), 0.0)
    ok = inside & (span <= max_gap_ns) & (span > 0)
    return ic, np.clip(frac, 0.0, 1.0), ok


def slerp(
    t_src: np.ndarray, quat_src: np.ndarray, t_query: np.ndarray, max_gap_ns: float
) -> tuple[np.ndarray, np.ndarray]:
    """Spherical linear interpolation of orientations ``(N, 4)`` at ``t_query``.

    Returns ``(quat (M, 4), ok (M,))``; rows that are not ok hold the nearest source orientation
    (never used as ground truth; ``ok`` says so). Sign-agnostic: the shortest arc is taken.
    """
    i, frac, ok = bracket(t_src, t_query, max_gap_ns)
    if len(quat_src) < 2:
        out = (
            np.tile(np.asarray(quat_src, float).reshape(-1, 4)[:1], (len(t_query), 1))
            if len(quat_src)
            else np.tile([0.0, 0.0, 0.0, 1.0], (len(t_query), 1))
        )
        return out, ok
    r0 = Rotation.from_quat(quat_src[i])
    r1 = Rotation.from_quat(quat_src[i + 1])
    delta = compose(r0.inv(), r1).as_rotvec()
    out = compose(r0, Rotation.from_rotvec(delta * frac[:, None])).as_quat()
    return out, ok


def linear(
    t_src: np.ndarray, values: np.ndarray, t_query: np.ndarray, max_gap_ns: float
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``(N, D)`` values; same ``ok`` rule as :func:`slerp`."""
    values = np.asarray(values, float)
    i, frac, ok = bracket(t_src, t_query, max_gap_ns)
    if len(values) < 2:
        return np.full((len(t_query),) + values.shape[1:], np.nan), ok
    f = frac.reshape((-1,) + (1,) * (values.ndim - 1))
    return values[i] * (1 - f) + values[i + 1] * f, ok


def nominal_period_ns(t_ns: np.ndarray) -> float:
    """Median positive interval of a stream (ns); 0 if it has fewer than two samples."""
    dt = np.diff(np.asarray(t_ns, np.int64))
    dt = dt[dt > 0]
    return float(np.median(dt.astype(np.float64))) if len(dt) else 0.0


def autocorr_time(x: np.ndarray, max_lag: int | None = None) -> float:
    """Integrated autocorrelation time (in samples, >= 1) of a residual series.

    Used to inflate least-squares uncertainties for correlated residuals: the effective number of
    independent samples is ``N / tau``. Sums the autocorrelation up to its first negative value.
    """
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n < 8:
        return 1.0
    x = x - x.mean()
    var = float(np.dot(x, x))
    if var <= 0:
        return 1.0
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(x, nfft)
    acf = np.fft.irfft(f * np.conj(f), nfft)[: max_lag or n // 4] / var
    neg = np.flatnonzero(acf <= 0)
    stop = neg[0] if len(neg) else len(acf)
    return float(max(1.0, 2.0 * acf[1:stop].sum() + 1.0))


def euler_rotation(seq: str, angles: np.ndarray) -> Rotation:
    """``Rotation.from_euler(seq, angles)`` (radians, ``(N, 3)``) in numpy: the same arithmetic
    in the same order as scipy's (one elementary quaternion per axis, composed left to right for
    an intrinsic sequence, right to left for an extrinsic one), so the same quaternions to the
    last bit (a test keeps them equal), at about an eighth of scipy 1.17's cost, which is ~3 µs a
    rotation: the mounting's closed form converts 70,000 of them per log. Anything else (one
    rotation, another shape, a sequence scipy would refuse) goes to scipy as it is."""
    a = np.asarray(angles)
    lower = seq.lower()
    if (
        a.ndim != 2
        or a.shape[1] != 3
        or a.dtype != np.float64
        or len(seq) != 3
        or not (seq.islower() or seq.isupper())
        or set(lower) - set("xyz")
        or lower[0] == lower[1]
        or lower[1] == lower[2]
    ):
        return Rotation.from_euler(seq, angles)
    quat = _elementary_quat("xyz".index(lower[0]), a[:, 0])
    for k in (1, 2):
        step = _elementary_quat("xyz".index(lower[k]), a[:, k])
        quat = _compose_raw(quat, step) if seq.isupper() else _compose_raw(step, quat)
    return Rotation(quat, normalize=False, copy=False)


def _elementary_quat(axis: int, angle: np.ndarray) -> np.ndarray:
    quat = np.zeros((len(angle), 4))
    quat[:, 3] = np.cos(angle / 2.0)
    quat[:, axis] = np.sin(angle / 2.0)
    return quat


def _compose_raw(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The Hamilton product ``p · q`` as scipy's ``from_euler`` forms it (not normalised)."""
    cross = np.cross(p[:, :3], q[:, :3])
    out = np.empty_like(p)
    for k in range(3):
        out[:, k] = p[:, 3] * q[:, k] + q[:, 3] * p[:, k] + cross[:, k]
    out[:, 3] = p[:, 3] * q[:, 3] - p[:, 0] * q[:, 0] - p[:, 1] * q[:, 1] - p[:, 2] * q[:, 2]
    return out
