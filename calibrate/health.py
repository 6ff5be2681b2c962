"""Health: per-stream timing, the flag bits, the vectorised spike test, tracker validity.

Everything is vectorised over whole streams. Flagged samples are *kept* and marked (the dataset's
``mag_s{k}_ok`` is ``False``), never removed: the models must learn to live with faults.

Magnetic flags per sensor and sample (bits in :data:`FLAG_NAMES`): ``missing``,
``error_value``, ``saturated``, ``frozen``, ``spike``, ``driver_status`` (any other status bit
the driver set: parity, a reset before the reading). Their rules learn from the log itself
(the sensors' step, noise floor and update rate): :mod:`joint_calib.calibrate.cleaning`.

The spike test (:func:`spike_flags`) is a robust (Hampel) outlier test. A reading is a spike when
it jumps out and back (two opposite jumps, both above the floor, which the cleaning sets at a few
learned steps and many noise floors) and stands out from the running median of its neighbours by
more than the floor; or, alone, when its distance from that median exceeds three times
``sigmas`` robust standard deviations (MAD × 1.4826) of the residual, where the scale is local
(it grows during fast motion) but never below the whole log's. Absolute, so it works near zero
field, unlike the robot's relative-change rule.

Trackers: invalid poses, non-OK tracking results, jumps (the relative orientation moving faster
than the joint can), settling after a tracking loss, quaternion sign flips.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib import sensors
from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    TRACKING_RUNNING_OK,
)
from joint_calib.rotations import compose

ERROR_VALUE_MT = sensors.TLE493D_W2B6.error_value_mT("12bit")
"""The TLE493D's constant bad reading: -2048 LSB × 0.13 mT/LSB on every axis."""
SPIKE_WINDOW = 7
"""Running-median window (samples) of the Hampel test."""
SPIKE_SCALE_WINDOW = 65
"""Default window (samples) of the local robust scale; the cleaning passes about 1 s of readings."""
SPIKE_SIGMAS = 8.0
SPIKE_FLOOR_MT = 0.5
"""Default floor (mT) of the spike threshold; the cleaning passes a few learned steps per axis."""
GAP_PERIODS = 1.5
"""An interval longer than this many nominal periods means samples were dropped."""

FLAG_MISSING = 1 << 0
FLAG_ERROR_VALUE = 1 << 1
FLAG_SATURATED = 1 << 2
FLAG_FROZEN = 1 << 3
FLAG_SPIKE = 1 << 4
FLAG_DRIVER = 1 << 5  # any other status bit the driver set (parity, reset, unknown)
FLAG_NAMES = {
    FLAG_MISSING: "missing",
    FLAG_ERROR_VALUE: "error_value",
    FLAG_SATURATED: "saturated",
    FLAG_FROZEN: "frozen",
    FLAG_SPIKE: "spike",
    FLAG_DRIVER: "driver_status",
}
KNOWN_STATUS = SENSOR_MISSING | SENSOR_ERROR_VALUE | SENSOR_SATURATED | SENSOR_FROZEN

TRACKER_INVALID = 1 << 0  # a pose invalid / not connected
TRACKER_NOT_OK = 1 << 1  # tracking result other than Running_OK
TRACKER_JUMP = 1 << 2  # moved faster than the joint can
TRACKER_SETTLING = 1 << 3  # shortly after a tracking loss (offset jumps decay here)
TRACKER_FLAG_NAMES = {
    TRACKER_INVALID: "invalid",
    TRACKER_NOT_OK: "not_ok",
    TRACKER_JUMP: "jump",
    TRACKER_SETTLING: "settling",
}


# ---- stream timing ---------------------------------------------------------------------------


