"""The clock offset between the tracker stream and the magnetic stream, from the data alone.

Convention (the log format's time semantics): a magnetic reading with publish time ``p`` shows
the same physical instant as the tracker poll stamped ``p - offset``; ``offset`` =
``tracker_to_magnetic_offset_ns`` = magnetic clock offset − tracker latency.

Two stages:

1. **Motion-energy cross-correlation** (model-free, coarse). The trackers' relative angular speed
   and the magnetic field's rate of change both peak when the joint moves fast; their normalised
   cross-correlation on a 5 ms grid (FFT) peaks at the offset. Where this is the answer (no
   field regression), the peak is refined on the *continuous-time* correlation (the magnetic
   series is re-interpolated at every trial shift) by bounded golden-section search, so it is
   not tied to the grid; as the regression's start, the grid's peak interpolated by a parabola
   is as good (the motion-energy peak's own bias is larger: 22 ms on a simulated hour).
2. **Field regression** (fine, sub-millisecond). With the right offset the field is a function
   of the orientation alone, ``B(p) = f(R(p - offset))``. A residual offset ``ε`` adds a
   velocity-dependent term: ``B ≈ f(R) - ε·dB/dt``. Fitting ``f`` as a polynomial of the
   relative orientation (rotation vector about the mean) jointly with the single coefficient of
   ``dB/dt`` over every sensor axis gives ``ε`` in closed form; polynomial misfit depends on the
   position only, not on the direction of motion, so it adds noise, not bias. Iterated to a
   fixed point (which also removes the errors-in-variables shrinkage of the ``dB/dt`` term).
   The uncertainty is a block jackknife over contiguous stretches of the log (honest for
   correlated residuals).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.spatial.transform import Rotation

from joint_calib.rotations import compose

from .interp import nominal_period_ns, slerp

GRID_S = 0.005
MAX_OFFSET_S = 1.0
MAX_POLY_DEGREE = 17
JACKKNIFE_BLOCKS = 16
MAX_REGRESSION_SAMPLES = 12_000
TYPICAL_SLOPE = 0.6  # dc/d(offset) at high degree (the dB/dt term is diluted, see below)
SECANT_ACCEPT_NS = 5e5
FEATURE_BLOCK = 2048
GRAM_ROWS = 256


@dataclass
class ClockEstimate:
    """The tracker → magnetic clock offset (ns) with its uncertainty and how it was found."""

    offset_ns: float
    uncertainty_ns: float
    method: str
    coarse_offset_ns: float | None = None
    coarse_peak: float | None = None  # normalised correlation at the peak (0..1)
    samples: int = 0
    iterations: list[float] = field(default_factory=list)
    note: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["offset_ms"] = self.offset_ns / 1e6
        d["uncertainty_ms"] = self.uncertainty_ns / 1e6
        return d


# ---- motion energy -------------------------------------------------------------------------


def tracker_motion_energy(
    t_ns: np.ndarray, quat: np.ndarray, max_gap_ns: float
) -> tuple[np.ndarray, np.ndarray]:
    """Relative angular speed (rad/s) at the midpoints of consecutive polls; NaN across gaps."""
    t_ns = np.asarray(t_ns, np.int64)
    if len(t_ns) < 2:
        return np.zeros(0, np.int64), np.zeros(0)
    r = Rotation.from_quat(quat)
    ang = compose(r[:-1].inv(), r[1:]).magnitude()
    dt = np.diff(t_ns).astype(float)
    speed = np.where((dt > 0) & (dt <= max_gap_ns), ang / np.where(dt > 0, dt, 1) * 1e9, np.nan)
    return t_ns[:-1] + np.diff(t_ns) // 2, speed


def magnetic_motion_energy(
    t_ns: np.ndarray, field_mT: np.ndarray, ok: np.ndarray, max_gap_ns: float
) -> tuple[np.ndarray, np.ndarray]:
    """The field's rate of change (mT/s, norm over usable sensors) at midpoints; NaN where none."""
    t_ns = np.asarray(t_ns, np.int64)
    if len(t_ns) < 2:
        return np.zeros(0, np.int64), np.zeros(0)
    d = np.subtract(field_mT[1:], field_mT[:-1], dtype=np.float64)  # (N-1, S, 3)
    both = ok[1:] & ok[:-1]
    sq = np.where(both, np.einsum("nsk,nsk->ns", d, d), 0.0).sum(axis=1)
    n_ok = both.sum(axis=1)
    dt = np.diff(t_ns).astype(float)
    good = (n_ok > 0) & (dt > 0) & (dt <= max_gap_ns)
    rate = np.full(len(dt), np.nan)
    rate[good] = np.sqrt(sq[good] * (ok.shape[1] / n_ok[good])) / dt[good] * 1e9
    return t_ns[:-1] + np.diff(t_ns) // 2, rate


