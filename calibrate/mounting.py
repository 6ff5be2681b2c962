"""The two tracker mounting rotations and the robot's response, from trackers and targets.

Model (the joint's frames): the relative tracker orientation is ``R_rel(t) = X · R(q(t)) · Y`` with
``X`` = base tracker → joint base (socket) frame, ``Y`` = moving link (ball) → moving tracker,
``R(q)`` the joint rotation in the rig's Euler convention. ``q(t)`` is unknown; what we have is
the commanded targets. The robot follows them with a dead time ``delay`` (on the tracker clock:
command publish time → tracker stamp, so it includes the trackers' latency), a first-order lag
``tau`` (exact response to the zero-order-hold command) and a *tracking error* ``e(t)`` of a few
hundredths of a radian that varies slowly (periods of seconds) and averages to zero::

    q(t) = response(targets; delay, tau)(t) + e(t)

Solve:

1. **Closed form** (hand-eye style) on a grid of delays: relative motions between pairs of
   samples, ``R_rel,i⁻¹ R_rel,j = Y⁻¹ (R_i⁻¹ R_j) Y``, give ``Y`` by Kabsch on their rotation
   vectors; then ``X`` is the chordal mean of ``R_rel,i Y⁻¹ R_i⁻¹``; one alternation.
2. **Robust nonlinear least squares** (``scipy.optimize.least_squares``, ``soft_l1``) over
   ``X``, ``Y``, ``delay``, ``tau``. Residuals are in *joint-angle space*,
   ``euler(X⁻¹ R_rel Y⁻¹) − response``: that is where the tracking error is zero-mean, so the
   mean that fixes the zero pose is unbiased there (a mean of rotation residuals is not: it
   picks up the error's second-order terms and the configuration-dependent Jacobian).
3. The slowly varying tracking error is modelled, not averaged: the residual is projected off a
   cubic B-spline in time (knots every ``error_knot_s``) constrained to zero mean. The spline
   soaks up ``e(t)`` — which would otherwise leak into ``X``/``Y`` through its correlation with
   the configuration over a finite log — while the mounting's signature, which changes with
   every change of direction of the joint, stays in the residual. The zero-mean constraint keeps
   the parts of ``X``/``Y`` that act like a constant joint-angle offset (the zero pose) tied to
   the mean of the targets.

Uncertainties come from the Jacobian at the solution, with the residual variance inflated by the
residuals' integrated autocorrelation time (they are not independent from poll to poll). A
motion that leaves a direction of ``X``/``Y`` poorly determined (the joint turned about one or
two axes only) raises an excitation warning naming the weakest direction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.rotations import compose

from .interp import autocorr_time, euler_rotation

Residual = Callable[[np.ndarray], np.ndarray]
"""Residuals of the fit at a parameter vector (X, Y corrections, delay, tau)."""

MAX_SAMPLES = 25_000
CLOSED_FORM_SAMPLES = 5_000
COARSE_SAMPLES = 8_100
ERROR_KNOT_S = 1.0
DELAY_GRID_S = np.arange(0.0, 0.42, 0.03)
SENSITIVITY_WARN = 0.15
"""Smallest acceptable RMS joint-angle change per radian of mounting error
(well excited ≈ 0.5–1)."""
SPAN_WARN_RAD = 0.3


@dataclass
class MountingRotations:
    """The two mounting rotations and their uncertainty, however they were found."""

    mount_base_quat: list[float]  # X (x, y, z, w)
    mount_moving_quat: list[float]  # Y
    mount_base_std_deg: list[float]  # 1-sigma per rotation-vector axis of X's correction
    mount_moving_std_deg: list[float]

    @property
    def X(self) -> Rotation:
        return Rotation.from_quat(self.mount_base_quat)

    @property
    def Y(self) -> Rotation:
        return Rotation.from_quat(self.mount_moving_quat)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class MountingEstimate(MountingRotations):
    """Result of the mounting calibration from targets (angles in degrees where named ``_deg``)."""

    delay_s: float
    delay_std_s: float
    tau_s: float
    tau_std_s: float
    residual_rms_deg: list[float]  # per joint angle, after the tracking-error model
    residual_median_deg: float  # geodesic
    residual_p95_deg: float
    tracking_error_rms_deg: list[float]  # the fitted slowly varying error, per joint angle
    samples: int
    outlier_percent: float
    sensitivity: list[float]  # singular values of the normalised Jacobian w.r.t. X, Y
    angle_span_rad: list[float]
    method: str
    warnings: list[str] = field(default_factory=list)
    closed_form: dict[str, Any] = field(default_factory=dict)


# ---- robot response --------------------------------------------------------------------------


def robot_response(
    t_cmd_ns: np.ndarray,
    q_cmd: np.ndarray,
    t_query_ns: np.ndarray,
    delay_s: float,
    tau_s: float,
    block: int = 4096,
) -> np.ndarray:
    """Exact first-order response to zero-order-hold commands, delayed; ``(M, 3)``.

    Command ``k`` holds from ``t_k + delay`` to ``t_{k+1} + delay``; the state starts at rest
    at the first command. Over an interval of length ``Δ`` the state follows
    ``x → u + (x − u)·exp(−Δ/τ)``; the recurrence is solved blockwise with cumulative products
    (vectorised, numerically safe: products never span more than ``block`` intervals).
    """
    t = np.asarray(t_cmd_ns, np.int64)
    u = np.asarray(q_cmd, float).reshape(-1, 3)
    if len(t) == 0 or tau_s <= 1e-6:
        return response_at(t, u, None, t_query_ns, delay_s, tau_s)
    return response_at(t, u, response_state(t, u, tau_s, block), t_query_ns, delay_s, tau_s)


def response_state(t: np.ndarray, u: np.ndarray, tau_s: float, block: int = 4096) -> np.ndarray:
    """The state at each command's start, ``(n, 3)``, for :func:`robot_response`: it depends on
    ``tau`` alone (the delay only shifts the queries), so a solve that varies the delay reuses
    it. ``t`` int64 ns, ``u`` ``(n, 3)`` float, ``n >= 1``, ``tau_s > 1e-6``."""
    n = len(t)
    dt = np.diff(t).astype(float) / 1e9
    # clipping a at 1e-8 changes the state by < 1e-8 of a gap that has already decayed, and
    # keeps the cumulative products of a block above ~1e-300
    a = np.maximum(np.exp(-dt / tau_s), 1e-8)  # (n-1,)
    block = int(np.clip(600.0 / max(float(-np.log(a).max()) if len(a) else 1.0, 1e-9), 1, block))
    x = np.empty((n, 3))  # state at each command's start
    x[0] = u[0]
    for s in range(0, n - 1, block):
        e = min(s + block, n - 1)
        aa = a[s:e]
        p = np.cumprod(aa)  # p[i] = prod a[s..s+i]
        # x[s+i+1] = p[i] x[s] + sum_{j<=i} (1-a[s+j]) u[s+j] prod_{l=j+1..i} a[s+l]
        w = (1 - aa)[:, None] * u[s:e] / p[:, None]
        x[s + 1 : e + 1] = p[:, None] * (x[s] + np.cumsum(w, axis=0))
    return x


def response_at(
    t: np.ndarray,
    u: np.ndarray,
    x: np.ndarray | None,
    t_query_ns: np.ndarray,
    delay_s: float,
    tau_s: float,
) -> np.ndarray:
    """:func:`robot_response` at the queries from the state ``x`` of :func:`response_state`
    (``None`` where ``tau_s <= 1e-6``: the held command itself)."""
    n = len(t)
    tq = np.asarray(t_query_ns, np.int64) - np.int64(round(delay_s * 1e9))
    if n == 0:
        return np.full((len(tq), 3), np.nan)
    if tau_s <= 1e-6 or x is None:
        k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 1)
        return u[k]
    k = np.searchsorted(t, tq, side="right") - 1
    before = k < 0
    k = np.clip(k, 0, n - 1)
    el = np.maximum((tq - t[k]).astype(float) / 1e9, 0.0)
    out = u[k] + (x[k] - u[k]) * np.exp(-el / tau_s)[:, None]
    out[before] = u[0]
    return out


# ---- closed form ------------------------------------------------------------------------------


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> Rotation:
    """Rotation ``M`` minimising ``Σ w |b − M a|²`` (rows are vectors)."""
    w = np.ones(len(a)) if w is None else w
    h = (a * w[:, None]).T @ b
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    m = vt.T @ np.diag([1, 1, d]) @ u.T
    return Rotation.from_matrix(m)


def _chordal_mean(r: Rotation) -> Rotation:
    return Rotation.from_matrix(r.as_matrix().mean(axis=0)) if len(r) else Rotation.identity()


def closed_form(
    rel: Rotation,
    joint: Rotation,
    rng: np.random.Generator,
    pairs: int = 2000,
    min_angle: float = 0.3,
) -> tuple[Rotation, Rotation, float]:
    """Hand-eye style ``(X, Y, median residual rad)`` for ``rel ≈ X · joint · Y``."""
    n = len(rel)
    i = rng.integers(0, n, pairs)
    j = rng.integers(0, n, pairs)
    dj = compose(joint[i].inv(), joint[j])
    keep = dj.magnitude() > min_angle
    if keep.sum() < 10:
        keep = dj.magnitude() > 0.05
    i, j, dj = i[keep], j[keep], dj[keep]
    dr = compose(rel[i].inv(), rel[j])
    # rotvec(dr) = Y⁻¹ rotvec(dj)
    y_inv = _kabsch(dj.as_rotvec(), dr.as_rotvec())
    y = y_inv.inv()
    x = _chordal_mean(compose(rel, y.inv(), joint.inv()))
    y = _chordal_mean(compose(joint.inv(), x.inv(), rel))
    x = _chordal_mean(compose(rel, y.inv(), joint.inv()))
    resid = compose(x.inv(), rel, y.inv(), joint.inv()).magnitude()  # = x⁻¹·rel·y⁻¹·joint⁻¹
    return x, y, float(np.median(resid))


# ---- tracking-error model -----------------------------------------------------------------------


class ZeroMeanSpline:
    """Least-squares projection onto cubic B-splines in time with a zero (tapered) mean.

    ``fit(r)`` returns the fitted part of ``r`` ``(N, D)``: any slowly varying signal except its
    *Hann-weighted* mean, which stays in ``r - fit(r)`` and so is what pins the zero pose.

    Why tapered: the robot's tracking error averages to zero only over many of its periods. Over a
    finite log the plain mean of a sinusoid of period P is off by up to ``P / (π T)`` of its
    amplitude (leakage of its last partial period, falling as 1/T): 0.04° for a 60 s log and the
    default rig's 0.03 rad, 7 s error. Under a Hann taper the leakage falls as 1/T³: ~0.002°.
    ``taper=False`` gives the plain mean. Sparse and banded (one LU factorisation), so an
    hour-long log costs milliseconds per call.
    """

    def __init__(self, t_s: np.ndarray, knot_s: float, *, taper: bool = True):
        # scipy's sparse and optimize cost ~80 ms to import: loaded where a fit runs, not by
        # every command that reads a calibration
        from scipy import sparse
        from scipy.sparse.linalg import splu

        # a gap longer than two knots is shortened to two: the error on either side is unrelated
        # anyway, and knots then follow the data, not the time span (a day-long gap would
        # otherwise ask for 86,400 knots)
        t = np.asarray(t_s, float)
        dt = np.diff(t)
        if len(dt) and np.any(dt > 2 * knot_s):
            t = t[0] + np.r_[0.0, np.cumsum(np.minimum(dt, 2 * knot_s))]
        t0, t1 = t.min(), t.max()
        nk = max(int(np.ceil((t1 - t0) / knot_s)), 1)
        inner = np.linspace(t0, t1, nk + 1)
        knots = np.concatenate([[t0] * 3, inner, [t1] * 3])
        self.basis = bspline_design_matrix(np.clip(t, t0, t1), knots, 3).tocsc()
        a = (self.basis.T @ self.basis).tocsc()
        ridge = 1e-9 * max(float(a.diagonal().mean()), 1e-12)
        self._lu = splu((a + ridge * sparse.identity(a.shape[0], format="csc")).tocsc())
        self.weights = hann_weights(t) if taper else np.ones(len(t))
        self._w = np.asarray(self.basis.T @ self.weights).ravel()  # Bᵀh: the spline's weighted sum
        self._aw = self._lu.solve(self._w)
        self._waw = float(self._w @ self._aw)
        self.size = a.shape[0]

    def fit(self, r: np.ndarray) -> np.ndarray:
        rhs = self.basis.T @ r
        c = self._lu.solve(rhs)
        # exact constraint hᵀBc = 0 (the μ → ∞ limit of a Sherman–Morrison penalty)
        c = c - np.outer(self._aw, (self._w @ c) / self._waw)
        return self.basis @ c


def bspline_design_matrix(x: np.ndarray, knots: np.ndarray, k: int) -> Any:
    """``scipy.interpolate.BSpline.design_matrix(x, knots, k)`` (a CSR array ``(N, nt − k − 1)``)
    for sorted ``knots`` and ``x`` within ``[knots[k], knots[-k-1]]``, bit for bit: the same
    de Boor–Cox recurrence (FITPACK's ``fpbspl``), in the same order, for all ``x`` at once,
    without scipy.interpolate's ~40 ms import."""
    from scipy.sparse import csr_array

    x = np.asarray(x, float)
    t = np.asarray(knots, float)
    n = len(t) - k - 1
    # the interval t[l] <= x < t[l+1], the last one for x at the right end
    lo = np.clip(np.searchsorted(t, x, side="right") - 1, k, n - 1)
    h = np.zeros((len(x), k + 1))
    h[:, 0] = 1.0
    for j in range(1, k + 1):
        hh = h[:, :j].copy()
        h[:, 0] = 0.0
        for i in range(1, j + 1):
            right, left = t[lo + i], t[lo + i - j]
            span = right - left
            nonzero = span != 0  # a repeated knot: that basis function is zero there
            f = np.where(nonzero, hh[:, i - 1] / np.where(nonzero, span, 1.0), 0.0)
            h[:, i - 1] = h[:, i - 1] + f * (right - x)
            h[:, i] = f * (x - left)
    int_dtype: Any = np.int32 if len(x) * (k + 1) < np.iinfo(np.int32).max else np.int64
    first = np.asarray(lo - k, dtype=int_dtype)
    indices = (first[:, None] + np.arange(k + 1, dtype=int_dtype)[None, :]).ravel()
    indptr = np.arange(0, (len(x) + 1) * (k + 1), k + 1, dtype=int_dtype)
    return csr_array((h.ravel(), indices, indptr), shape=(len(x), n))


def hann_weights(t: np.ndarray) -> np.ndarray:
    """Hann taper over the span of ``t`` (0 at the ends, 1 in the middle)."""
    t = np.asarray(t, float)
    span = t.max() - t.min()
    if span <= 0:
        return np.ones(len(t))
    return np.sin(np.pi * (t - t.min()) / span) ** 2


# ---- the solve ----------------------------------------------------------------------------------


def euler_from_matrix(m: np.ndarray, seq: str) -> np.ndarray:
    """Joint angles from rotation matrices ``(N, 3, 3)``; closed form for the robot's ``xyz``.

    ``R = Rz(q2)·Ry(q1)·Rx(q0)``: q0 = atan2(R21, R22), q1 = atan2(-R20, hypot(R21, R22)),
    q2 = atan2(R10, R00) (robot's) — the same angles as scipy's ``as_euler("xyz")`` away
    from gimbal lock, at a fraction of the cost (this runs in the least-squares loop).
    """
    if seq != "xyz":
        return Rotation.from_matrix(m).as_euler(seq)
    return np.stack(
        [
            np.arctan2(m[:, 2, 1], m[:, 2, 2]),
            np.arctan2(-m[:, 2, 0], np.hypot(m[:, 2, 1], m[:, 2, 2])),
            np.arctan2(m[:, 1, 0], m[:, 0, 0]),
        ],
        axis=1,
    )


_XYZ_ELEMENTS = [(2, 1), (2, 2), (2, 0), (1, 0), (0, 0)]


def joint_angles(rel_flat: np.ndarray, x: np.ndarray, y: np.ndarray, seq: str) -> np.ndarray:
    """Joint angles of ``X⁻¹ · R_rel · Y⁻¹`` for flattened ``R_rel`` ``(N, 9)``.

    For ``xyz`` only the five matrix elements the angles need are formed, as one ``(N, 9) @
    (9, 5)`` product: element ``(i, j)`` of ``Xᵀ R Yᵀ`` is ``Σ_kl X_ki R_kl Y_jl``. This is the
    inner loop of the mounting solve.
    """
    if seq != "xyz":
        m = np.einsum("ki,nkl,jl->nij", x, rel_flat.reshape(-1, 3, 3), y)
        return Rotation.from_matrix(m).as_euler(seq)
    k = np.stack([np.outer(x[:, i], y[j, :]).ravel() for i, j in _XYZ_ELEMENTS], axis=1)
    e = rel_flat @ k  # columns: m21, m22, m20, m10, m00
    return np.stack(
        [
            np.arctan2(e[:, 0], e[:, 1]),
            np.arctan2(-e[:, 2], np.hypot(e[:, 0], e[:, 1])),
            np.arctan2(e[:, 3], e[:, 4]),
        ],
        axis=1,
    )


def _wrap(a: np.ndarray) -> np.ndarray:
    return a - (2 * np.pi) * np.rint(a / (2 * np.pi))


def _stretches(n: int, max_samples: int, stretch: int = 900) -> np.ndarray:
    """Indices of evenly spread stretches of ``stretch`` consecutive samples,
    ``max_samples`` in all."""
    if n <= max_samples:
        return np.arange(n)
    k = max(max_samples // stretch, 1)
    starts = np.linspace(0, n - stretch, k).astype(np.int64)
    return np.unique((starts[:, None] + np.arange(stretch)[None, :]).ravel())


def _thin(n: int, max_samples: int) -> np.ndarray:
    if n <= max_samples:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_samples).astype(np.int64))