def stream_health(
    publish_ns: np.ndarray, log_ns: np.ndarray | None = None, nominal_hz: float | None = None
) -> dict[str, Any]:
    """Rate, jitter, gaps, duplicates and non-monotonic times of one stream.

    ``publish_ns`` is the source's sample time (in receive order), ``log_ns`` the receive time.
    Jitter is the spread of the sample interval (ms) and, with ``log_ns``, of ``log - publish``
    (receive minus sample time, ms, robust std; its median mixes the transport delay with the
    source clock's offset).
    """
    t = np.asarray(publish_ns, dtype=np.int64)
    n = len(t)
    out: dict[str, Any] = {"count": int(n)}
    if n < 2:
        out.update(
            rate_hz=None,
            period_ms=None,
            jitter_ms=None,
            gaps=0,
            dropped=0,
            duplicates=0,
            non_monotonic=0,
            duration_s=0.0,
        )
        return out
    non_monotonic = int(np.sum(np.diff(t) < 0))
    dt = np.diff(np.sort(t)).astype(np.float64)  # gaps and duplicates regardless of arrival order
    pos = dt[dt > 0]
    period = 1e9 / nominal_hz if nominal_hz else (float(np.median(pos)) if len(pos) else 0.0)
    gaps = dt > GAP_PERIODS * period if period > 0 else np.zeros(len(dt), bool)
    regular = (dt > 0) & ~gaps
    duration = (t.max() - t.min()) / 1e9
    out.update(
        rate_hz=round((n - 1) / duration, 4) if duration > 0 else None,
        period_ms=round(period / 1e6, 4),
        jitter_ms=round(float(np.std(dt[regular])) / 1e6, 5) if regular.any() else 0.0,
        gaps=int(gaps.sum()),
        longest_gap_ms=round(float(dt.max()) / 1e6, 3),
        dropped=int(np.sum(np.round(dt[gaps] / period) - 1)) if period > 0 else 0,
        duplicates=int(np.sum(dt == 0)),
        non_monotonic=non_monotonic,
        duration_s=round(duration, 3),
    )
    if log_ns is not None and len(log_ns) == n:
        delay = (np.asarray(log_ns, np.int64) - t).astype(np.float64) / 1e6
        med = float(np.median(delay))
        out["receive_minus_publish_ms"] = round(med, 4)
        out["receive_jitter_ms"] = round(1.4826 * float(np.median(np.abs(delay - med))), 5)
    return out


# ---- magnetic ----------------------------------------------------------------------------------


