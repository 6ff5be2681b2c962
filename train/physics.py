"""The physics estimator: fit the joint's geometry to data, then invert the field per reading.

No neural network. Two steps:

1. **Geometry fit** (:func:`fit_geometry`). Starting from the rig's nominal layout, a robust
   nonlinear least-squares fit (``scipy.optimize.least_squares``, trust-region reflective, soft-L1
   loss) to the train split's readings at their ground-truth orientations adjusts every magnet's
   position, orientation and polarisation and every sensor's position, small rotation, per-axis
   gain and offset. The Jacobian is analytic in the field and its spatial gradient
   (:mod:`joint_calib.field`), vectorised over readings, magnets and sensors. Each parameter has a
   Gaussian prior at its nominal value with a manufacturing tolerance (:data:`PRIOR_SIGMA`), so a
   few seconds of data give a well-posed fit and parameters the data cannot see stay nominal.
2. **Per-reading inversion** (:class:`PhysicsEstimator`). Each reading's orientation is the
   maximum-likelihood fit of the fitted field model to its usable sensors: Levenberg–Marquardt on
   the rotation (body-frame updates ``R·exp([δ]×)``), with Huber weights so that one spiking
   sensor cannot drag the estimate, and the covariance ``(Jᵀ Σ⁻¹ J)⁻¹`` from the Jacobian at the
   solution. Offline, all readings are solved at once, each started from the nearest pose (in the
   whitened field) of a table that covers the limits and a margin beyond them; streaming, each
   reading starts from the previous estimate and falls back to the table when that fit is poor.

The robot's own code searched a field pre-sampled on a sphere with the nominal geometry; this one
fits the geometry and inverts the analytic field, so it extrapolates beyond the poses it was fitted
on as far as the geometry is right.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from joint_calib.field import (
    Geometry,
    MagnetTerms,
    field_jacobian,
    field_mT,
    magnet_terms,
    sensor_frame,
    skew,
    socket_field_mT,
)
from joint_calib.rig import Rig
from joint_calib.rotations import euler_to_matrix

# Prior std of each parameter about its nominal value: tolerances of a hand-assembled joint (a
# printed ball and socket, glued magnets, a soldered PCB). NdFeB N45 grades span about ±3 % in
# remanence; the Hall sensors' sensitivity tolerance is of the same order (TLE493D-W2B6 data
# sheet), their cross-axis sensitivity ("orthogonality error") about 1 % (TLV493D-A1B6 data
# sheet); offsets of a few LSB (and the earth's field, 0.05 mT, or nearby iron on top).
PRIOR_SIGMA: dict[str, float] = {
    "magnet_position_m": 1e-3,
    "magnet_rotation_rad": math.radians(3.0),
    "magnet_strength": 0.05,
    "sensor_position_m": 1e-3,
    "sensor_rotation_rad": math.radians(3.0),
    "sensor_gain": 0.05,
    "sensor_coupling": 0.02,
    "sensor_offset_mT": 1.0,
}

LOOSE_SIGMA: dict[str, float] = {
    "magnet_position_m": 10e-3,
    "magnet_rotation_rad": 1.0,
    "magnet_strength": 0.5,
    "sensor_position_m": 10e-3,
    "sensor_rotation_rad": 1.0,
    "sensor_gain": 0.5,
    "sensor_coupling": 0.05,
    "sensor_offset_mT": 5.0,
}
"""The prior when nobody wrote the layout down (a data-driven start, :mod:`.physics_init`): it
only keeps the fit away from degenerate corners (a magnet inside a sensor), the data decide."""

QUANT_SOFTNESS = 0.1
"""The noise inside a quantisation interval is at least this fraction of the step: a reading's
likelihood is flat inside its step and falls off over ``0.1 step`` beyond its edges, so the
model's own misfit (a few % of the field) never meets a hard wall where the sensor's noise is far
below one step (the TLV493D's 8-bit mode: 1.56 mT steps, readings frozen between them)."""

HUBER_K = 3.0
"""Residuals beyond this many σ get Huber weights in the per-reading fit (a spike on one sensor
is then down-weighted instead of dragging the estimate). At 3σ the loss in efficiency on Gaussian
noise is well under 1 %."""

TABLE_MARGIN_RAD = 0.35
TABLE_STEP_RAD = 0.08
"""The start table covers the limits' bounding box widened by 20° on each side, on a 4.6° grid:
the nearest table pose lies within the Gauss–Newton basin, inside the limits and beyond."""

LM_ITERATIONS = 12
STEP_TOL_RAD = 1e-7
OUTLIER_CHI2 = 4.0
"""A fit whose χ² per usable axis exceeds this (an RMS residual of 2σ; under the noise model alone
a χ²₉ above 36 has a probability below 1e-4) is tried again without each sensor in turn."""
MIN_SENSORS_LEFT = 2
"""Leave-one-out refits keep at least this many sensors (six equations for three unknowns)."""
RESTART_CHI2 = 25.0
"""Streaming: a warm-started fit whose χ² per usable axis exceeds this restarts from the table
(after a jump, a reset, or a first reading)."""

_PAIRS = ((0, 1), (0, 2), (1, 2))
"""The cross-axis couplings of a sensor: the off-diagonal pairs of a symmetric matrix."""


# ---- the geometry's parameters --------------------------------------------------------------


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) right Jacobian ``(…, 3, 3)``: ``exp(w + dw) ≈ exp(w) exp(J_r(w) dw)``."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = skew(w)
    small = th < 1e-8
    th_s = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(th_s)) / th_s**2)
    b = np.where(small, 1.0 / 6.0, (th_s - np.sin(th_s)) / th_s**3)
    return np.eye(3) - a * k + b * (k @ k)