@dataclass
class _Polls:
    """The tracker polls the solve uses, with the targets it explains them by."""

    t: np.ndarray  # (N,) int64 tracker times
    t_s: np.ndarray  # (N,) s since the first
    rel: Rotation  # (N,) relative tracker orientations
    t_cmd_ns: np.ndarray
    q_cmd: np.ndarray
    euler: str


def calibrate_mounting(
    t_trk_ns: np.ndarray,
    rel_quat: np.ndarray,
    t_cmd_ns: np.ndarray,
    q_cmd: np.ndarray,
    euler: str = "xyz",
    *,
    error_knot_s: float | None = ERROR_KNOT_S,
    max_samples: int = MAX_SAMPLES,
    seed: int = 0,
    delay_grid_s: np.ndarray = DELAY_GRID_S,
) -> MountingEstimate:
    """Solve ``R_rel ≈ X · R(response(targets)) · Y``; tracker polls must already be the valid ones.

    ``error_knot_s=None`` turns the tracking-error model off (plain robust least squares).
    """
    # ---- the polls while the targets are known (after the first command)
    t_trk_ns = np.asarray(t_trk_ns, np.int64)
    inside = t_trk_ns >= t_cmd_ns[0]
    sel = np.flatnonzero(inside)[_thin(int(inside.sum()), max_samples)]
    if len(sel) < 100:
        raise ValueError(
            f"only {len(sel)} valid tracker polls overlap the targets; need at least 100"
        )
    t = t_trk_ns[sel]
    polls = _Polls(t, (t - t[0]) / 1e9, Rotation.from_quat(rel_quat[sel]), t_cmd_ns, q_cmd, euler)
    # ---- 1) closed form on a grid of delays, 2) robust least squares from there
    x0, y0, closed = _closed_form_start(polls, delay_grid_s, np.random.default_rng(seed))
    sol, f_scale, raw_residual, response = _solve(polls, x0, y0, closed["delay_s"], error_knot_s)
    p = sol.x
    x = x0 * Rotation.from_rotvec(p[0:3])
    y = Rotation.from_rotvec(p[3:6]) * y0
    r = sol.fun.reshape(-1, 3)
    err_fit = raw_residual(p) - r  # the fitted slowly varying tracking error
    # ---- uncertainty, excitation, residuals
    std, outlier = _uncertainty(sol, r, f_scale)
    sv, vt = _excitation(raw_residual, p, len(r))
    q_est = compose(x.inv(), polls.rel, y.inv()).as_euler(euler)
    span = (np.percentile(q_est, 98, axis=0) - np.percentile(q_est, 2, axis=0)).tolist()
    model = euler_rotation(euler, response(p[6], p[7]) + err_fit)
    geo = compose(model.inv(), x.inv(), polls.rel, y.inv()).magnitude()
    return MountingEstimate(
        mount_base_quat=x.as_quat().tolist(),
        mount_moving_quat=y.as_quat().tolist(),
        mount_base_std_deg=np.degrees(std[0:3]).tolist(),
        mount_moving_std_deg=np.degrees(std[3:6]).tolist(),
        delay_s=float(p[6]),
        delay_std_s=float(std[6]),
        tau_s=float(p[7]),
        tau_std_s=float(std[7]),
        residual_rms_deg=np.degrees(np.sqrt(np.mean(r**2, axis=0))).tolist(),
        residual_median_deg=float(np.degrees(np.median(geo))),
        residual_p95_deg=float(np.degrees(np.percentile(geo, 95))),
        tracking_error_rms_deg=np.degrees(np.sqrt(np.mean(err_fit**2, axis=0))).tolist(),
        samples=int(len(r)),
        outlier_percent=float(100 * outlier.any(axis=1).mean()),
        sensitivity=sv.tolist(),
        angle_span_rad=span,
        method=(
            "closed-form hand-eye init on a delay grid, then robust least squares (soft_l1) on "
            "joint-angle residuals euler(X⁻¹·R_rel·Y⁻¹) − response(targets; delay, tau)"
            + (
                f", tracking error modelled as a zero-mean cubic B-spline (knots {error_knot_s} s)"
                if error_knot_s
                else ""
            )
        ),
        warnings=_excitation_warnings(sv, vt, span),
        closed_form=closed,
    )