@dataclass
class MagneticFlags:
    """Per sensor and sample flags, ``(N, S)`` uint8 of ``FLAG_*`` bits.

    ``missing_axes`` ``(S, 3)`` bool: axes that read one constant while their sensor's other axes
    change (a dead axis). Such an axis is ``missing`` on every reading; so is its sensor's
    reading as a whole in ``flags`` (a model takes a sensor's three axes together, so it cannot
    use the other two alone). ``axis_flags`` ``(N, S, 3)`` are the flags per axis: the sensor's
    other flags on every axis, ``missing`` on the dead axes only."""

    flags: np.ndarray
    missing_axes: np.ndarray | None = None
    axis_flags: np.ndarray | None = None

    @property
    def ok(self) -> np.ndarray:
        """``(N, S)`` bool, ``True`` where the reading is usable."""
        return self.flags == 0

    def per_axis(self) -> np.ndarray:
        """``(N, S, 3)`` uint8 flags of each axis (the sensor's flags where none were given)."""
        if self.axis_flags is not None:
            return self.axis_flags
        return np.repeat(self.flags[:, :, None], 3, axis=2)

    def counts(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        axes = self.per_axis() if self.missing_axes is not None else None
        for k in range(self.flags.shape[1]):
            col = self.flags[:, k]
            out[f"s{k}"] = {
                name: int(np.count_nonzero(col & bit)) for bit, name in FLAG_NAMES.items()
            }
            out[f"s{k}"]["any"] = int(np.count_nonzero(col))
            if axes is not None and self.missing_axes is not None and self.missing_axes[k].any():
                out[f"s{k}"]["axes"] = {
                    a: {
                        "missing": int(np.count_nonzero(axes[:, k, i] & FLAG_MISSING)),
                        "any": int(np.count_nonzero(axes[:, k, i])),
                    }
                    for i, a in enumerate("xyz")
                }
        return out

    def fraction_flagged(self) -> float:
        return float(np.mean(self.flags != 0)) if self.flags.size else 0.0


def running_median(values: np.ndarray, window: int, *, everywhere: bool = False) -> np.ndarray:
    """Centred running median over axis 0 of ``(N, C)`` values.

    NaN (already-flagged readings) are first filled by linear interpolation between the finite
    neighbours, so they take no part as outliers and do not bend a ramp (a repeated neighbour
    would shift the median of a fast motion by a step); NaN stays NaN in the output unless
    ``everywhere``. The ends repeat the first and last value (``scipy.ndimage.median_filter``'s
    ``mode="nearest"``). An odd window's median is one of its values, picked by ``np.partition``
    from the windows of a strided view: the same value as ``median_filter`` picks, as fast on the
    cleaning's three columns at a time, without scipy.ndimage's ~35 ms import; an even window
    (whose rank and centre are scipy's conventions) goes to scipy.
    """
    finite = np.isfinite(values)
    filled = _interpolated(values)
    if window % 2 == 0 or window < 1 or len(filled) == 0:
        from scipy.ndimage import median_filter

        med = median_filter(filled, size=(window, 1), mode="nearest")
    else:
        from numpy.lib.stride_tricks import sliding_window_view

        h = window // 2
        padded = np.concatenate([filled[:1].repeat(h, 0), filled, filled[-1:].repeat(h, 0)])
        windows = sliding_window_view(padded, window, axis=0)  # (N, C, window), no copy
        med = np.ascontiguousarray(np.partition(windows, h, axis=-1)[..., h])
    return med if everywhere else np.where(finite, med, np.nan)


def _interpolated(values: np.ndarray) -> np.ndarray:
    """``(N, C)`` values with NaN replaced by linear interpolation between finite neighbours
    (0 for a column without any)."""
    finite = np.isfinite(values)
    filled = np.array(values, dtype=np.float64, copy=True)
    rows = np.arange(len(values))
    for c in range(values.shape[1]):  # one pass per sensor axis, not per sample
        good = finite[:, c]
        if good.all():
            continue
        filled[:, c] = np.interp(rows, rows[good], values[good, c]) if good.any() else 0.0
    return filled


def block_scale(values: np.ndarray, block: int) -> np.ndarray:
    """A local robust scale per sample: the median of ``values`` (N, C) over blocks of ``block``
    samples, the largest of a block and its two neighbours (so a fast stretch that starts near a
    block edge is covered), repeated back to every sample."""
    import warnings

    n, c = values.shape
    nb = -(-n // block)
    padded = np.full((nb * block, c), np.nan)
    padded[:n] = values
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks are expected: NaN scale
        med = _nanmedian_blocks(padded.reshape(nb, block, c))
        ext = np.pad(med, ((1, 1), (0, 0)), constant_values=np.nan)
        wide = np.nanmax(np.stack([ext[:-2], ext[1:-1], ext[2:]]), axis=0)
    return np.repeat(wide, block, axis=0)[:n]


def _nanmedian_blocks(x: np.ndarray) -> np.ndarray:
    """``np.nanmedian(x, axis=1)`` of ``(blocks, n, C)``: blocks without NaN by ``np.median`` (the
    same middle values: numpy's NaN-aware median of short rows goes through masked arrays, ~5x
    slower), the few with NaN (flagged readings, the padded last block) by ``np.nanmedian``."""
    has_nan = np.isnan(x).any(axis=(1, 2))
    out = np.median(x, axis=1)
    if has_nan.any():
        out[has_nan] = np.nanmedian(x[has_nan], axis=1)
    return out


def spike_flags(
    field_mT: np.ndarray,
    usable: np.ndarray,
    *,
    sigmas: float = SPIKE_SIGMAS,
    floor_mT: float | np.ndarray = SPIKE_FLOOR_MT,
    window: int = SPIKE_WINDOW,
    scale_window: int = SPIKE_SCALE_WINDOW,
) -> np.ndarray:
    """Hampel spikes on the field and on its rate of change; ``(N, S)`` bool.

    ``usable`` marks readings that take part (already-flagged ones are ignored as neighbours);
    ``floor_mT`` is the smallest threshold, one number or one per sensor axis ``(S * 3,)``. Two
    passes: the second takes its running medians and scales without the first pass's spikes, so
    a spike's neighbours, whose median it shifted by a step of the motion, are not flagged.
    """
    n, s, _ = field_mT.shape
    x = field_mT.reshape(n, s * 3).astype(np.float64)
    x[~np.repeat(usable, 3, axis=1)] = np.nan
    floor = np.broadcast_to(np.asarray(floor_mT, np.float64), (s * 3,))
    first = np.asarray(
        _spike_pass(x, x, sigmas, floor, window, scale_window).reshape(n, s, 3).any(axis=-1)
    )
    if not first.any():
        return first
    basis = x.copy()
    basis[np.repeat(first, 3, axis=1)] = np.nan
    second = _spike_pass(x, basis, sigmas, floor, window, scale_window).reshape(n, s, 3)
    return np.asarray(second.any(axis=-1))


def _spike_pass(
    x: np.ndarray,
    basis: np.ndarray,
    sigmas: float,
    floor: np.ndarray,
    window: int,
    scale_window: int,
) -> np.ndarray:
    """One pass of the test on ``x`` ``(N, C)``; medians and scales from ``basis``.

    The test is column by column, so it runs a sensor (three columns) at a time: at once, an
    hour's log would hold a dozen ``(N, C)`` float temporaries, a few hundred MB."""
    import warnings

    any_finite = bool(np.isfinite(basis).any())
    out = np.empty(x.shape, bool)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a sensor with no usable reading: NaN
        for a in range(0, x.shape[1], 3):
            cols = slice(a, a + 3)
            out[:, cols] = _spike_test(
                np.ascontiguousarray(x[:, cols]),
                np.ascontiguousarray(basis[:, cols]),
                sigmas,
                floor[cols],
                window,
                scale_window,
                any_finite,
            )
    return out


def _spike_test(
    x: np.ndarray,
    basis: np.ndarray,
    sigmas: float,
    floor: np.ndarray,
    window: int,
    scale_window: int,
    any_finite: bool,
) -> np.ndarray:
    """The test on some columns; ``any_finite``: whether any column of the whole log has a
    usable reading (else the global scale is 0)."""
    c = x.shape[1]
    # 1) distance from a running median of the neighbours (a median ignores one outlier)
    med = running_median(basis, window, everywhere=True)
    absr = np.abs(x - med)
    base_r = np.abs(basis - med)
    # local robust scale: block median of |residual| (≈ MAD); grows during fast motion
    local = 1.4826 * block_scale(base_r, scale_window)
    glob = 1.4826 * np.nanmedian(base_r, axis=0) if any_finite else np.zeros(c)
    scale = np.fmax(local, glob[None, :])
    thresh = np.fmax(sigmas * scale, floor[None, :])
    field_out = np.nan_to_num(absr, nan=0.0) > np.nan_to_num(thresh, nan=np.inf)
    # 2) rate of change: a spike is a jump out and a jump back, opposite and both above the floor
    # (a few steps and many noise floors: no motion of a joint reverses that fast), with a second
    # difference of twice the floor; a step (e.g. a frozen run ending) is one jump only.
    xf = _interpolated(x)  # a flagged neighbour is bridged, not a gap that hides the jump back
    d = np.diff(xf, axis=0)
    d2 = np.abs(xf[2:] - 2 * xf[1:-1] + xf[:-2])
    jump = np.abs(d) > floor[None, :]
    rate_out = np.zeros_like(field_out)
    # sample i (1..n-2): d[i-1] = x[i]-x[i-1] and d[i] = x[i+1]-x[i] opposite and large
    rate_out[1:-1] = (
        jump[:-1] & jump[1:] & (np.sign(d[:-1]) == -np.sign(d[1:])) & (d2 > 2 * floor[None, :])
    )
    out_and_back = rate_out & (np.nan_to_num(absr, nan=0.0) > floor[None, :])
    # a lone reading far beyond the local robust scale is a spike even without the jump back
    return out_and_back | (field_out & (absr > 3 * thresh))


# ---- trackers ----------------------------------------------------------------------------------


@dataclass
class TrackerHealth:
    """Per-poll validity of the relative orientation."""

    flags: np.ndarray  # (N,) uint8 TRACKER_* bits
    quat: np.ndarray  # (N, 4) relative orientation, sign made continuous
    sign_flips: int
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def valid(self) -> np.ndarray:
        return self.flags == 0


def angular_speed(t_ns: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Geodesic speed (rad/s) between consecutive orientations, ``(N-1,)``."""
    if len(t_ns) < 2:
        return np.zeros(0)
    r = Rotation.from_quat(quat)
    ang = compose(r[:-1].inv(), r[1:]).magnitude()
    dt = np.diff(t_ns).astype(np.float64) / 1e9
    return ang / np.where(dt > 0, dt, np.nan)


def tracker_health(
    t_ns: np.ndarray,
    rel_quat: np.ndarray,
    pose_valid: np.ndarray,
    tracking_result: np.ndarray,
    connected: np.ndarray | None = None,
    *,
    max_speed_rad_s: float = 2.5,
    settle_s: float = 1.0,
    noise_rad: float = 0.002,
) -> TrackerHealth:
    """Flag polls whose relative orientation cannot be trusted.

    ``max_speed_rad_s`` bounds how fast the joint can turn (a faster relative orientation is a
    tracking jump). After every tracking loss, polls for ``settle_s`` are marked settling if the
    pose on reacquisition jumped (Vive trackers are known to come back with an offset that then
    decays); reacquisitions that land where the motion predicts are not marked.
    """
    t_ns = np.asarray(t_ns, np.int64)
    n = len(t_ns)
    flags = np.zeros(n, np.uint8)
    pv = np.asarray(pose_valid, bool).reshape(n, -1)
    if connected is not None:
        pv = pv & np.asarray(connected, bool).reshape(n, -1)
    flags[~pv.all(axis=1)] |= TRACKER_INVALID
    flags[~(np.asarray(tracking_result).reshape(n, -1) == TRACKING_RUNNING_OK).all(axis=1)] |= (
        TRACKER_NOT_OK
    )
    quat = np.asarray(rel_quat, float)
    norm = np.linalg.norm(quat, axis=1)
    bad_q = ~np.isfinite(norm) | (np.abs(norm - 1) > 1e-3)
    flags[bad_q] |= TRACKER_INVALID
    quat = np.where(
        bad_q[:, None], np.array([0.0, 0.0, 0.0, 1.0]), quat / np.where(bad_q, 1, norm)[:, None]
    )
    raw_dots = np.einsum("ij,ij->i", quat[1:], quat[:-1]) if n > 1 else np.zeros(0)
    sign_flips = int(np.sum(raw_dots < -0.5))
    quat = _continuous(quat)

    # jumps: speed between consecutive *good* polls beyond what the joint can do (+ noise)
    good = np.flatnonzero(flags == 0)
    if len(good) > 1:
        tg = t_ns[good]
        r = Rotation.from_quat(quat[good])
        ang = compose(r[:-1].inv(), r[1:]).magnitude()
        dt = np.diff(tg) / 1e9
        jump = ang > max_speed_rad_s * dt + 5 * noise_rad
        flags[good[1:][jump]] |= TRACKER_JUMP
        # settling after a loss: Vive trackers come back with an offset that then decays, and a
        # short loss can hide a jump that the speed test cannot see (the joint may legitimately
        # move far during the gap), so the polls within settle_s of every reacquisition are marked.
        lost_before = np.zeros(len(good), bool)
        lost_before[1:] = np.diff(good) > 1
        if good[0] > 0:
            lost_before[0] = True
        reacq = np.flatnonzero(lost_before)
        if len(reacq) and settle_s > 0:
            idx_end = np.searchsorted(t_ns, tg[reacq] + int(settle_s * 1e9))
            mark = np.zeros(n + 1, np.int32)
            np.add.at(mark, good[reacq], 1)
            np.add.at(mark, idx_end, -1)
            flags[np.cumsum(mark[:n]) > 0] |= TRACKER_SETTLING
    summary = {
        "polls": int(n),
        "valid_percent": round(100.0 * float(np.mean(flags == 0)), 3) if n else 0.0,
        **{name: int(np.count_nonzero(flags & bit)) for bit, name in TRACKER_FLAG_NAMES.items()},
        "quaternion_sign_flips": sign_flips,
    }
    return TrackerHealth(flags, quat, sign_flips, summary)


def _continuous(quat: np.ndarray) -> np.ndarray:
    from joint_calib.rotations import continuous_quat

    return continuous_quat(quat)