def _standardise(x: np.ndarray) -> np.ndarray:
    good = np.isfinite(x)
    if good.sum() < 2:
        return np.zeros_like(x)
    mu, sd = x[good].mean(), x[good].std()
    return np.where(good, (x - mu) / (sd if sd > 0 else 1.0), 0.0)


FINE = 8
"""The refinement samples the magnetic series this many times finer than the grid, once."""


def _stretches(t: np.ndarray, gap_ns: float) -> list[tuple[int, int]]:
    """``(first, last)`` times of the stretches of sorted ``t`` that gaps longer than ``gap_ns``
    separate: the grid covers only these, so memory follows the data, not the time span."""
    if len(t) == 0:
        return []
    cut = np.flatnonzero(np.diff(t) > gap_ns)
    starts = np.r_[0, cut + 1]
    ends = np.r_[cut, len(t) - 1]
    return [(int(t[i]), int(t[j])) for i, j in zip(starts, ends, strict=True)]


def correlate_offset(
    t_a: np.ndarray,
    a: np.ndarray,
    t_b: np.ndarray,
    b: np.ndarray,
    *,
    max_offset_s: float = MAX_OFFSET_S,
    grid_s: float = GRID_S,
    continuous: bool = True,
) -> tuple[float, float]:
    """Offset (ns) maximising corr(a(t), b(t + offset)) and the normalised peak value.

    ``a`` is on the tracker clock, ``b`` on the magnetic clock. Coarse FFT on a grid (per stretch
    of data: a gap longer than twice the search range splits the log, so a log with a day-long
    gap costs what its data cost), then a golden-section search of the continuous-time
    correlation in a window of three grid steps around the peak, on the magnetic series sampled
    once, :data:`FINE` times finer than the grid, and a last search within one fine step that
    evaluates it exactly (a few whole-log interpolations instead of one per trial shift).
    ``continuous=False`` stops at the grid's peak, interpolated by a parabola through its
    neighbours: the start of the field regression, which the search's precision would not help
    (the motion-energy peak itself can sit several grid steps from the offset: 22 ms on a
    simulated hour), at about a third of the cost on long logs (0.17 s against 0.57 s there).
    """
    h = grid_s * 1e9
    m = int(np.ceil(max_offset_s / grid_s))
    grids = _grids(t_a, a, t_b, b, max_offset_s, grid_s)
    # a on the grids; b on grids that cover every trial shift; NaN (gaps) count as zero after
    # standardising (over all stretches together)
    ag = _split_like(_standardise(np.concatenate([_interp_nan(g, t_a, a) for g in grids])), grids)
    b_grids = [g[0] - m * h + np.arange(len(g) + 2 * m) * h for g in grids]
    bg = _split_like(
        _standardise(np.concatenate([_interp_nan(g, t_b, b) for g in b_grids])), b_grids
    )
    corr = np.zeros(2 * m + 1)
    for ak, bk in zip(ag, bg, strict=True):
        nfft = 1 << int(np.ceil(np.log2(len(bk) + len(ak))))
        # corr[j] = sum_t a(t) b(t + (j - m) h)
        corr += np.fft.irfft(np.conj(np.fft.rfft(ak, nfft)) * np.fft.rfft(bk, nfft), nfft)[
            : 2 * m + 1
        ]
    j = int(np.argmax(corr))
    coarse = (j - m) * h
    norm = np.sqrt(
        sum(float(np.sum(ak * ak)) for ak in ag)
        * sum(float(np.sum(bk[m : m + len(ak)] ** 2)) for ak, bk in zip(ag, bg, strict=True))
    )
    norm = norm or 1.0
    if continuous:
        best = _refine(grids, ag, t_b, b, coarse, h, m)
    else:
        best = coarse + _parabola_peak(corr, j) * h
    return best, _exact_correlation(grids, ag, t_b, b, best) / norm


def _parabola_peak(corr: np.ndarray, j: int) -> float:
    """The vertex of the parabola through ``corr[j - 1 : j + 2]`` relative to ``j`` (grid steps,
    within ±0.5); 0 at the ends of the search range or on a flat top."""
    if j == 0 or j == len(corr) - 1:
        return 0.0
    lo, mid, hi = corr[j - 1], corr[j], corr[j + 1]
    curv = lo - 2.0 * mid + hi
    if not curv < 0:
        return 0.0
    return float(np.clip(0.5 * (lo - hi) / curv, -0.5, 0.5))