def _closed_form_start(
    polls: _Polls, delay_grid_s: np.ndarray, rng: np.random.Generator
) -> tuple[Rotation, Rotation, dict[str, Any]]:
    """The hand-eye closed form on a grid of delays (tau = 0), the best one."""
    best = None
    sub = _thin(len(polls.t), CLOSED_FORM_SAMPLES)  # an initial guess needs few samples
    for d in delay_grid_s:
        qm = robot_response(polls.t_cmd_ns, polls.q_cmd, polls.t[sub], float(d), 0.0)
        x, y, med = closed_form(polls.rel[sub], euler_rotation(polls.euler, qm), rng)
        if best is None or med < best[3]:
            best = (x, y, float(d), med)
    assert best is not None  # the grid is never empty
    x0, y0, d0, med0 = best
    return (
        x0,
        y0,
        {
            "mount_base_quat": x0.as_quat().tolist(),
            "mount_moving_quat": y0.as_quat().tolist(),
            "delay_s": d0,
            "median_residual_deg": float(np.degrees(med0)),
        },
    )


def _problem(
    polls: _Polls, x0: Rotation, y0: Rotation, idx: np.ndarray, error_knot_s: float | None
) -> tuple[Residual, Residual, Callable[[float, float], np.ndarray]]:
    """Residual functions over the polls ``idx`` (the coarse pass uses a subsample)."""
    ti = polls.t[idx]
    spline = ZeroMeanSpline(polls.t_s[idx], error_knot_s) if error_knot_s else None
    cache: dict[tuple[float, float], np.ndarray] = {}
    # the finite-difference Jacobian moves one parameter at a time: a step in the delay or tau
    # leaves the angles (X, Y) as they were, a step in the delay or X, Y the state (tau)
    states: dict[float, np.ndarray | None] = {}
    angles: dict[bytes, np.ndarray] = {}
    rel_flat = polls.rel[idx].as_matrix().reshape(-1, 9)
    t_cmd = np.asarray(polls.t_cmd_ns, np.int64)
    q_cmd = np.asarray(polls.q_cmd, float).reshape(-1, 3)

    def response(d: float, tau: float) -> np.ndarray:
        key = (round(d, 12), round(tau, 12))
        got = cache.get(key)
        if got is None:
            if len(cache) > 32:
                cache.clear()
            if tau not in states:
                if len(states) > 8:
                    states.clear()
                states[tau] = (
                    response_state(t_cmd, q_cmd, tau) if len(t_cmd) and tau > 1e-6 else None
                )
            state = states[tau]
            got = response_at(t_cmd, q_cmd, state, ti, d, tau)  # = robot_response(...)
            cache[key] = got
        return got

    def joint_part(p: np.ndarray) -> np.ndarray:
        key = p[0:6].tobytes()
        got = angles.get(key)
        if got is None:
            if len(angles) > 8:
                angles.clear()
            x = (x0 * Rotation.from_rotvec(p[0:3])).as_matrix()
            y = (Rotation.from_rotvec(p[3:6]) * y0).as_matrix()
            got = joint_angles(rel_flat, x, y, polls.euler)
            angles[key] = got
        return got

    def raw_residual(p: np.ndarray) -> np.ndarray:
        return _wrap(joint_part(p) - response(p[6], p[7]))

    def residual(p: np.ndarray) -> np.ndarray:
        r = raw_residual(p)
        if spline is not None:
            r = r - spline.fit(r)
        return r.ravel()

    return residual, raw_residual, response