def _expm(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def coupling_matrix(k: np.ndarray) -> np.ndarray:
    """``(S, 3)`` couplings (xy, xz, yz) → ``(S, 3, 3)`` symmetric ``I + K`` (zero diagonal K)."""
    k = np.asarray(k, dtype=float)
    out = np.tile(np.eye(3), k.shape[:-1] + (1, 1))
    for c, (i, j) in enumerate(_PAIRS):
        out[..., i, j] += k[..., c]
        out[..., j, i] += k[..., c]
    return out


PARAMETER_BLOCKS = (
    "magnet_position_m",
    "magnet_rotation_rad",
    "magnet_strength",
    "sensor_position_m",
    "sensor_rotation_rad",
    "sensor_gain",
    "sensor_coupling",
    "sensor_offset_mT",
)


@dataclass(frozen=True)
class Layout:
    """Where each parameter sits in the fit vector ``θ`` (each scaled by its prior std).

    A sensor reads ``g ⊙ ((I + K) R_sᵀ B) + o``: per-axis gain ``g``, a symmetric cross-axis
    coupling ``K`` (the antisymmetric part is a turn, already in ``R_s``) and an offset ``o``. The
    fitted geometry keeps ``R_s (I + K)`` as its ``sensor_rotation`` (then not orthogonal), so
    the field model, the bound and the inversion use the coupling without knowing of it.
    """

    magnets: int
    sensors: int
    sigma: dict[str, float] = field(default_factory=lambda: dict(PRIOR_SIGMA))

    def shapes(self) -> dict[str, tuple[int, ...]]:
        m, s = self.magnets, self.sensors
        return {
            "magnet_position_m": (m, 3),
            "magnet_rotation_rad": (m, 3),
            "magnet_strength": (m,),
            "sensor_position_m": (s, 3),
            "sensor_rotation_rad": (s, 3),
            "sensor_gain": (s, 3),
            "sensor_coupling": (s, 3),
            "sensor_offset_mT": (s, 3),
        }

    @property
    def size(self) -> int:
        return 7 * self.magnets + 15 * self.sensors

    def split(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        t = np.asarray(theta, dtype=float)
        i = 0
        out = {}
        for name, shape in self.shapes().items():
            n = int(np.prod(shape))
            out[name] = t[i : i + n].reshape(shape) * self.sigma[name]
            i += n
        return out

    def names(self) -> list[str]:
        """One name per entry of ``θ`` (``magnet0.position_m.x`` …), in order."""
        out = []
        for name, shape in self.shapes().items():
            who, _, what = name.partition("_")
            for k in range(shape[0]):
                if len(shape) == 1:
                    out.append(f"{who}{k}.{what}")
                    continue
                axes = ("xy", "xz", "yz") if name == "sensor_coupling" else ("x", "y", "z")
                out.extend(f"{who}{k}.{what}.{a}" for a in axes)
        return out

    def apply(self, nominal: Geometry, theta: np.ndarray) -> Geometry:
        d = self.split(theta)
        return nominal.replace(
            magnet_position_m=nominal.magnet_position_m + d["magnet_position_m"],
            magnet_rotation=nominal.magnet_rotation @ _expm(d["magnet_rotation_rad"]),
            magnet_polarization_T=nominal.magnet_polarization_T
            * (1.0 + d["magnet_strength"])[:, None],
            sensor_position_m=nominal.sensor_position_m + d["sensor_position_m"],
            sensor_rotation=nominal.sensor_rotation
            @ _expm(d["sensor_rotation_rad"])
            @ coupling_matrix(d["sensor_coupling"]),
            sensor_gain=nominal.sensor_gain * (1.0 + d["sensor_gain"]),
            sensor_offset_mT=nominal.sensor_offset_mT + d["sensor_offset_mT"],
        )


def parameter_jacobian(
    geom: Geometry,
    rotation: np.ndarray,
    terms: MagnetTerms,
    layout: Layout,
    theta: np.ndarray,
    strength: np.ndarray,
) -> np.ndarray:
    """``d reading / d θ`` ``(N, S, 3, P)`` at ``geom`` (= ``layout.apply(nominal, θ)``).

    ``strength`` ``(M,)`` is ``1 + κ`` (the current polarisation over the nominal one). Closed
    forms per reading ``n``, magnet ``m``, sensor ``s``, with ``P_s = diag(g) M_sᵀ R``
    (``M_s = R_s (I + K)``, the geometry's ``sensor_rotation``) and the magnet-frame field ``b``
    and gradient ``G``: magnet position ``−P_s R_m G R_mᵀ``; magnet turn
    ``P_s R_m (−[b]× + G [u]×)``; strength ``P_s R_m b / (1+κ)``; sensor position
    ``P_s Σ_m R_m G R_mᵀ Rᵀ``; sensor turn ``diag(g) (I + K) [w]×``; coupling ``k_ij``:
    ``g_i w_j`` on axis i and ``g_j w_i`` on axis j; gain ``diag(v)``; offset ``I`` (``w`` the
    field in the sensor's frame before coupling, ``v = (I + K) w``). Turns are chained through the
    right Jacobian.
    """
    rot = np.asarray(rotation, dtype=float).reshape(-1, 3, 3)
    n, m, s = len(rot), geom.magnet_count, geom.sensor_count
    rm, rs, g = geom.magnet_rotation, geom.sensor_rotation, geom.sensor_gain
    d = layout.split(theta)
    sig = layout.sigma
    p_s = g[None, :, :, None] * np.einsum("sji,njk->nsik", rs, rot)  # (N, S, 3, 3)
    grad = terms.grad
    assert grad is not None  # the terms of field_jacobian's callers hold the gradient
    grad_ball = np.einsum("mij,nmsjk,mlk->nmsil", rm, grad, rm, optimize=True)  # R_m G R_mᵀ
    jac = np.zeros((n, s, 3, layout.size))
    col = 0

    def put(block: np.ndarray, name: str, width: int) -> None:
        nonlocal col
        jac[..., col : col + width] = block * sig[name]
        col += width

    def diagonal(values: np.ndarray) -> np.ndarray:
        """``(N, S, 3, 3)`` per-sensor blocks → ``(N, S, 3, S*3)`` block-diagonal in s."""
        blk = np.zeros((n, s, 3, s, 3))
        blk[:, np.arange(s), :, np.arange(s), :] = np.moveaxis(values, 1, 0)
        return blk.reshape(n, s, 3, s * 3)

    # magnet positions: (N, M, S, 3, 3) -> (N, S, 3, M*3)
    blk = -np.einsum("nsij,nmsjk->nsimk", p_s, grad_ball)
    put(blk.reshape(n, s, 3, m * 3), "magnet_position_m", m * 3)
    # magnet turns, chained with the right Jacobian of the parameter's rotation vector
    inner = -skew(terms.b) + terms.grad @ skew(terms.u)  # (N, M, S, 3, 3)
    blk = np.einsum(
        "nsij,mjk,nmskl,mlq->nsimq",
        p_s,
        rm,
        inner,
        _right_jacobian(d["magnet_rotation_rad"]),
        optimize=True,
    )
    put(blk.reshape(n, s, 3, m * 3), "magnet_rotation_rad", m * 3)
    # magnet strengths
    v_ball = np.einsum("mij,nmsj->nmsi", rm, terms.b) / strength[None, :, None, None]
    blk = np.einsum("nsij,nmsj->nsim", p_s, v_ball)
    put(blk, "magnet_strength", m)
    # sensor positions (block-diagonal in s)
    dx = np.einsum("nsij,nsjk,nlk->nsil", p_s, grad_ball.sum(axis=1), rot, optimize=True)
    put(diagonal(dx), "sensor_position_m", s * 3)
    # sensor turns, couplings, gains, offsets (block-diagonal in s)
    v = sensor_frame(geom, socket_field_mT(geom, rot, terms).sum(axis=1))  # (N, S, 3) pre-gain
    c = coupling_matrix(d["sensor_coupling"])  # (S, 3, 3)
    w = np.einsum("sij,nsj->nsi", np.linalg.inv(c), v)  # before the coupling
    turn = g[None, :, :, None] * (c[None] @ skew(w)) @ _right_jacobian(d["sensor_rotation_rad"])
    put(diagonal(turn), "sensor_rotation_rad", s * 3)
    v_gain = v * (g / (1.0 + d["sensor_gain"]))  # d(g0 (1+γ) v) / dγ = g0 v
    gain = np.zeros((n, s, 3, 3))
    for a in range(3):
        gain[:, :, a, a] = v_gain[:, :, a]
    put(diagonal(gain), "sensor_gain", s * 3)
    coup = np.zeros((n, s, 3, 3))
    for k, (i, j) in enumerate(_PAIRS):
        coup[:, :, i, k] = g[None, :, i] * w[:, :, j]
        coup[:, :, j, k] = g[None, :, j] * w[:, :, i]
    put(diagonal(coup), "sensor_coupling", s * 3)
    put(diagonal(np.broadcast_to(np.eye(3), (n, s, 3, 3))), "sensor_offset_mT", s * 3)
    assert col == layout.size
    return jac


# ---- readings that are quantisation intervals ------------------------------------------------


def interval_residual(
    e: np.ndarray, step: np.ndarray, noise: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residual ``r`` and ``dr/de`` of model-minus-reading errors ``e``, for readings
    that are rounded to ``step`` after Gaussian noise of std ``noise`` (broadcast to ``e``).

    The reading says the field was inside its step: its likelihood is
    ``P(e) = Φ((q/2 − e)/σ) − Φ((−q/2 − e)/σ)`` and ``r = sign(e) √(2 (log P(0) − log P(e)))``, so
    ``Σ r²`` is the negative log-likelihood (least squares minimises it exactly). Inside the step
    ``r ≈ 0`` (the interval says nothing more); far outside it ``r ≈ (|e| − q/2)/σ``. A step of 0
    is a point reading: ``r = e/σ``.
    """
    e = np.asarray(e, dtype=float)
    q = np.broadcast_to(np.asarray(step, dtype=float), e.shape)
    sig = np.broadcast_to(np.asarray(noise, dtype=float), e.shape)
    point = q <= 0
    ae = np.abs(e)
    h = np.where(point, 1.0, q / (2 * sig))
    a = h - ae / sig
    b = -h - ae / sig
    log_p = _log_diff_ndtr(a, b)
    log_p0 = _log_diff_ndtr(h, -h)
    excess = np.maximum(2.0 * (log_p0 - log_p), 0.0)
    r_abs = np.sqrt(excess)
    # dL/d|e| with L = −log P: (φ(a) − φ(b)) / (σ P)
    log_phi = -0.5 * np.log(2 * np.pi)
    d_l = (np.exp(log_phi - 0.5 * a**2 - log_p) - np.exp(log_phi - 0.5 * b**2 - log_p)) / sig
    # near e = 0: r ≈ √L''(0) e, L''(0) = 2 h φ(h) / (σ² P(0))
    curv = np.sqrt(2 * h * np.exp(log_phi - 0.5 * h**2 - log_p0)) / sig
    tiny = r_abs < 1e-6
    dr = np.where(tiny, curv, d_l / np.where(tiny, 1.0, r_abs))
    r = np.sign(e) * np.where(tiny, curv * ae, r_abs)
    r = np.where(point, e / sig, r)
    dr = np.where(point, 1.0 / sig, dr)
    return r, dr


def _log_diff_ndtr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``log(Φ(a) − Φ(b))`` for ``a > b``, accurate in both tails (the upper tail by symmetry)."""
    from scipy.special import log_ndtr

    upper = b > 0  # Φ(a) − Φ(b) = Φ(−b) − Φ(−a): keep both arguments in the lower tail
    hi = np.where(upper, -b, a)
    lo = np.where(upper, -a, b)
    l_hi, l_lo = log_ndtr(hi), log_ndtr(lo)
    return l_hi + np.log1p(-np.exp(np.minimum(l_lo - l_hi, -1e-300)))


def data_step(field_mT_: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Each sensor axis' quantisation step ``(S, 3)`` learned from the readings themselves: the
    median gap between the distinct values the axis took (0: readings that are not quantised,
    whose distinct values are as many as the readings)."""
    y = np.asarray(field_mT_, dtype=float)
    s = y.shape[1]
    out = np.zeros((s, 3))
    for k in range(s):
        for a in range(3):
            v = y[ok[:, k], k, a]
            v = v[np.isfinite(v)]
            u = np.unique(np.round(v, 9))
            if len(u) < 3 or len(u) > 0.5 * len(v):
                continue
            gaps = np.diff(u)
            out[k, a] = float(np.median(gaps[gaps > 1e-9]))
    return out


# ---- the geometry fit ------------------------------------------------------------------------


@dataclass
class GeometryFit:
    geometry: Geometry
    theta: np.ndarray
    readings: int
    residual_std_mT: np.ndarray  # (S, 3) trimmed RMS of the fit's residuals (trimmed_rms)
    nominal_residual_std_mT: np.ndarray  # (S, 3) the same for the start geometry
    cost: float
    evaluations: int
    seconds: float
    message: str
    theta_std: np.ndarray | None = None  # (P,) in units of the prior std (Gauss–Newton)
    layout: Layout | None = None
    chi2: np.ndarray | None = None  # (N,) Σ r² per fitted reading at the solution

    def summary(self) -> dict[str, Any]:
        layout = self.layout or Layout(self.geometry.magnet_count, self.geometry.sensor_count)
        d = layout.split(self.theta)
        return {
            "readings": self.readings,
            "residual_std_mT": float(np.sqrt(np.nanmean(self.residual_std_mT**2))),
            "nominal_residual_std_mT": float(np.sqrt(np.nanmean(self.nominal_residual_std_mT**2))),
            "max_magnet_shift_mm": float(np.abs(d["magnet_position_m"]).max() * 1e3),
            "max_sensor_shift_mm": float(np.abs(d["sensor_position_m"]).max() * 1e3),
            "max_turn_deg": float(
                np.degrees(
                    max(
                        np.linalg.norm(d["magnet_rotation_rad"], axis=-1).max(),
                        np.linalg.norm(d["sensor_rotation_rad"], axis=-1).max(),
                    )
                )
            ),
            "strength_pct": (d["magnet_strength"] * 100).tolist(),
            "max_gain_dev_pct": float(np.abs(d["sensor_gain"]).max() * 100),
            "max_offset_mT": float(np.abs(d["sensor_offset_mT"]).max()),
            "evaluations": self.evaluations,
            "seconds": self.seconds,
            "message": self.message,
        }

    def parameters(self) -> list[dict[str, Any]]:
        """Every fitted parameter: its name, its change from the start and that change's std
        (SI units, rotations in degrees, gains and strengths in %)."""
        layout = self.layout or Layout(self.geometry.magnet_count, self.geometry.sensor_count)
        names = layout.names()
        scale = np.concatenate(
            [np.full(int(np.prod(sh)), layout.sigma[k]) for k, sh in layout.shapes().items()]
        )
        unit = {
            "position_m": ("mm", 1e3),
            "rotation_rad": ("°", math.degrees(1.0)),
            "strength": ("%", 100.0),
            "gain": ("%", 100.0),
            "coupling": ("%", 100.0),
            "offset_mT": ("mT", 1.0),
        }
        std = self.theta_std if self.theta_std is not None else np.full(len(names), np.nan)
        out = []
        for i, name in enumerate(names):
            what = name.split(".")[1]
            u, f = unit[what]
            out.append(
                {
                    "name": name,
                    "change": float(self.theta[i] * scale[i] * f),
                    "std": float(std[i] * scale[i] * f),
                    "unit": u,
                }
            )
        return out


TRIM_QUANTILE = 0.99
"""The residual figures leave out each axis' worst 1 % (spikes, the odd reading the robust loss
down-weighted): a trimmed RMS, not a MAD, since quantised residuals are nearly uniform and a
MAD's Gaussian factor would overstate their spread by 28 %."""


def trimmed_rms(resid: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Per sensor axis, the RMS of ``(N, S, 3)`` residuals over usable rows, the largest
    ``1 − TRIM_QUANTILE`` of them left out; NaN for a sensor never usable."""
    r = np.abs(np.where(ok[..., None], resid, np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        top = np.nanquantile(r, TRIM_QUANTILE, axis=0)
        kept = np.where(r <= top[None], r, np.nan)
        return np.sqrt(np.nanmean(kept**2, axis=0))


def fit_geometry(
    nominal: Geometry,
    rotation: np.ndarray,
    field_mT_: np.ndarray,
    ok: np.ndarray,
    sigma_mT: np.ndarray,
    *,
    step_mT: np.ndarray | None = None,
    layout: Layout | None = None,
    max_evaluations: int = 40,
    loss: str = "soft_l1",
    f_scale: float = 3.0,
    progress: Callable[[str], None] | None = None,
) -> GeometryFit:
    """Fit the geometry to readings ``(N, S, 3)`` at known rotations ``(N, 3, 3)``.

    Residuals are whitened by ``sigma_mT`` ``(S, 3)`` (the noise); with ``step_mT`` ``(S, 3)``
    each reading is the interval of its quantisation step (:func:`interval_residual`, noise at
    least :data:`QUANT_SOFTNESS` × step), else a point. Flagged sensors contribute nothing; the
    prior adds one unit residual per parameter (``θ`` is in units of the layout's prior std).
    """
    import time

    t0 = time.monotonic()
    rot = np.asarray(rotation, dtype=float).reshape(-1, 3, 3)
    y = np.asarray(field_mT_, dtype=float)
    ok = np.asarray(ok, dtype=bool) & np.isfinite(y).all(axis=-1)
    y = np.where(ok[..., None], y, 0.0)
    layout = layout or Layout(nominal.magnet_count, nominal.sensor_count)
    sigma = np.broadcast_to(np.asarray(sigma_mT, dtype=float), (nominal.sensor_count, 3))
    step = (
        np.zeros_like(sigma)
        if step_mT is None
        else np.broadcast_to(np.asarray(step_mT, dtype=float), sigma.shape)
    )
    # inside a step the noise is what it is beside the rounding (σ² = noise² + q²/12)
    noise = np.sqrt(np.maximum(sigma**2 - step**2 / 12.0, 0.0))
    noise = np.where(step > 0, np.maximum(noise, QUANT_SOFTNESS * step), sigma)
    mask = np.where(ok[..., None], 1.0, 0.0)  # (N, S, 1)
    cache: dict[bytes, tuple[Geometry, MagnetTerms]] = {}

    def state(theta: np.ndarray) -> tuple[Geometry, MagnetTerms]:
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            geom = layout.apply(nominal, theta)
            cache[key] = (geom, magnet_terms(geom, rot, gradient=True))
        return cache[key]

    def model(geom: Geometry, terms: MagnetTerms) -> np.ndarray:
        total = socket_field_mT(geom, rot, terms).sum(axis=1)
        return geom.sensor_gain * sensor_frame(geom, total) + geom.sensor_offset_mT

    def whitened(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        geom, terms = state(theta)
        r, dr = interval_residual(model(geom, terms) - y, step, noise)
        # a field that is not finite (a sensor on a magnet's edge) is a large, flat misfit
        bad = ~np.isfinite(r) | ~np.isfinite(dr)
        return np.where(bad, 1e3, r) * mask, np.where(bad, 0.0, dr) * mask

    def fun(theta: np.ndarray) -> np.ndarray:
        return np.concatenate([whitened(theta)[0].reshape(-1), theta])

    def jac(theta: np.ndarray) -> np.ndarray:
        geom, terms = state(theta)
        strength = 1.0 + layout.split(theta)["magnet_strength"]
        j = parameter_jacobian(geom, rot, terms, layout, theta, strength)
        j = np.nan_to_num(j * whitened(theta)[1][..., None], nan=0.0, posinf=0.0, neginf=0.0)
        if progress is not None:
            progress(f"geometry fit: cost {0.5 * np.sum(fun(theta) ** 2):.4g}")
        return np.concatenate([j.reshape(-1, layout.size), np.eye(layout.size)])

    theta0 = np.zeros(layout.size)
    nominal_resid = model(*state(theta0)) - y
    res = least_squares(
        fun,
        theta0,
        jac=jac,
        method="trf",
        loss=loss,
        f_scale=f_scale,
        x_scale=1.0,
        max_nfev=max_evaluations,
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
    )
    geom, terms = state(res.x)
    resid = model(geom, terms) - y
    r_fit = whitened(res.x)[0]
    chi2 = np.sum(r_fit.reshape(len(rot), -1) ** 2, axis=1)
    # Gauss–Newton covariance of θ (the robust loss's Jacobian), inflated by the misfit
    jj = res.jac.T @ res.jac
    dof = max(int(mask.sum()) * 3 - layout.size, 1)
    inflate = max(1.0, float(np.sum(r_fit**2)) / dof)
    try:
        theta_std = np.sqrt(np.clip(np.diag(np.linalg.inv(jj)), 0.0, None) * inflate)
    except np.linalg.LinAlgError:
        theta_std = np.full(layout.size, np.nan)
    return GeometryFit(
        geometry=geom,
        theta=res.x,
        readings=len(rot),
        residual_std_mT=trimmed_rms(resid, ok),
        nominal_residual_std_mT=trimmed_rms(nominal_resid, ok),
        cost=float(res.cost),
        evaluations=int(res.nfev),
        seconds=time.monotonic() - t0,
        message=str(res.message),
        theta_std=theta_std,
        layout=layout,
        chi2=chi2,
    )


# ---- per-reading inversion -------------------------------------------------------------------


@dataclass
class Solution:
    rotation: np.ndarray  # (N, 3, 3)
    cov: np.ndarray  # (N, 3, 3) rad², body frame; inf where unobservable
    chi2: np.ndarray  # (N,) Σ (r/σ)² over usable axes at the solution
    dof: np.ndarray  # (N,) usable axes
    iterations: int

    @property
    def std_rad(self) -> np.ndarray:
        """Geodesic RMS spread ``sqrt(trace cov)``."""
        return np.sqrt(np.trace(self.cov, axis1=-2, axis2=-1))


def _huber_weights(r: np.ndarray) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= HUBER_K, 1.0, HUBER_K / np.maximum(a, 1e-300))


def _huber_cost(r: np.ndarray, mask: np.ndarray) -> np.ndarray:
    a = np.abs(r)
    rho = np.where(a <= HUBER_K, 0.5 * a**2, HUBER_K * a - 0.5 * HUBER_K**2)
    return (rho * mask).reshape(len(r), -1).sum(axis=1)


@dataclass
class PhysicsEstimator:
    """Per-reading maximum-likelihood orientation under a (fitted) geometry and noise model."""

    geometry: Geometry
    sigma_mT: np.ndarray  # (S, 3) the noise per axis used to weight residuals
    euler: str
    box: np.ndarray  # (3, 2) limits' bounding box, rad (for the start table)
    poses: np.ndarray | None = None  # (P, 3) angles, rad: the start table instead of the box
    _table_q: np.ndarray | None = field(default=None, repr=False)
    _table_field: np.ndarray | None = field(default=None, repr=False)
    _trees: dict[bytes, tuple[cKDTree | None, np.ndarray]] = field(default_factory=dict, repr=False)

    @classmethod
    def for_rig(cls, rig: Rig, geometry: Geometry, sigma_mT: np.ndarray) -> PhysicsEstimator:
        return cls(
            geometry, np.asarray(sigma_mT, dtype=float), rig.joint.euler, rig.limits.bounds()
        )

    @property
    def sensor_count(self) -> int:
        return self.geometry.sensor_count

    # -- the start table
    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        if self._table_q is None and self.poses is not None:
            # the poses the joint was seen in (a tracker's frame: the box of its angles is
            # nearly all of SO(3), and the field repeats itself across it)
            self._table_q = np.asarray(self.poses, dtype=float).reshape(-1, 3)
            self._table_field = field_mT(self.geometry, euler_to_matrix(self._table_q, self.euler))
        if self._table_q is None:
            axes = [
                np.arange(lo - TABLE_MARGIN_RAD, hi + TABLE_MARGIN_RAD + 1e-9, TABLE_STEP_RAD)
                for lo, hi in self.box
            ]
            q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            self._table_q = q
            self._table_field = field_mT(self.geometry, euler_to_matrix(q, self.euler))
        return self._table_q, self._table_field  # type: ignore[return-value]

    def start(self, field_: np.ndarray, ok: np.ndarray, nearest_k: int = 1) -> np.ndarray:
        """Rotations ``(N, 3, 3)`` of the nearest table poses in the whitened field, per pattern
        of usable sensors (one tree per pattern, cached); ``(N, k, 3, 3)``, nearest first, for
        ``nearest_k`` > 1."""
        q_tab, f_tab = self._table()
        n = len(field_)
        k_n = max(int(nearest_k), 1)
        out = np.empty((n, k_n, 3))
        pattern = np.packbits(ok, axis=1)
        keys, inverse = np.unique(pattern, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        for k, key in enumerate(keys):
            rows = np.flatnonzero(inverse == k)
            mask = ok[rows[0]]
            if not mask.any():
                out[rows] = q_tab[len(q_tab) // 2]
                continue
            tkey = key.tobytes()
            if tkey not in self._trees:
                data = (f_tab[:, mask] / self.sigma_mT[mask]).reshape(len(f_tab), -1)
                # a pose where the field is not finite (a sensor on a magnet's edge) is no start
                keep = np.flatnonzero(np.isfinite(data).all(axis=1))
                self._trees[tkey] = (cKDTree(data[keep]) if len(keep) else None, keep)
            tree, keep = self._trees[tkey]
            if tree is None:
                out[rows] = q_tab[len(q_tab) // 2]
                continue
            x = (field_[rows][:, mask] / self.sigma_mT[mask]).reshape(len(rows), -1)
            x = np.nan_to_num(x, nan=0.0, posinf=1e300, neginf=-1e300)
            _, nearest = tree.query(x, k=min(k_n, len(keep)))
            nearest = np.asarray(nearest).reshape(len(rows), -1)
            nearest = np.concatenate(
                [nearest, nearest[:, -1:].repeat(k_n - nearest.shape[1], 1)], 1
            )
            out[rows] = q_tab[keep[nearest]]
        rot = euler_to_matrix(out.reshape(-1, 3), self.euler).reshape(n, k_n, 3, 3)
        return rot[:, 0] if nearest_k == 1 else rot

    # -- Levenberg-Marquardt on SO(3), all readings at once
    def solve(
        self,
        field_: np.ndarray,
        ok: np.ndarray,
        start: np.ndarray | None = None,
        *,
        iterations: int = LM_ITERATIONS,
    ) -> Solution:
        """Fit each reading ``(N, S, 3)`` mT with usable sensors ``ok`` ``(N, S)``."""
        y = np.asarray(field_, dtype=float).reshape(-1, self.sensor_count, 3)
        ok = np.asarray(ok, dtype=bool).reshape(len(y), -1) & np.isfinite(y).all(axis=-1)
        y = np.where(ok[..., None], y, 0.0)
        n = len(y)
        rot = self.start(y, ok) if start is None else np.array(start, dtype=float)
        mask = np.broadcast_to(ok[..., None], y.shape).astype(float)
        inv_s = 1.0 / self.sigma_mT

        def evaluate(r: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            f, j = field_jacobian(self.geometry, r)
            res = (f - y[rows]) * inv_s * mask[rows]
            jac = j * (inv_s * mask[rows])[..., None]
            return res, jac

        res, jac = evaluate(rot, np.arange(n))
        cost = _huber_cost(res, mask)
        lam = np.full(n, 1e-3)
        active = np.ones(n, dtype=bool)
        done = 0
        for it in range(iterations):
            idx = np.flatnonzero(active)
            if len(idx) == 0:
                break
            done = it + 1
            r_a = res[idx].reshape(len(idx), -1)
            j_a = jac[idx].reshape(len(idx), -1, 3)
            w = _huber_weights(r_a)
            h = np.einsum("nak,na,nal->nkl", j_a, w, j_a)
            g = np.einsum("nak,na,na->nk", j_a, w, r_a)
            damp = h + lam[idx, None, None] * (
                np.eye(3) * np.maximum(np.trace(h, axis1=1, axis2=2)[:, None, None] / 3, 1e-12)
            )
            delta = -np.linalg.solve(damp, g[..., None])[..., 0]
            cand = rot[idx] @ _expm(delta)
            res_c, jac_c = evaluate(cand, idx)
            cost_c = _huber_cost(res_c, mask[idx])
            better = cost_c <= cost[idx]
            acc = idx[better]
            rot[acc], res[acc], jac[acc], cost[acc] = (
                cand[better],
                res_c[better],
                jac_c[better],
                cost_c[better],
            )
            lam[acc] = np.maximum(lam[acc] / 3.0, 1e-9)
            lam[idx[~better]] *= 4.0
            step = np.linalg.norm(delta, axis=1)
            # a step this small changes nothing that is reported, accepted or not
            converged = (step < STEP_TOL_RAD) | (lam[idx] > 1e6)
            active[idx[converged]] = False
        j_f = jac.reshape(n, -1, 3)
        info = np.einsum("nak,nal->nkl", j_f, j_f)
        cov = _inverse_or_inf(info)
        chi2 = np.sum(res.reshape(n, -1) ** 2, axis=1)
        return Solution(rot, cov, chi2, 3 * ok.sum(axis=1), done)

    def solve_robust(
        self, field_: np.ndarray, ok: np.ndarray, start: np.ndarray | None = None
    ) -> Solution:
        """:meth:`solve`, then, for readings whose fit is poor (χ² per usable axis above
        :data:`OUTLIER_CHI2`), a refit without each usable sensor in turn; the best of those
        replaces the full fit when it explains the remaining sensors well. One unflagged faulty
        sensor (a spike, a frozen reading) is then left out instead of bending the estimate."""
        y = np.asarray(field_, dtype=float).reshape(-1, self.sensor_count, 3)
        ok = np.asarray(ok, dtype=bool).reshape(len(y), -1) & np.isfinite(y).all(axis=-1)
        sol = self.solve(y, ok, start)
        per_axis = sol.chi2 / np.maximum(sol.dof, 1)
        poor = np.flatnonzero((per_axis > OUTLIER_CHI2) & (ok.sum(axis=1) > MIN_SENSORS_LEFT))
        if len(poor) == 0:
            return sol
        best = per_axis[poor].copy()
        for s in range(self.sensor_count):
            ok_s = ok[poor].copy()
            ok_s[:, s] = False
            fit = self.solve(y[poor], ok_s, sol.rotation[poor])
            score = fit.chi2 / np.maximum(fit.dof, 1)
            take = (score < best) & ok[poor, s] & (score < OUTLIER_CHI2)
            rows = poor[take]
            best[take] = score[take]
            sol.rotation[rows], sol.cov[rows] = fit.rotation[take], fit.cov[take]
            sol.chi2[rows], sol.dof[rows] = fit.chi2[take], fit.dof[take]
        return sol

    def estimate(self, field_: np.ndarray, ok: np.ndarray) -> Solution:
        """Offline: every reading from the start table; readings without a usable sensor keep
        the previous reading's estimate (identity for the first) and an infinite covariance."""
        sol = self.solve_robust(field_, ok)
        ok_any = (np.asarray(ok, dtype=bool) & np.isfinite(field_).all(axis=-1)).any(axis=1)
        if not ok_any.all():
            idx = np.where(ok_any, np.arange(len(ok_any)), -1)
            idx = np.maximum.accumulate(idx)
            prev = np.where(idx >= 0, idx, 0)
            sol.rotation = np.where((idx >= 0)[:, None, None], sol.rotation[prev], np.eye(3)[None])
            sol.cov[~ok_any] = np.inf
        return sol


def _inverse_or_inf(info: np.ndarray) -> np.ndarray:
    finite = np.isfinite(info).all(axis=(1, 2))  # a geometry whose field is NaN somewhere
    info = np.where(finite[:, None, None], info, np.eye(3))
    vals, vecs = np.linalg.eigh(info)
    good = vals[:, :1] > 1e-12 * np.maximum(vals[:, -1:], 1e-300)
    inv = np.where(good, 1.0 / np.maximum(vals, 1e-300), np.inf)
    cov = np.einsum("nik,nk,njk->nij", vecs, np.where(np.isfinite(inv), inv, 0.0), vecs)
    cov[~good[:, 0] | ~finite] = np.inf
    return cov


# ---- one reading at a time: the streaming fast path -----------------------------------------

_CORNER_SIGNS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
_PARITY = np.prod(_CORNER_SIGNS, axis=1)  # (8,) the sign of each corner in the field's sums
_NEXT, _LAST = np.array([1, 2, 0]), np.array([2, 0, 1])  # the other two axes of each axis
# third derivatives T_aab = −(d_a / r) / (r + d_c), c the axis neither a nor b: one per (a, c)
_QA = np.array([0, 0, 1, 1, 2, 2])
_QC = np.array([1, 2, 0, 2, 0, 1])
_LEVI = np.zeros((3, 9))  # skew(v) = (v @ _LEVI).reshape(3, 3)
for _c, (_a, _b) in enumerate(((1, 2), (2, 0), (0, 1))):
    _LEVI[_c, _a * 3 + _b], _LEVI[_c, _b * 3 + _a] = -1.0, 1.0


def _corner_terms() -> tuple[np.ndarray, np.ndarray]:
    """How the 13 corner sums (``K_aa``, ``ln(r + d_a)``, the six ``T_aab``, ``T_xyz``) make the
    field ``b = K J`` ``(3, 13, 3 [J])`` and the symmetric third-derivative tensor
    ``T_ijk`` ``(27, 13)`` (``T_aaa = −T_abb − T_acc``: K's trace is constant outside)."""
    b = np.zeros((3, 13, 3))
    for a in range(3):
        b[a, a, a] = 1.0  # K_aa J_a
        for other in (_NEXT[a], _LAST[a]):
            c = 3 - a - other
            b[a, 3 + c, other] = -1.0  # K_ab = −ln(r + d_c)
    pair = {(int(a), int(c)): 6 + k for k, (a, c) in enumerate(zip(_QA, _QC, strict=True))}
    t = np.zeros((3, 3, 3, 13))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                axes = sorted((i, j, k))
                if len(set(axes)) == 3:
                    t[i, j, k, 12] = 1.0
                elif len(set(axes)) == 2:
                    a = axes[1]  # the repeated axis
                    other = axes[0] if axes[2] == a else axes[2]
                    t[i, j, k, pair[(a, 3 - a - other)]] = 1.0
                else:  # T_aaa = −T_bba − T_cca
                    a = i
                    for other in (_NEXT[a], _LAST[a]):
                        t[i, j, k, pair[(other, 3 - a - other)]] = -1.0
    return b, t.reshape(27, 13)


_B_OF_SUMS, _T_OF_SUMS = _corner_terms()


class ReadingField:
    """One orientation's readings ``(S, 3)`` mT and their Jacobian ``(S, 3, 3)`` mT/rad in closed
    form: the model of :func:`joint_calib.field.field_jacobian`, every constant of the geometry
    laid out once, for the streaming path.

    A uniformly polarised cuboid's field is a sum over its eight corners of ``K(d) J / 4π``
    (``d`` the sensor's offset from a corner, ``r = |d|``): ``K_aa = atan(d_b d_c / (d_a r))``,
    ``K_ab = −ln(r + d_c)`` (Yang 1990; Camacho 2013). ``K`` is a Hessian, so its spatial
    derivatives are the symmetric third derivatives ``T_aab = −(d_a / r) / (r + d_c)``,
    ``T_xyz = −1 / r``, ``T_aaa = −T_abb − T_acc``: the field's gradient in closed form where
    ``field_jacobian`` takes a central difference (they agree to 1e-7 relative; a test keeps
    them so). ``ln(r + d)`` and ``1 / (r + d)`` are taken in their cancellation-free forms where
    ``d < 0``. Everything after the 13 corner sums is linear in them with constant coefficients
    (the polarisations, the magnets' turns), so one matrix product gives the ball-frame field and
    its gradient at every sensor: ~50 µs per orientation against ~0.6 ms through magpylib's core,
    whose per-call checks and mirroring dominate at 7 × M × S points.
    """

    def __init__(self, geom: Geometry):
        m = geom.magnet_count
        self.sensor_position = np.ascontiguousarray(geom.sensor_position_m)  # (S, 3)
        self.magnet_position = np.ascontiguousarray(geom.magnet_position_m)[:, None, :]  # (M,1,3)
        self.magnet_rotation = np.ascontiguousarray(geom.magnet_rotation)  # (M, 3, 3)
        corners = _CORNER_SIGNS[None] * geom.magnet_dimension_m[:, None, :] / 2.0  # (M, 8, 3)
        self.corners = np.ascontiguousarray(corners.transpose(2, 0, 1))[:, :, :, None]
        pol = geom.magnet_polarization_T * (1e3 / (4.0 * np.pi))  # (M, 3) mT, with the 1/4π
        rm = geom.magnet_rotation
        # ball-frame field v_a = Σ_m R_m[a, i] b_i, b_i = Σ_n B[i, n, j] J_j sums_n
        field_part = np.einsum("mai,inj,mj->anm", rm, _B_OF_SUMS, pol)  # (3, 13, M)
        # ball-frame gradient Σ_m R_m G R_mᵀ, G_ik = Σ_j T_ijk J_j
        t = _T_OF_SUMS.reshape(3, 3, 3, 13)
        grad_part = np.einsum("mai,ijkn,mj,mbk->abnm", rm, t, pol, rm).reshape(9, 13, m)
        both = np.concatenate([field_part, grad_part])  # (12, 13, M)
        both[:, 6:13] *= -1.0  # the terms are computed as d_a / r / (r + d_c) and 1 / r
        # the corners' signs folded in: (12, 13 · M · 8) against the terms laid out (13, M, 8, S)
        self.combine = np.ascontiguousarray(
            (both[:, :, :, None] * _PARITY[None, None, None, :]).reshape(12, -1)
        )
        # d[a, m, c, s] = Σ_j R_m[j, a] y_s[j] − (R_mᵀ p_m + corner_mc)_a: one product for all
        self.to_corners = np.ascontiguousarray(
            np.broadcast_to(rm.transpose(2, 0, 1)[:, :, None, :], (3, m, 8, 3)).reshape(-1, 3)
        )
        local = np.einsum("mja,mj->am", rm, geom.magnet_position_m)  # R_mᵀ p_m
        self.corner_offset = (local[:, :, None] + corners.transpose(2, 0, 1)).reshape(-1, 1)
        self.shape = (3, m, 8, geom.sensor_count)
        self.sensor_position_t = np.ascontiguousarray(geom.sensor_position_m.T)  # (3, S)
        # gain ⊙ M_sᵀ, M_s the (coupled) sensor rotation
        self.sensor_map = np.ascontiguousarray(
            geom.sensor_gain[:, :, None] * geom.sensor_rotation.transpose(0, 2, 1)
        )
        self.offset = np.ascontiguousarray(geom.sensor_offset_mT)
        self.sensor_count = geom.sensor_count
        self._terms = np.empty((13,) + (m, 8, geom.sensor_count))
        self._both = np.empty((geom.sensor_count, 3, 4))

    def __call__(self, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Readings ``(S, 3)`` and ``d reading / d δ`` ``(S, 3, 3)`` for a body-frame turn
        ``R → R·exp([δ]×)`` (as :func:`joint_calib.field.rotation_jacobian`)."""
        y_t = rotation.T @ self.sensor_position_t  # (3, S): Rᵀ x_s, the sensors in the ball frame
        d = (self.to_corners @ y_t - self.corner_offset).reshape(self.shape)  # (3, M, 8, S)
        d_next, d_last = d[_NEXT], d[_LAST]
        rho2 = d_next * d_next + d_last * d_last  # r² − d_a² without the cancellation
        r = np.sqrt(rho2[0] + d[0] * d[0])
        out = self._terms
        # few array operations (each costs ~10 µs where the loop has slept, as a reading's does)
        with np.errstate(divide="ignore", invalid="ignore"):
            rd = r + np.abs(d)
            # r + d, as ρ² / (r − d) where d < 0 (no cancellation)
            rpd = np.where(d < 0, rho2 / rd, rd)
            np.log(rpd, out=out[3:6])  # ln(r + d)
            inv = np.divide(1.0, rpd, out=rpd)  # 1 / (r + d)
            np.arctan(d_next * d_last / (d * r), out=out[0:3])
            np.multiply(d[_QA] / r, inv[_QC], out=out[6:12])
            np.divide(1.0, r, out=out[12])
        both = self.combine @ out.reshape(-1, out.shape[-1])  # (12, S)
        v = both[0:3].T  # (S, 3) ball-frame field
        g_ball = both[3:12].T.reshape(-1, 3, 3)
        # the magnet turns with the ball, the sensor (seen from the ball) the other way
        cols = self._both
        cols[:, :, 0] = v
        np.subtract(
            g_ball @ (y_t.T @ _LEVI).reshape(-1, 3, 3), (v @ _LEVI).reshape(-1, 3, 3),
            out=cols[:, :, 1:],
        )  # fmt: skip
        mapped = (self.sensor_map @ rotation) @ cols  # (S, 3, 4): gain ⊙ M_sᵀ R [v | d_ball]
        return mapped[:, :, 0] + self.offset, mapped[:, :, 1:]


TRACK_STEPS = 3
"""Streaming: Gauss–Newton steps from the previous reading's estimate (its field and Jacobian
kept, so the first step costs no evaluation). At 65 Hz the joint turns a few mrad between
readings and the steps converge quadratically from there while no axis is Huber-weighted; where
one is, the iteration converges linearly and goes on, up to :data:`LM_ITERATIONS` in all."""
TRACK_TOL_RAD = 1e-6
"""A tracked fit has converged when its last step is below this: what is left is far below
any noise (0.1° is 1.7e-3 rad). Where some axis is Huber-weighted the iteration converges
linearly, so the step must be this small."""
TRACK_TOL_QUADRATIC_RAD = 1e-4
"""... and where none is (the Gauss–Newton iteration converges quadratically), a step below this
leaves an error of the order of its square, 1e-8 rad: the step is then taken on the
linearisation without evaluating the field again (one evaluation per reading instead of two)."""


def _huber_cost_of(r: np.ndarray, a_max: float) -> float:
    """:func:`_huber_cost_single` of residuals ``r`` whose largest magnitude is ``a_max``: where
    no axis is Huber-weighted (most readings) half their squared norm, in one array operation."""
    if a_max <= HUBER_K:
        return 0.5 * float(r @ r)
    return _huber_cost_single(r)


def _huber_cost_single(r: np.ndarray) -> float:
    """:func:`_huber_cost` of one reading's whitened residuals (zero on unusable axes)."""
    a = np.abs(r)
    return float(np.where(a <= HUBER_K, 0.5 * a * a, HUBER_K * a - 0.5 * HUBER_K**2).sum())


def _damped_step(h: np.ndarray, g: np.ndarray, lam: float) -> list[float] | None:
    """``−(H + λ tr(H)/3 I)⁻¹ g`` for one reading's ``3 × 3`` ``H`` (Cramer's rule in scalar
    arithmetic: a tenth of ``np.linalg.solve``'s call on one system); None if singular."""
    (a, b, c), (d, e, f), (p, q, r) = h.tolist()
    add = lam * max((a + e + r) / 3.0, 1e-12)
    a, e, r = a + add, e + add, r + add
    g0, g1, g2 = g.tolist()
    c0, c1, c2 = e * r - f * q, f * p - d * r, d * q - e * p  # cofactors of the first row
    det = a * c0 + b * c1 + c * c2
    if not (det != 0.0 and math.isfinite(det)):
        return None
    inv = 1.0 / det
    return [
        -inv * (c0 * g0 + (c * q - b * r) * g1 + (b * f - c * e) * g2),
        -inv * (c1 * g0 + (a * r - c * p) * g1 + (c * d - a * f) * g2),
        -inv * (c2 * g0 + (b * p - a * q) * g1 + (a * e - b * d) * g2),
    ]


def _spread(info: np.ndarray) -> float:
    """``sqrt(trace(info⁻¹))`` of one reading's ``3 × 3`` information (the geodesic spread), as
    :func:`_inverse_or_inf` gives it: ∞ where an eigenvalue is below 1e-12 of the largest."""
    (a, b, c), (d, e, f), (p, q, r) = info.tolist()
    c0, c1, c2 = e * r - f * q, f * p - d * r, d * q - e * p
    det = a * c0 + b * c1 + c * c2
    tr = a + e + r
    # λ_min ≥ det / tr², so this keeps well inside _inverse_or_inf's 1e-12; the rest go there
    if math.isfinite(det) and tr > 0 and det > 1e-9 * tr**3:
        return math.sqrt((c0 + (a * r - c * p) + (a * e - b * d)) / det)
    cov = _inverse_or_inf(info[None])[0]
    return float(np.sqrt(cov[0, 0] + cov[1, 1] + cov[2, 2]))


def _expm_single(w: Sequence[float]) -> np.ndarray:
    """``exp([w]×)`` of one rotation vector (Rodrigues' formula in scalar arithmetic: the
    streaming path's turn, several times faster than scipy's on one vector)."""
    x, y, z = w
    th2 = x * x + y * y + z * z
    if th2 < 1e-24:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
            [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
            [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


@dataclass
class ReadingFit:
    """One reading's fit: its rotation, the field and Jacobian there (the next reading's warm
    start reuses them), χ², the usable axes, the geodesic spread, and whether it converged."""

    rotation: np.ndarray  # (3, 3)
    field: np.ndarray  # (S, 3) mT, the model at ``rotation``
    jacobian: np.ndarray  # (S, 3, 3)
    chi2: float
    dof: int
    std: float  # rad, sqrt(trace cov); inf where unobservable
    converged: bool
    iterations: int

    @property
    def per_axis(self) -> float:
        return self.chi2 / max(self.dof, 1)

    @property
    def finite(self) -> bool:
        return bool(np.isfinite(self.rotation).all() and math.isfinite(self.chi2))


class ReadingSolver:
    """:meth:`PhysicsEstimator.solve` / :meth:`~PhysicsEstimator.solve_robust` for one reading
    on :class:`ReadingField`: the same Huber-weighted cost, damping, acceptance and stopping
    rules, without the batch path's per-call array set-up."""

    def __init__(self, estimator: PhysicsEstimator):
        self.estimator = estimator
        self.field = ReadingField(estimator.geometry)
        self.inv_sigma = 1.0 / np.asarray(estimator.sigma_mT, dtype=float)
        self.sensor_count = estimator.sensor_count

    def evaluate(self, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.field(rotation)

    def solve(
        self,
        y: np.ndarray,
        ok: np.ndarray,
        rotation: np.ndarray,
        at: tuple[np.ndarray, np.ndarray] | None = None,
        *,
        iterations: int = LM_ITERATIONS,
        tol: float = STEP_TOL_RAD,
        tol_quadratic: float | None = None,
    ) -> ReadingFit:
        """Levenberg–Marquardt from ``rotation`` (whose field and Jacobian ``at`` may be given)
        on readings ``y`` ``(S, 3)`` (zero where not ``ok``), usable sensors ``ok`` ``(S,)``.

        It stops at a step below ``tol`` (below ``tol_quadratic`` where no axis is
        Huber-weighted), taken on the linearisation (``f + J δ``, ``J`` kept) instead of a new
        evaluation: what that leaves out is of the order of the step squared."""
        tol_q = tol if tol_quadratic is None else tol_quadratic
        scale = self.inv_sigma * ok[:, None]  # (S, 3) whitening, 0 on unusable sensors
        scale_j = scale[..., None]
        rot = rotation
        f, j = self.field(rot) if at is None else at
        res = ((f - y) * scale).reshape(-1)
        jm = (j * scale_j).reshape(-1, 3)
        a = np.abs(res)
        a_max = float(a.max())
        cost = _huber_cost_of(res, a_max)
        lam = 1e-3
        step = math.inf
        done = 0
        for it in range(iterations):
            done = it + 1
            stop = tol
            if a_max <= HUBER_K:
                h = jm.T @ jm
                g = jm.T @ res
                stop = tol_q
            else:
                jw = jm.T * np.where(a <= HUBER_K, 1.0, HUBER_K / np.maximum(a, 1e-300))
                h = jw @ jm
                g = jw @ res
            delta = _damped_step(h, g, lam)
            if delta is None:
                break
            step = math.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])
            cand = rot @ _expm_single(delta)
            if step < stop:  # converged: the last, tiny step on the linearisation
                d = np.asarray(delta)
                f = f + j @ d
                rot = cand
                res = res + jm @ d
                break
            f_c, j_c = self.field(cand)
            res_c = ((f_c - y) * scale).reshape(-1)
            a_c = np.abs(res_c)
            a_max_c = float(a_c.max())
            cost_c = _huber_cost_of(res_c, a_max_c)
            if cost_c <= cost:
                rot, f, j, res, a, a_max, cost = cand, f_c, j_c, res_c, a_c, a_max_c, cost_c
                jm = (j * scale_j).reshape(-1, 3)
                lam = max(lam / 3.0, 1e-9)
            else:
                lam *= 4.0
            if lam > 1e6:
                break
        return ReadingFit(
            rot, f, j, float(res @ res), 3 * int(ok.sum()), _spread(jm.T @ jm), step < stop, done
        )

    def solve_robust(
        self,
        y: np.ndarray,
        ok: np.ndarray,
        rotation: np.ndarray,
        at: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> ReadingFit:
        """:meth:`solve`, then, where the fit is poor, a refit without each usable sensor in turn
        (as :meth:`PhysicsEstimator.solve_robust`)."""
        fit = self.solve(y, ok, rotation, at)
        if not (fit.per_axis > OUTLIER_CHI2 and int(ok.sum()) > MIN_SENSORS_LEFT):
            return fit
        best, best_score = fit, fit.per_axis
        for s in range(self.sensor_count):
            if not ok[s]:
                continue
            ok_s = ok.copy()
            ok_s[s] = False
            alt = self.solve(y, ok_s, fit.rotation, (fit.field, fit.jacobian))
            score = alt.per_axis
            if score < best_score and score < OUTLIER_CHI2:
                best, best_score = alt, score
        return best

    def cold(self, y: np.ndarray, ok: np.ndarray) -> ReadingFit:
        """From the start table's nearest pose (a first reading, or a warm fit that is poor)."""
        start = self.estimator.start(y[None], ok[None])[0]
        return self.solve_robust(y, ok, start)