def _exact_correlation(
    grids: list[np.ndarray], ag: list[np.ndarray], t_b: np.ndarray, b: np.ndarray, off: float
) -> float:
    bb = _standardise(np.concatenate([_interp_nan(g + off, t_b, b) for g in grids]))
    return float(np.dot(np.concatenate(ag), bb))


def _refine(
    grids: list[np.ndarray],
    ag: list[np.ndarray],
    t_b: np.ndarray,
    b: np.ndarray,
    coarse: float,
    h: float,
    m: int,
) -> float:
    """The continuous-time correlation's peak within ±1.5 grid steps of ``coarse``: a
    golden-section search on the magnetic series sampled once :data:`FINE` times finer than the
    grid, then one within a fine step that evaluates the correlation exactly."""
    # scipy.optimize costs 60 ms to import: not on the path of the commands that only read a
    # calibration (viz, info)
    from scipy.optimize import minimize_scalar

    hf = h / FINE
    fine = [
        _interp_nan(g[0] - m * h + np.arange((len(g) + 2 * m) * FINE + 1) * hf, t_b, b)
        for g in grids
    ]
    a_all = np.concatenate(ag)

    def neg_corr(off: float) -> float:
        # b(grid_j + off) = fine[FINE j + (off + m h) / hf], linear between the two neighbours;
        # standardised over the shifted window, as the coarse correlation is
        pos = (off + m * h) / hf
        i0 = int(np.floor(pos))
        f = pos - i0
        parts = []
        for ak, fk in zip(ag, fine, strict=True):
            n = len(ak)
            lo = fk[i0 : i0 + FINE * n : FINE]
            hi = fk[i0 + 1 : i0 + 1 + FINE * n : FINE]
            mix = (1 - f) * lo + f * hi
            # at the edge of the data one neighbour is outside it: the other one is the value
            parts.append(np.where(np.isnan(hi), lo, np.where(np.isnan(lo), hi, mix)))
        return -float(np.dot(a_all, _standardise(np.concatenate(parts))))

    res = minimize_scalar(
        neg_corr,
        bounds=(coarse - 1.5 * h, coarse + 1.5 * h),
        method="bounded",
        options={"xatol": 1e3},
    )  # 1 µs
    best = float(res.x) if res.success else coarse

    def exact(off: float) -> float:
        return _exact_correlation(grids, ag, t_b, b, off)

    # the fine samples are exact only on their lattice: the last step, within one lattice step
    # of the best, evaluates the correlation exactly (a few evaluations, not the whole search)
    res = minimize_scalar(
        lambda off: -exact(off),
        bounds=(best - hf, best + hf),
        method="bounded",
        options={"xatol": 1e4},
    )  # 10 µs
    if res.success and -res.fun >= exact(best):
        best = float(res.x)
    return best


def _grids(
    t_a: np.ndarray,
    a: np.ndarray,
    t_b: np.ndarray,
    b: np.ndarray,
    max_offset_s: float,
    grid_s: float,
) -> list[np.ndarray]:
    """The correlation grid, one piece per stretch of data (see :func:`correlate_offset`)."""
    a_ok, b_ok = np.isfinite(a), np.isfinite(b)
    if a_ok.sum() < 16 or b_ok.sum() < 16:
        raise ValueError("too few samples with motion to correlate")
    h = grid_s * 1e9
    tb_lo, tb_hi = t_b[b_ok][0] - max_offset_s * 1e9, t_b[b_ok][-1] + max_offset_s * 1e9
    grids = []
    for s0, s1 in _stretches(np.asarray(t_a[a_ok], np.int64), 2 * max_offset_s * 1e9):
        g0, g1 = max(s0, tb_lo), min(s1, tb_hi)
        if g1 - g0 >= 32 * h:
            grids.append(np.arange(g0, g1, h))
    if sum(len(g) for g in grids) < 32:
        raise ValueError("streams overlap too little in time to correlate")
    return grids