def _robust_scale(r: np.ndarray, floor: float) -> float:
    return max(3 * 1.4826 * float(np.median(np.abs(r - np.median(r)))), floor)


def _solve(
    polls: _Polls, x0: Rotation, y0: Rotation, d0: float, error_knot_s: float | None
) -> tuple[Any, float, Residual, Callable[[float, float], np.ndarray]]:
    """Coarse then fine robust least squares over X, Y (as corrections), delay and tau."""
    from scipy.optimize import least_squares  # see ZeroMeanSpline

    # lag ≈ delay + tau on ramps: start tau at a typical value, keep the sum
    tau_init = min(0.05, d0) if d0 > 0 else 0.02
    p0 = np.array([0, 0, 0, 0, 0, 0, max(d0 - tau_init, 0.0), tau_init], float)
    lo = np.array([-np.inf] * 6 + [0.0, 0.0])
    hi = np.array([np.inf] * 6 + [1.0, 1.0])
    # coarse pass on a subsample (from degrees off to hundredths), keeping whole stretches of
    # consecutive polls so the corners that pin the delay and lag are still resolved
    residual, _, _ = _problem(polls, x0, y0, _stretches(len(polls.t), COARSE_SAMPLES), error_knot_s)
    sol = least_squares(
        residual,
        p0,
        bounds=(lo, hi),
        loss="soft_l1",
        f_scale=_robust_scale(residual(p0), 1e-4),
        x_scale=np.array([1e-2] * 8),
        diff_step=1e-6,
        max_nfev=200,
    )
    # fine pass on every selected poll, with the scale of the converged residuals
    residual, raw_residual, response = _problem(
        polls, x0, y0, np.arange(len(polls.t)), error_knot_s
    )
    f_scale = _robust_scale(residual(sol.x), 1e-5)
    sol = least_squares(
        residual,
        sol.x,
        bounds=(lo, hi),
        loss="soft_l1",
        f_scale=f_scale,
        x_scale=np.array([1e-3] * 8),
        diff_step=1e-7,
        max_nfev=200,
    )
    return sol, f_scale, raw_residual, response