def correlation_at(
    t_a: np.ndarray,
    a: np.ndarray,
    t_b: np.ndarray,
    b: np.ndarray,
    offset_ns: float,
    *,
    max_offset_s: float = MAX_OFFSET_S,
    grid_s: float = GRID_S,
) -> float:
    """The normalised motion-energy correlation at one offset (as :func:`correlate_offset`'s
    peak value is)."""
    grids = _grids(t_a, a, t_b, b, max_offset_s, grid_s)
    ag = _standardise(np.concatenate([_interp_nan(g, t_a, a) for g in grids]))
    bb = _standardise(np.concatenate([_interp_nan(g + offset_ns, t_b, b) for g in grids]))
    norm = np.sqrt(float(np.sum(ag * ag)) * float(np.sum(bb * bb))) or 1.0
    return float(np.dot(ag, bb)) / norm


def _split_like(values: np.ndarray, parts: list[np.ndarray]) -> list[np.ndarray]:
    return np.split(values, np.cumsum([len(p) for p in parts])[:-1])


def _interp_nan(tq: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Linear interpolation that propagates NaN from either neighbour and is NaN outside
    ``[t[0], t[-1])`` (``t`` increasing; numpy's C loop, the hot spot of the clock search)."""
    t = np.asarray(t, float)
    tq = np.asarray(tq, float)
    if len(t) < 2:
        return np.full(tq.shape, np.nan)
    out = np.interp(tq, t, np.asarray(v, float), left=np.nan, right=np.nan)
    out[tq >= t[-1]] = np.nan
    return out


# ---- field regression ------------------------------------------------------------------------


def n_terms(degree: int, dim: int = 3) -> int:
    """Number of tensor Chebyshev terms of total degree <= ``degree`` in ``dim`` variables."""
    from math import comb

    return comb(degree + dim, dim)


def chebyshev_features(u: np.ndarray, degree: int) -> np.ndarray:
    """Products of Chebyshev polynomials ``T_i(u0)·T_j(u1)·T_k(u2)``, ``i+j+k <= degree``.

    ``u`` should lie in [-1, 1]; Chebyshev products keep the least-squares problem well
    conditioned up to degree ~20, where monomials would not.
    """
    t = [np.polynomial.chebyshev.chebvander(u[:, d], degree) for d in range(u.shape[1])]
    return _features(t, degree)


def _features(t: list[np.ndarray], degree: int) -> np.ndarray:
    """:func:`chebyshev_features` from each variable's Chebyshev values (columns ``T_0 …``, at
    least ``degree + 1`` of them)."""
    # written in place: a list of column blocks and their concatenation would hold the matrix
    # twice, at the clock search's peak of memory
    out = np.empty((len(t[0]), n_terms(degree, len(t))))
    c = 0
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            k = degree + 1 - i - j
            np.multiply((t[0][:, i] * t[1][:, j])[:, None], t[2][:, :k], out=out[:, c : c + k])
            c += k
    return out


def _features_t(t: list[np.ndarray], degree: int) -> np.ndarray:
    """:func:`_features` transposed, ``(terms, samples)``: each term's row is written whole (the
    clock's hot loop; the same products in the same order, so the same values)."""
    out = np.empty((n_terms(degree, len(t)), len(t[0])))
    t2 = np.ascontiguousarray(t[2][:, : degree + 1].T)
    c = 0
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            k = degree + 1 - i - j
            np.multiply((t[0][:, i] * t[1][:, j])[None, :], t2[:k], out=out[c : c + k])
            c += k
    return out


def _term_degrees(degree: int) -> np.ndarray:
    """``(i, j, k)`` of each column of :func:`chebyshev_features` (3 variables), in its order."""
    return np.array(
        [
            (i, j, k)
            for i in range(degree + 1)
            for j in range(degree + 1 - i)
            for k in range(degree + 1 - i - j)
        ],
        np.intp,
    ).reshape(-1, 3)


class ChebyshevGram:
    """The Gram matrix ``Φᵀ·Φ`` of :func:`chebyshev_features` (3 variables) from the moments
    ``M[p, q, r] = Σ T_p(u0)·T_q(u1)·T_r(u2)`` up to twice the degree, instead of from ``Φ``.

    ``T_a·T_b = (T_{a+b} + T_{|a-b|}) / 2``, so every entry of the Gram matrix is an average of
    eight moments, and only those with ``p + q + r <= 2·degree`` are needed: at degree 17 they
    cost ~15,000 products per sample where ``Φᵀ·Φ`` costs ``1140² / 2`` (40× fewer), and the
    matrix is gathered from them. The same matrix to rounding (relative differences ~1e-16).
    Built once per degree and reused by every trial of the clock search (:meth:`reset` between
    them)."""

    def __init__(self, degree: int) -> None:
        self.degree = degree
        terms = _term_degrees(degree)
        s, n = degree + 1, 2 * degree + 1
        # the (j, k) pairs of the last two variables, those of the first term (i = 0) in order;
        # every term's pair is one of them
        pairs = terms[terms[:, 0] == 0][:, 1:]
        npair = len(pairs)
        slot = np.full((s, s), -1, np.intp)
        slot[pairs[:, 0], pairs[:, 1]] = np.arange(npair)
        b, c = pairs[:, 0], pairs[:, 1]
        # moments contracted over the last two variables' products: (p, pair, pair')
        self._pair_sum = ((b[:, None] + b[None, :]) * s + c[:, None]) * s + c[None, :]
        self._pair_diff = (np.abs(b[:, None] - b[None, :]) * s + c[:, None]) * s + c[None, :]
        # each term's first degree and its pair: where its row of the matrix lies in the moments
        self._a, self._t, self._npair = terms[:, 0], slot[terms[:, 1], terms[:, 2]], npair
        k = np.arange(s)
        self._k_sum, self._k_diff = k[:, None] + k[None, :], np.abs(k[:, None] - k[None, :])
        self.moments = np.zeros((n * n, n))

    def reset(self) -> None:
        self.moments[:] = 0.0

    def add(self, t: list[np.ndarray]) -> None:
        """Add samples, given each variable's Chebyshev values ``T_0 … T_{2·degree}``."""
        n = 2 * self.degree + 1
        m = self.moments.reshape(n, n, n)
        # (values, samples) rows, contiguous: BLAS takes the products without copies
        t0, t1, t2 = (np.ascontiguousarray(v[:, :n].T) for v in t)
        for p in range(n):  # only p + q + r <= 2·degree is ever used: a third of the cube
            k = n - p
            m[p, :k, :k] += (t1[:k] * t0[p]) @ t2[:k].T

    def matrix(self) -> np.ndarray:
        """The Gram matrix of the samples added so far."""
        n, s = 2 * self.degree + 1, self.degree + 1
        m = self.moments.reshape(n, n, n)
        # halve the products one variable at a time: the last (p, q, k, k'), then the middle
        # (p, pair, pair'), then the first (term, term')
        last = m[:, :, self._k_sum]
        last += m[:, :, self._k_diff]
        last = last.reshape(n, n * s * s)
        pair = last[:, self._pair_sum]
        pair += last[:, self._pair_diff]
        flat = pair.reshape(-1)
        a, t, npair = self._a, self._t, self._npair
        gram = np.empty((len(a), len(a)))
        # gathered in row blocks: their indices are made as they are used, so neither they nor
        # the matrix's temporaries (1140² each at degree 17) are held at the search's peak
        for r in range(0, len(a), GRAM_ROWS):
            ar, cell = a[r : r + GRAM_ROWS, None], t[r : r + GRAM_ROWS, None] * npair + t
            rows = gram[r : r + GRAM_ROWS]
            np.take(flat, (ar + a) * (npair * npair) + cell, out=rows)
            rows += flat[np.abs(ar - a) * (npair * npair) + cell]
        gram *= 0.125
        return gram


def choose_degree(samples: int, max_degree: int = MAX_POLY_DEGREE, per_term: int = 2) -> int:
    """The highest degree whose term count leaves ``per_term`` samples per coefficient."""
    d = 2
    while d < max_degree and n_terms(d + 1) * per_term <= samples:
        d += 1
    return d


def orientation_features(
    quat: np.ndarray, ref: Rotation | None = None
) -> tuple[np.ndarray, Rotation]:
    """Rotation vectors about a reference orientation (the mean by default), standardised."""
    r = Rotation.from_quat(quat)
    if ref is None:
        ref = r.mean()
    u = compose(ref.inv(), r).as_rotvec()
    return u, ref


def _derivative_rows(t_ns: np.ndarray, ok: np.ndarray, max_gap_ns: float) -> np.ndarray:
    """The samples where a central difference of the field is valid: the sample and both
    neighbours usable on every sensor, within ``2 · max_gap_ns``."""
    n = len(t_ns)
    if n < 3:
        return np.zeros(0, np.int64)
    span = t_ns[2:] - t_ns[:-2]
    all_ok = np.asarray(ok.all(axis=1))
    good = all_ok[2:] & all_ok[:-2] & all_ok[1:-1] & (span > 0) & (span <= 2 * max_gap_ns)
    return np.flatnonzero(good) + 1


def _field_derivative(t_ns: np.ndarray, field_mT: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Central-difference dB/dt (mT/s) at ``rows`` (inner samples), ``(len(rows), S, 3)``: only
    where the regression uses it (the whole log's, in float64, would be the clock search's
    largest array)."""
    span_s = (t_ns[rows + 1] - t_ns[rows - 1]).astype(float) / 1e9
    diff = field_mT[rows + 1].astype(float) - field_mT[rows - 1]
    return diff / span_s[:, None, None]


def field_regression_offset(
    t_trk: np.ndarray,
    quat_trk: np.ndarray,
    t_mag: np.ndarray,
    field_mT: np.ndarray,
    ok: np.ndarray,
    offset0_ns: float,
    *,
    degree: int | None = None,
    iterations: int = 4,
    max_samples: int = MAX_REGRESSION_SAMPLES,
    blocks: int = JACKKNIFE_BLOCKS,
) -> tuple[float, float, int, list[float], int]:
    """Refine the offset by the field regression; returns (offset, jackknife std, samples, trace,
    degree).

    The polynomial's degree (default: as high as the sample count allows, up to
    :data:`MAX_POLY_DEGREE`) matters: its misfit is what limits the accuracy (a degree-7 fit of
    the cuboid magnets' field leaves ~2 mT and a ~2 ms error; degree 17 leaves ~0.1 mT, the
    sensor noise, and errors of ~0.1 ms on simulated logs).
    """
    trk_gap = 3.5 * nominal_period_ns(t_trk)
    mag_gap = 1.6 * nominal_period_ns(t_mag)
    keep = _derivative_rows(t_mag, ok, mag_gap)
    if len(keep) > max_samples:  # evenly thinned: keeps every part of the log
        keep = keep[np.linspace(0, len(keep) - 1, max_samples).astype(int)]
    deriv = _field_derivative(t_mag, field_mT, keep)
    used = 0
    ref = None
    scale = centre = None
    n_blocks = 0
    gram_of: ChebyshevGram | None = None

    def coefficient(offset: float) -> tuple[float, np.ndarray, np.ndarray]:
        """The dB/dt coefficient c (s) at ``offset``, with the numerator and denominator sums of
        each contiguous block (for the jackknife)."""
        nonlocal used, ref, scale, centre, degree, n_blocks, gram_of
        tq = t_mag[keep] - np.int64(round(offset))
        quat, qok = slerp(t_trk, quat_trk, tq, trk_gap)
        idx = keep[qok]
        used = len(idx)
        if used < 200:
            raise ValueError(f"only {used} magnetic samples overlap valid tracker poses")
        u, ref = orientation_features(quat[qok], ref)
        if scale is None:  # fixed after the first pass so the basis does not jump between passes
            centre = 0.5 * (u.max(axis=0) + u.min(axis=0))
            scale = np.maximum(0.5 * (u.max(axis=0) - u.min(axis=0)), 1e-6) * 1.05
            degree = degree or choose_degree(used)
        uc = np.clip((u - centre) / scale, -1, 1)
        y = field_mT[idx].reshape(used, -1).astype(float)
        g = deriv[qok].reshape(used, -1)
        yg = np.concatenate([y, g], axis=1)
        # normal equations (a QR of this tall matrix costs ~30x more), accumulated over row
        # blocks so the feature matrix (20k x 1140 doubles would be 180 MB) never exists whole,
        # the Gram matrix from the moments (ChebyshevGram: 40x fewer operations than Φᵀ·Φ);
        # Chebyshev products keep it well conditioned, a tiny ridge guards against empty
        # directions
        if gram_of is None or gram_of.degree != degree:
            gram_of = ChebyshevGram(degree)
        gram_of.reset()
        rhs = np.zeros((n_terms(degree), yg.shape[1]))
        for a in range(0, used, FEATURE_BLOCK):
            ub = uc[a : a + FEATURE_BLOCK]
            t = [np.polynomial.chebyshev.chebvander(ub[:, d], 2 * degree) for d in range(3)]
            gram_of.add(t)
            phi_t = _features_t(t, degree)  # (terms, block)
            rhs += phi_t @ yg[a : a + FEATURE_BLOCK]
            del phi_t  # before the next block's: one block's features alive at a time
        gram = gram_of.matrix()
        gram[np.diag_indices_from(gram)] += 1e-10 * np.trace(gram) / len(gram)
        coef = cho_solve(cho_factor(gram), rhs)
        resid = yg.copy()
        for a in range(0, used, FEATURE_BLOCK):
            ub = uc[a : a + FEATURE_BLOCK]
            t = [np.polynomial.chebyshev.chebvander(ub[:, d], degree) for d in range(3)]
            resid[a : a + FEATURE_BLOCK] -= _features_t(t, degree).T @ coef
        y_perp, g_perp = resid[:, : y.shape[1]], resid[:, y.shape[1] :]
        num = np.sum(g_perp * y_perp, axis=1)
        den = np.sum(g_perp * g_perp, axis=1)
        c = num.sum() / den.sum()
        # contiguous stretches: residuals are correlated in time, so blocks, not samples, are
        # what the jackknife leaves out; as many at every trial offset (the fit lines up their
        # sums), though the samples that overlap valid poses can change by a few
        n_blocks = n_blocks or min(blocks, max(2, used // 50))
        parts = np.array_split(np.arange(used), n_blocks)
        nb = np.array([num[p].sum() for p in parts])
        db = np.array([den[p].sum() for p in parts])
        return float(c), nb, db

    # Root of c(offset) = 0 by the secant method. c = offset - true offset: slope +1 in theory,
    # but the polynomial absorbs part of dB/dt and noise in dB/dt dilutes it (slope ~ 0.5 at
    # degree 17 on a long log, under 0.1 on a few seconds of motion that seldom revisits an
    # orientation in another direction), so a plain fixed-point step converges only linearly.
    evals: list[tuple[float, np.ndarray, np.ndarray]] = []  # trial offset, block sums

    def evaluate(x: float) -> float:
        c, nb, db = coefficient(x)
        evals.append((x, nb, db))
        return c

    x0 = float(offset0_ns)
    c0 = evaluate(x0)
    slope = TYPICAL_SLOPE
    x1 = x0 - c0 / slope * 1e9
    for _ in range(max(iterations, 1)):
        c1 = evaluate(x1)
        if x1 != x0 and c1 != c0:
            slope = (c1 - c0) / ((x1 - x0) / 1e9)
        slope = min(max(slope, MIN_SLOPE), 2.0)  # c must grow with the offset; guard noise
        x2 = x1 - c1 / slope * 1e9
        step = abs(x2 - x1)
        x0, c0, x1 = x1, c1, x2
        # c is linear in the offset to well within the noise over a few ms: a small secant
        # step needs no further evaluation
        if step < SECANT_ACCEPT_NS:
            break
    offset, std = _jackknifed_root(evals, x1)
    # The slope sets the uncertainty (std = std(c) / slope), and a slope read off two trial
    # offsets closer together than the noise is itself noise: widen the baseline and refit.
    near = [e[0] for e in evals if abs(e[0] - offset) <= LINE_HALF_WIDTH_NS]
    width = min(max(SLOPE_BASELINE_NS, 6 * std if np.isfinite(std) else 0.0), LINE_HALF_WIDTH_NS)
    if not near:  # the secant's last trials all lie far off: two fresh ones around the root
        evaluate(offset - width / 2)
        evaluate(offset + width / 2)
        offset, std = _jackknifed_root(evals, offset)
    elif max(near) - min(near) < width:  # one more on the side the trials leave open
        side = 1.0 if offset - min(near) >= max(near) - offset else -1.0
        evaluate(offset + side * width)
        offset, std = _jackknifed_root(evals, offset)
    trace = [e[0] for e in evals] + [offset]  # every trial offset, then the result
    return offset, std, used, trace, int(degree or 0)


MIN_SLOPE = 0.01
"""The smallest dc/d(offset) believed: below it the motion does not determine the offset."""
SLOPE_BASELINE_NS = 1e6
"""The narrowest spread of trial offsets the slope is read over (wider where the offset is
uncertain: six of its standard deviations)."""
LINE_HALF_WIDTH_NS = 15e6
"""Trial offsets this close to the root enter the line fit (c is linear over tens of ms)."""


def _jackknifed_root(
    evals: list[tuple[float, np.ndarray, np.ndarray]], guess: float
) -> tuple[float, float]:
    """The root of the straight line through the coefficients at the trial offsets near ``guess``,
    and its block-jackknife std: each block left out in turn refits the line, so the noise of the
    slope enters the uncertainty along with that of c."""
    near = [e for e in evals if abs(e[0] - guess) <= LINE_HALF_WIDTH_NS] or evals[-1:]
    x = np.array([e[0] for e in near]) / 1e9
    nb = np.stack([e[1] for e in near])  # (trials, blocks): the numerator's and the
    db = np.stack([e[2] for e in near])  # denominator's sums of each block
    if len(near) < 2 or np.ptp(x) == 0:
        c = nb.sum(axis=1)[0] / db.sum(axis=1)[0]
        return float(x[0] * 1e9 - c / TYPICAL_SLOPE * 1e9), float("nan")

    def root(c: np.ndarray) -> np.ndarray:
        # least-squares line per column of c (trials, fits), then where it crosses zero
        xm = x.mean()
        b = ((x - xm)[:, None] * (c - c.mean(axis=0))).sum(axis=0) / np.sum((x - xm) ** 2)
        b = np.maximum(b, MIN_SLOPE)
        return xm - c.mean(axis=0) / b

    full = root((nb.sum(axis=1) / db.sum(axis=1))[:, None])[0]
    k = nb.shape[1]
    loo = root((nb.sum(axis=1, keepdims=True) - nb) / (db.sum(axis=1, keepdims=True) - db))
    std = np.sqrt((k - 1) / k * np.sum((loo - loo.mean()) ** 2))
    return float(full * 1e9), float(std * 1e9)


PLAUSIBLE_CORRELATION = 0.95
"""A refined offset far from the correlation peak is kept only where the motion-energy correlation
is still this share of its peak value (a broad peak of a long, smooth log)."""


def _plausible(
    off: float,
    coarse: float,
    ta: np.ndarray,
    a: np.ndarray,
    tb: np.ndarray,
    b: np.ndarray,
    max_offset_s: float,
) -> bool:
    """Is the field regression's offset consistent with the model-free correlation? Near its peak
    (four grid steps) always; farther only where the correlation is nearly as high as at the peak
    (a regression that ran away lands where the motion does not line up)."""
    if abs(off - coarse) <= 4 * GRID_S * 1e9:
        return True
    if abs(off - coarse) > max_offset_s * 1e9:
        return False
    at_peak = correlation_at(ta, a, tb, b, coarse, max_offset_s=max_offset_s)
    there = correlation_at(ta, a, tb, b, off, max_offset_s=max_offset_s)
    return there >= PLAUSIBLE_CORRELATION * at_peak


def estimate_clock_offset(
    t_trk: np.ndarray,
    quat_trk: np.ndarray,
    t_mag: np.ndarray,
    field_mT: np.ndarray,
    ok: np.ndarray,
    *,
    max_offset_s: float = MAX_OFFSET_S,
    refine: bool = True,
) -> ClockEstimate:
    """Estimate the tracker → magnetic offset; ``t_trk``/``quat_trk`` are valid polls only."""
    t_trk = np.asarray(t_trk, np.int64)
    t_mag = np.asarray(t_mag, np.int64)
    trk_gap = 3.5 * nominal_period_ns(t_trk)
    mag_gap = 3.5 * nominal_period_ns(t_mag)
    ta, a = tracker_motion_energy(t_trk, quat_trk, trk_gap)
    tb, b = magnetic_motion_energy(t_mag, field_mT, ok, mag_gap)
    # the regression starts from the grid's peak; the continuous-time search runs only where the
    # correlation is the answer (no regression, or one that failed)
    coarse, peak = correlate_offset(ta, a, tb, b, max_offset_s=max_offset_s, continuous=not refine)
    est = ClockEstimate(
        offset_ns=coarse,
        uncertainty_ns=GRID_S * 1e9 / 2,
        method="motion-energy cross-correlation",
        coarse_offset_ns=coarse,
        coarse_peak=peak,
        samples=int(np.isfinite(b).sum()),
    )
    if not refine:
        return est

    def coarse_kept(note: str) -> ClockEstimate:
        est.offset_ns, est.coarse_peak = correlate_offset(ta, a, tb, b, max_offset_s=max_offset_s)
        est.coarse_offset_ns, est.note = est.offset_ns, note
        return est

    try:
        off, std, used, trace, degree = field_regression_offset(
            t_trk, quat_trk, t_mag, field_mT, ok, coarse
        )
    except (ValueError, np.linalg.LinAlgError, LinAlgError) as exc:
        return coarse_kept(f"field regression skipped ({exc}); coarse estimate kept")
    if not np.isfinite(off) or not _plausible(off, coarse, ta, a, tb, b, max_offset_s):
        return coarse_kept(
            f"field regression diverged ({(off - coarse) / 1e6:+.2f} ms from the correlation "
            "peak); coarse kept"
        )
    est.offset_ns, est.uncertainty_ns, est.samples, est.iterations = off, std, used, trace
    est.method = (
        "motion-energy cross-correlation (grid peak, parabolic) refined by field "
        f"regression (B = Chebyshev polynomial of degree {degree} in the orientation + c·dB/dt, "
        "block jackknife)"
    )
    return est