def _uncertainty(sol: Any, r: np.ndarray, f_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton standard deviations, inflated for correlated residuals; and the outliers."""
    p = sol.x
    outlier = np.abs(r) > 5 * max(f_scale / 3, 1e-6)
    good = ~outlier.ravel()
    j = np.asarray(sol.jac)[good]
    rr = r.ravel()[good]
    dof = max(len(rr) - len(p), 1)
    s2 = float(rr @ rr) / dof
    tau_ac = float(np.mean([autocorr_time(r[~outlier[:, k], k]) for k in range(3)]))
    try:
        cov = np.linalg.pinv(j.T @ j) * s2 * tau_ac
    except np.linalg.LinAlgError:
        cov = np.full((len(p), len(p)), np.nan)
    return np.sqrt(np.clip(np.diag(cov), 0, None)), outlier


def _excitation(raw_residual: Any, p: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """How much the joint angles move per radian of mounting change, from the plain (not
    spline-projected) residuals: the geometry of the motion, not the error model. Singular
    values and directions of the normalised Jacobian with respect to X and Y."""
    eps = 1e-6
    base_r = raw_residual(p).ravel()
    jr = np.empty((base_r.size, 6))
    for k in range(6):
        dp = p.copy()
        dp[k] += eps
        jr[:, k] = (raw_residual(dp).ravel() - base_r) / eps
    jr -= jr.mean(axis=0)  # a constant shift of every angle is the zero pose, always determined
    _, sv, vt = np.linalg.svd(jr / np.sqrt(n), full_matrices=False)
    return sv, vt


def _excitation_warnings(sv: np.ndarray, vt: np.ndarray, span: list[float]) -> list[str]:
    warnings: list[str] = []
    names = ["X about x", "X about y", "X about z", "Y about x", "Y about y", "Y about z"]
    if sv[-1] < SENSITIVITY_WARN:
        which = names[int(np.argmax(np.abs(vt[-1])))]
        warnings.append(
            "the motion did not excite every axis: the mounting is poorly determined along "
            f"{which} (sensitivity {sv[-1]:.3f} rad/rad < {SENSITIVITY_WARN}); record a session "
            "that turns the joint about all three axes"
        )
    for k, s in enumerate(span):
        if s < SPAN_WARN_RAD:
            warnings.append(
                f"q{k} spans only {s:.2f} rad (< {SPAN_WARN_RAD}); "
                "the calibration may be poorly excited"
            )
    return warnings


# ---- the mounting from the field: no targets, a nominal layout --------------------------------
#
# The field at the sensors depends on the socket-to-ball rotation only, R = X⁻¹ · R_gt · Y⁻¹, so
# once the layout is near a nominal one the two mounting rotations are identifiable from the
# readings and the tracker poses alone. Solve:
#
# 1. **Look-up**: the nominal field on a dense set of rotations (inside the joint's limits, with
#    a margin, where the joint can be), and each reading's nearest one: a rough R_i per reading.
# 2. **Robust hand-eye** on ``R_gt,i = X · R_i · Y``: relative motions of pairs are conjugated by
#    X (or Y⁻¹), so their rotation angles must agree (a free outlier test); Kabsch on the
#    rotation vectors of the consistent pairs, then chordal means over the samples that fit.
# 3. **Least squares** on the readings: X, Y and a gain and an offset per sensor axis (the earth's
#    field and nearby iron, gain errors of a few %), robust (soft_l1), analytic Jacobian.

FIELD_SAMPLES = 2500
"""Readings the field fit uses (spread over the log): ~0.1 s per field evaluation."""
LOOKUP_ROTATIONS = 40_000
LOOKUP_MARGIN_RAD = 0.3
"""The look-up covers the limits' box widened by this (the tracking error, the limits' slack)."""
LAYOUT_PRIOR_M = 0.003
LAYOUT_PRIOR_DEG = 5.0
"""How far each magnet may sit from the drawing (1 sigma of the fit's prior): a few mm, a few
degrees. The prior also pins the gauge: turning every magnet together is the same as turning the
moving mounting Y, so the data alone cannot tell them apart; the prior takes the smallest turn."""
LAYOUT_NFEV = 25
MIN_FIELD_R2 = 0.9
"""The field fit identifies the frame when the fitted field explains at least this share of the
readings' variance (median over the sensor axes; a layout that is not the joint's explains far
less). Reported as ``field_r2``."""


@dataclass
class FieldMountingEstimate(MountingRotations):
    """The mounting rotations from the field (angles in degrees where named ``_deg``)."""

    sensor_gain: list[list[float]]  # (S, 3), 1 for a sensor not used
    sensor_offset_mT: list[list[float]]  # (S, 3)
    field_residual_rms_mT: list[float | None]  # per sensor, None for one not used
    noise_floor_mT: float  # the readings' own floor (quantisation and noise)
    field_r2: float
    magnet_shift_mm: list[float]  # the fitted layout's distance from the drawing, per magnet
    magnet_turn_deg: list[float]  # (both in the ball frame best fitted to the magnets)
    # the fitted magnets' common turn R* (rotation vector, degrees), moved into Y: the ball frame
    # is the drawing's best fitted to the magnets (ball_frame_turn), the one frame the readings
    # identify; Y as the fit's prior pinned the gauge is R*·Y
    ball_frame_turn_deg: list[float]
    layout_fitted: bool  # the magnets' poses were fitted (they predicted held-out readings better)
    held_out_residual_mT: dict[str, float | None]  # median |residual|: nominal vs fitted layout
    sensors_used: list[int]
    samples: int
    lookup_inlier_percent: float
    identified: bool
    method: str
    warnings: list[str] = field(default_factory=list)


def predicted_field(geometry: Any, x: Rotation, y: Rotation, rel: Rotation) -> np.ndarray:
    """The readings ``(N, S, 3)`` mT the geometry predicts for tracker orientations ``rel`` through
    the mountings: ``field(geometry, X⁻¹ · R_rel · Y⁻¹)``. Turning the magnets by ``G_b`` and the
    sensors by ``G_s`` with ``X → X·G_s⁻¹``, ``Y → G_b·Y`` predicts the same (the gauge)."""
    from joint_calib.field import field_mT as model_field

    return model_field(geometry, compose(x.inv(), rel, y.inv()).as_matrix())


def moment_directions(geometry: Any) -> np.ndarray:
    """Each magnet's moment direction ``(M, 3)`` in the ball frame (its polarisation, turned)."""
    u = np.einsum("mij,mj->mi", geometry.magnet_rotation, geometry.magnet_polarization_T)
    return u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)


def ball_frame_turn(
    nominal: Any,
    fitted: Any,
    *,
    position_sigma_m: float = LAYOUT_PRIOR_M,
    turn_sigma_deg: float = LAYOUT_PRIOR_DEG,
) -> Rotation:
    """The turn ``R*`` that best puts the drawing's magnets onto the fitted (or built) ones:
    ``R*`` minimises ``Σ_m |R p_m − p'_m|²/σ_p² + |R u_m − u'_m|²/σ_θ²`` over the magnets'
    positions ``p`` and moment directions ``u`` about the ball's centre (weighted Kabsch, in the
    metric of how far a magnet may sit from the drawing: ``position_sigma_m``, ``turn_sigma_deg``).

    This defines the ball's frame when the magnets are not where the drawing puts them: the
    drawing's frame, best fitted to the actual magnets. It is the only definition the readings
    can tell: turning every magnet by ``G`` and the moving mounting ``Y → G·Y`` predicts the same
    readings, so only ``R*⁻¹·Y`` (with the magnets turned back by ``R*``) is identifiable."""
    a = np.concatenate([nominal.magnet_position_m, moment_directions(nominal)])
    b = np.concatenate([fitted.magnet_position_m, moment_directions(fitted)])
    m = nominal.magnet_count
    w = np.r_[np.full(m, position_sigma_m**-2.0), np.full(m, np.radians(turn_sigma_deg) ** -2.0)]
    return _kabsch(a, b, w)


def magnets_turned(geometry: Any, turn: Rotation) -> Any:
    """The geometry with every magnet turned by ``turn`` about the ball's centre (the gauge's
    ball side: with ``Y → turn·Y`` it predicts the same readings)."""
    g = turn.as_matrix()
    return geometry.replace(
        magnet_position_m=geometry.magnet_position_m @ g.T,
        magnet_rotation=g @ geometry.magnet_rotation,
    )


def lookup_rotations(bounds: np.ndarray | None, n: int, rng: np.random.Generator) -> Rotation:
    """``n`` rotations where the joint can be: Euler angles uniform in ``bounds`` (3, 2) widened
    by :data:`LOOKUP_MARGIN_RAD` (``xyz``), or uniform on SO(3) without limits."""
    if bounds is None:
        return Rotation.random(n, random_state=rng)
    lo, hi = bounds[:, 0] - LOOKUP_MARGIN_RAD, bounds[:, 1] + LOOKUP_MARGIN_RAD
    return Rotation.from_euler("xyz", rng.uniform(lo, hi, (n, 3)))


def robust_hand_eye(
    a: Rotation, b: Rotation, rng: np.random.Generator, pairs: int = 6000
) -> tuple[Rotation, Rotation, np.ndarray]:
    """``(X, Y, inlier)`` for ``a ≈ X · b · Y`` where some ``b`` are wrong (look-up mistakes)."""
    n = len(a)
    i, j = rng.integers(0, n, pairs), rng.integers(0, n, pairs)
    da, db = compose(a[i], a[j].inv()), compose(b[i], b[j].inv())  # da = X db X⁻¹
    ea, eb = compose(a[i].inv(), a[j]), compose(b[i].inv(), b[j])  # ea = Y⁻¹ eb Y
    ang_a, ang_b = da.magnitude(), db.magnitude()
    keep = (np.abs(ang_a - ang_b) < np.radians(4.0)) & (ang_b > 0.2) & (ang_b < np.pi - 0.2)
    if keep.sum() < 20:
        raise ValueError("the field look-up found too few consistent poses")

    def kabsch_robust(src: np.ndarray, dst: np.ndarray) -> Rotation:
        w = np.ones(len(src))
        for _ in range(3):
            m = _kabsch(src, dst, w)
            err = np.linalg.norm(dst - m.apply(src), axis=1)
            w = (err <= max(3 * float(np.median(err)), 1e-3)).astype(float)
        return m

    x = kabsch_robust(db[keep].as_rotvec(), da[keep].as_rotvec())
    y = kabsch_robust(eb[keep].as_rotvec(), ea[keep].as_rotvec()).inv()
    inlier = np.ones(n, bool)
    for _ in range(4):
        resid = compose(x.inv(), a, y.inv(), b.inv()).magnitude()
        inlier = resid <= max(3 * float(np.median(resid)), np.radians(5.0))
        x = _chordal_mean(compose(a[inlier], y.inv(), b[inlier].inv()))
        y = _chordal_mean(compose(b[inlier].inv(), x.inv(), a[inlier]))
    return x, y, inlier


def _field_residual(
    geom: Any, rel: Rotation, x: Rotation, y: Rotation, gain: np.ndarray, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted readings ``(N, S, 3)`` and their Jacobian ``(N, S, 3, 6)`` w.r.t. corrections
    ``X·exp(δX)``, ``exp(δY)·Y`` (mT/rad), with the given gains and offsets."""
    from joint_calib.field import field_jacobian

    r0 = compose(x.inv(), rel, y.inv())
    m = r0.as_matrix()
    f, jb = field_jacobian(geom, m)  # body-frame turn R → R·exp([δ]×)
    # X·exp(δX): R → exp(−δX)·R = R·exp(−Rᵀ δX);  exp(δY)·Y: R → R·exp(−δY)
    jx = -np.einsum("nsij,nkj->nsik", jb, m)
    jy = -jb
    pred = gain * f + offset
    jac = np.concatenate([jx, jy], axis=-1) * gain[None, :, :, None]
    return pred, jac


def calibrate_mounting_from_field(
    rel_quat: np.ndarray,
    field_mT: np.ndarray,
    ok: np.ndarray,
    geometry: Any,
    *,
    bounds: np.ndarray | None = None,
    noise_floor_mT: float = 0.1,
    seed: int = 0,
    max_samples: int = FIELD_SAMPLES,
    min_r2: float = MIN_FIELD_R2,
    layout: bool = True,
) -> FieldMountingEstimate:
    """Solve ``field(geometry, X⁻¹ · R_rel · Y⁻¹)·gain + offset ≈ readings`` for X, Y and a gain
    and offset per sensor axis (``rel_quat`` (N, 4): the tracker orientation at each reading;
    ``ok`` (N, S): readings to use; ``bounds``: the joint limits' box, where the look-up looks).
    """
    from scipy.optimize import least_squares  # see ZeroMeanSpline
    from scipy.spatial import cKDTree

    from joint_calib.field import field_mT as model_field

    rng = np.random.default_rng(seed)
    field_mT = np.asarray(field_mT, float)
    ok = np.asarray(ok, bool) & np.isfinite(field_mT).all(axis=-1)
    ok &= np.isfinite(rel_quat).all(axis=1)[:, None]
    # sensors that read something: a dead one (all zeros, or constant) carries no pose
    moving = np.array(
        [
            ok[:, k].any() and bool(np.ptp(field_mT[ok[:, k], k], axis=0).max() > 0)
            for k in range(field_mT.shape[1])
        ]
    )
    used = np.flatnonzero((ok.mean(axis=0) >= 0.5) & moving)
    if len(used) == 0:
        raise ValueError("no sensor reads a changing field")
    rows = np.flatnonzero(ok[:, used].all(axis=1))
    if len(rows) < 200:
        raise ValueError(f"only {len(rows)} readings with every live sensor valid; need 200")
    rest = rows
    rows = rows[_thin(len(rows), max_samples)]
    # readings the fit does not see: they choose between the nominal and the fitted layout
    held = np.setdiff1d(rest, rows)
    held = held[_thin(len(held), max_samples // 2)] if len(held) >= 100 else rows
    rel = Rotation.from_quat(np.asarray(rel_quat, float)[rows])
    y_read = field_mT[rows][:, used]  # (N, U, 3)
    geom = geometry.replace(
        magnet_position_m=geometry.magnet_position_m,
        sensor_position_m=geometry.sensor_position_m[used],
        sensor_rotation=geometry.sensor_rotation[used],
        sensor_gain=np.ones((len(used), 3)),
        sensor_offset_mT=np.zeros((len(used), 3)),
    )
    # ---- 1) look-up of a rough joint rotation per reading
    grid = lookup_rotations(bounds, LOOKUP_ROTATIONS, rng)
    tree = cKDTree(model_field(geom, grid.as_matrix()).reshape(len(grid), -1))
    _, nearest = tree.query(y_read.reshape(len(rows), -1))
    # ---- 2) robust hand-eye on R_rel = X · R · Y
    x, y, inlier = robust_hand_eye(rel, grid[nearest], rng)
    # ---- 3) least squares on the readings: X, Y, gain and offset per axis, then (``layout``)
    # each magnet's pose too, held near the drawing by a prior of LAYOUT_PRIOR_M / _DEG
    s, n_mag = len(used), geom.magnet_count
    n_lin = 6 + 6 * s

    def unpack(p: np.ndarray) -> tuple[Rotation, Rotation, np.ndarray, np.ndarray, Any]:
        gain = 1.0 + p[6 : 6 + 3 * s].reshape(s, 3)
        offset = p[6 + 3 * s : n_lin].reshape(s, 3)
        g = geom
        if len(p) > n_lin:
            lay = p[n_lin:].reshape(2, n_mag, 3)
            g = geom.replace(
                magnet_position_m=geom.magnet_position_m + LAYOUT_PRIOR_M * lay[0],
                magnet_rotation=Rotation.from_rotvec(
                    np.radians(LAYOUT_PRIOR_DEG) * lay[1]
                ).as_matrix()
                @ geom.magnet_rotation,
            )
        return x * Rotation.from_rotvec(p[0:3]), Rotation.from_rotvec(p[3:6]) * y, gain, offset, g

    def predict(p: np.ndarray, at: Rotation = rel) -> np.ndarray:
        xx, yy, gain, offset, g = unpack(p)
        return predicted_field(g, xx, yy, at) * gain + offset

    rel_held = Rotation.from_quat(np.asarray(rel_quat, float)[held])
    y_held = field_mT[held][:, used]

    def held_out(p: np.ndarray) -> np.ndarray:
        """|residual| per held-out reading (mean over its axes)."""
        return np.abs(predict(p, rel_held) - y_held).reshape(len(held), -1).mean(axis=1)

    prior_w = [1.0]  # weight of the layout prior: the data residuals' scale

    def fun(p: np.ndarray) -> np.ndarray:
        r = (predict(p) - y_read).ravel()
        return np.concatenate([r, prior_w[0] * p[n_lin:]]) if len(p) > n_lin else r

    def jac(p: np.ndarray) -> np.ndarray:
        xx, yy, gain, offset, g = unpack(p)
        pred, j_rot = _field_residual(g, rel, xx, yy, gain, offset)
        raw = (pred - offset) / gain  # the field before gains
        n = len(rows)
        j_gain = np.zeros((n, s, 3, s, 3))
        j_off = np.zeros((n, s, 3, s, 3))
        ia, ib = np.arange(s)[:, None], np.arange(3)[None, :]
        j_gain[:, ia, ib, ia, ib] = raw
        j_off[:, ia, ib, ia, ib] = 1.0
        cols = [
            j_rot.reshape(n * s * 3, 6),
            j_gain.reshape(n * s * 3, -1),
            j_off.reshape(n * s * 3, -1),
        ]
        k = len(p) - n_lin
        if k == 0:
            return np.concatenate(cols, axis=1)
        h = 1e-3
        j_lay = np.empty((n * s * 3, k))
        for c in range(k):  # the layout's columns by central differences
            dp = np.zeros_like(p)
            dp[n_lin + c] = h
            j_lay[:, c] = (predict(p + dp) - predict(p - dp)).ravel() / (2 * h)
        top = np.concatenate(cols + [j_lay], axis=1)
        bottom = np.concatenate([np.zeros((k, n_lin)), prior_w[0] * np.eye(k)], axis=1)
        return np.concatenate([top, bottom], axis=0)

    p0 = np.zeros(n_lin)
    f_scale = max(3 * 1.4826 * float(np.median(np.abs(fun(p0)))), noise_floor_mT)
    sol = least_squares(fun, p0, jac=jac, loss="soft_l1", f_scale=f_scale, max_nfev=30)
    f_scale = max(3 * 1.4826 * float(np.median(np.abs(sol.fun))), noise_floor_mT)
    sol = least_squares(fun, sol.x, jac=jac, loss="soft_l1", f_scale=f_scale, max_nfev=30)
    layout_used = False
    held_nominal = held_out(sol.x)
    held_layout = None
    if layout:
        prior_w[0] = max(1.4826 * float(np.median(np.abs(sol.fun))), noise_floor_mT)
        p1 = np.concatenate([sol.x, np.zeros(6 * n_mag)])
        sol_l = least_squares(
            fun, p1, jac=jac, loss="soft_l1", f_scale=f_scale, max_nfev=LAYOUT_NFEV
        )
        held_layout = held_out(sol_l.x)
        # the fitted layout is kept when it predicts unseen readings better by more than twice
        # the standard error of the difference (more parameters always fit the seen ones better)
        d = held_nominal - held_layout
        if d.mean() > 2 * d.std() / np.sqrt(len(d)):
            sol, layout_used = sol_l, True
    xx, yy, gain, offset, fitted = unpack(sol.x)
    r = sol.fun[: len(rows) * s * 3].reshape(len(rows), s, 3)
    # ---- figures: uncertainty, residual per sensor, share of the variance explained
    jm = np.asarray(sol.jac)
    dof = max(r.size - len(sol.x), 1)
    s2 = float(np.sum(r**2)) / dof
    cov = np.linalg.pinv(jm.T @ jm) * s2  # with the layout prior: its gauge is pinned
    std = np.sqrt(np.clip(np.diag(cov)[:6], 0, None))
    # ---- the gauge: the fitted magnets' common turn R* goes into Y (the ball frame is the
    # drawing's, best fitted to the magnets; see ball_frame_turn), and Y's uncertainty is that
    # of R*⁻¹·Y, which no turn of the layout changes (the prior's share of it drops out)
    turn = Rotation.identity()
    if layout_used:

        def gauge_fixed_y(p: np.ndarray) -> Rotation:
            _, y_p, _, _, g_p = unpack(p)
            return ball_frame_turn(geom, g_p).inv() * y_p

        turn = ball_frame_turn(geom, fitted)
        yy = turn.inv() * yy
        fitted = magnets_turned(fitted, turn.inv())
        h = 1e-4
        jy = np.empty((3, len(sol.x)))
        for c in range(len(sol.x)):
            dp = np.zeros_like(sol.x)
            dp[c] = h
            up, down = gauge_fixed_y(sol.x + dp), gauge_fixed_y(sol.x - dp)
            jy[:, c] = ((up * down.inv()).as_rotvec()) / (2 * h)
        std[3:6] = np.sqrt(np.clip(np.diag(jy @ cov @ jy.T), 0, None))
    var = y_read.reshape(len(rows), -1).var(axis=0)
    r2_axes = 1 - (r.reshape(len(rows), -1) ** 2).mean(axis=0) / np.maximum(var, 1e-12)
    r2 = float(np.median(r2_axes))
    rms = np.sqrt((r**2).mean(axis=(0, 2)))
    n_sensors = field_mT.shape[1]
    gains, offsets = np.ones((n_sensors, 3)), np.zeros((n_sensors, 3))
    gains[used], offsets[used] = gain, offset
    per_sensor: list[float | None] = [None] * n_sensors
    for k, u in enumerate(used):
        per_sensor[u] = float(rms[k])
    identified = r2 >= min_r2
    warnings = []
    if not identified:
        warnings.append(
            f"the nominal layout explains only {100 * r2:.0f} % of the readings' variance "
            f"(< {100 * min_r2:.0f} %): it is not this joint's, so the field does not identify "
            "the mounting rotations"
        )
    return FieldMountingEstimate(
        mount_base_quat=xx.as_quat().tolist(),
        mount_moving_quat=yy.as_quat().tolist(),
        ball_frame_turn_deg=np.degrees(turn.as_rotvec()).tolist(),
        mount_base_std_deg=np.degrees(std[0:3]).tolist(),
        mount_moving_std_deg=np.degrees(std[3:6]).tolist(),
        sensor_gain=gains.tolist(),
        sensor_offset_mT=offsets.tolist(),
        field_residual_rms_mT=per_sensor,
        noise_floor_mT=float(noise_floor_mT),
        field_r2=r2,
        magnet_shift_mm=(
            1e3 * np.linalg.norm(fitted.magnet_position_m - geom.magnet_position_m, axis=1)
        ).tolist(),
        magnet_turn_deg=np.degrees(
            Rotation.from_matrix(
                fitted.magnet_rotation @ np.swapaxes(geom.magnet_rotation, 1, 2)
            ).magnitude()
        ).tolist(),
        layout_fitted=layout_used,
        held_out_residual_mT={
            "nominal_layout": float(held_nominal.mean()),
            "fitted_layout": float(held_layout.mean()) if held_layout is not None else None,
        },
        sensors_used=[int(u) for u in used],
        samples=int(len(rows)),
        lookup_inlier_percent=float(100 * inlier.mean()),
        identified=identified,
        method=(
            "field look-up on the nominal layout, robust hand-eye on R_rel = X·R·Y, then robust "
            "least squares (soft_l1) of field(X⁻¹·R_rel·Y⁻¹)·gain + offset against the readings "
            f"({len(rows)} readings, sensors {[int(u) for u in used]})"
        ),
        warnings=warnings,
    )
