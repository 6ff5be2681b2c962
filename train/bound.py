"""The Cramér–Rao bound of the joint's orientation from one reading.

A reading is ``y = f(R) + e`` with ``f`` the rig's field model (:mod:`joint_calib.field`) and
``e`` independent zero-mean noise per sensor axis of std ``σ``. For a body-frame turn
``R → R·exp([δ]×)`` (geodesic angle ``|δ|``) the Fisher information is ``F = Jᵀ Σ⁻¹ J`` with
``J = ∂f/∂δ`` (12 × 3 for four sensors), and any unbiased estimator's error covariance is at least
``F⁻¹`` (Kay, *Fundamentals of Statistical Signal Processing: Estimation Theory*, 1993, ch. 3). So
``sqrt(trace F⁻¹)`` bounds the geodesic RMS error of one reading; the largest eigenvalue of
``F⁻¹`` names the worst-observed direction. Over a set of poses the bound's RMS is compared with an
estimator's geodesic RMSE on the same poses.

Noise per axis combines the sensor's white noise with quantisation: ``σ² = σ_noise² + step²/12``
(a uniform rounding error of one step, independent of the noise; Widrow & Kollár, *Quantization
Noise*, 2008). The figures come from the dataset (what ``calibrate`` learned) or the rig
(``sim.magnetic.noise_mT``, ``magnetic.lsb_mT``).

An estimator that uses several readings (the LSTM's window, the DVBF's filter) is not bound by the
one-reading figure; one that beats it uses history, and evaluation says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from joint_calib.field import Geometry, field_jacobian
from joint_calib.rig import Rig
from joint_calib.rotations import euler_to_matrix

if TYPE_CHECKING:
    from joint_calib.calibrate.dataset import Dataset

MIN_SENSORS = 2
"""Readings with fewer usable sensors are not scored by the bound: one 3-axis sensor gives three
equations for three unknowns, so its information is singular or nearly so in most poses."""

BAD_FACTOR = 2.0
"""Default for ``--bad-factor``: a pose is *badly observable* when its bound exceeds this multiple
of the median over the limits."""

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class ReadingNoise:
    """Noise per sensor axis ``(S, 3)`` in mT, and where it came from."""

    noise_mT: np.ndarray  # white noise std
    step_mT: np.ndarray  # quantisation step
    source: str

    @property
    def sigma_mT(self) -> np.ndarray:
        """Total std per axis: ``sqrt(noise² + step²/12)``."""
        return np.sqrt(self.noise_mT**2 + self.step_mT**2 / 12.0)

    def scaled(self, factor: float) -> ReadingNoise:
        return ReadingNoise(self.noise_mT * factor, self.step_mT * factor, self.source)

    def describe(self) -> str:
        s, n, q = self.sigma_mT, self.noise_mT, self.step_mT
        if np.ptp(s) < 1e-9 and np.ptp(n) < 1e-9 and np.ptp(q) < 1e-9:
            return (
                f"{s.flat[0]:.3g} mT per axis (noise {n.flat[0]:.3g} mT ⊕ quantisation "
                f"{q.flat[0]:.3g}/√12 mT; {self.source})"
            )
        return (
            f"{np.median(s):.3g} mT per axis median, {s.min():.3g}–{s.max():.3g} mT "
            f"(noise ⊕ quantisation step/√12 per sensor axis; {self.source})"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "sigma_mT": self.sigma_mT.tolist(),
            "noise_mT": self.noise_mT.tolist(),
            "step_mT": self.step_mT.tolist(),
            "source": self.source,
        }

    @classmethod
    def constant(
        cls, sensor_count: int, noise_mT: float, step_mT: float, source: str
    ) -> ReadingNoise:
        shape = (sensor_count, 3)
        return cls(np.full(shape, float(noise_mT)), np.full(shape, float(step_mT)), source)

    @classmethod
    def from_rig(cls, rig: Rig, sensor_count: int | None = None) -> ReadingNoise:
        """The rig's simulated noise and its quantisation step (no [sim] table: step only)."""
        s = sensor_count or (len(rig.sim.sensors) if rig.sim else rig.magnetic.sensor_count)
        noise = rig.sim.magnetic.noise_mT if rig.sim is not None else 0.0
        source = (
            "from the rig" if rig.sim is not None else "quantisation only: the rig has no noise"
        )
        return cls.constant(s, noise, rig.magnetic.lsb_mT, source)


def noise_for_dataset(ds: Dataset) -> ReadingNoise:
    """The noise model for a dataset's readings: what ``calibrate`` learned from its logs (each
    sensor axis' quantisation step and noise floor), else the rig's noise and ``lsb_mT``.

    A learned noise floor is the readings' whole spread in still stretches, quantisation
    included, and is zero where the noise is below one step (the readings do not change); the
    error against the truth is then the rounding error, so each axis' std is
    ``max(floor, step/√12)``."""
    figures = ds.sensor_figures()
    if ds.info.rig is None:  # no rig to ask: the dataset's own figures (learned, or defaults)
        step0 = np.nan_to_num(figures.step_mT, nan=0.0)
        floor = np.nan_to_num(figures.noise_mT, nan=0.0)
        white = np.sqrt(np.maximum(floor**2 - step0**2 / 12.0, 0.0))  # the floor holds the step
        rig_noise = ReadingNoise(white, step0, figures.source)
    else:
        rig_noise = ReadingNoise.from_rig(ds.rig, ds.sensor_count)
    learned = any(src.cleaning is not None for src in ds.info.source_logs)
    if not learned:
        return rig_noise
    step = np.where(np.isfinite(figures.step_mT), figures.step_mT, rig_noise.step_mT)
    floor = np.where(np.isfinite(figures.noise_mT), figures.noise_mT, rig_noise.sigma_mT)
    total = np.maximum(floor, step / math.sqrt(12.0))
    return ReadingNoise(
        np.sqrt(np.maximum(total**2 - step**2 / 12.0, 0.0)), step, "learned by calibrate"
    )


def fisher_information(
    jacobian: np.ndarray, sigma_mT: np.ndarray, ok: np.ndarray | None = None
) -> np.ndarray:
    """``(N, S, 3, 3)`` Jacobians (mT/rad), ``(S, 3)`` std, ``(N, S)`` usable → ``(N, 3, 3)``."""
    w = np.broadcast_to(1.0 / np.asarray(sigma_mT) ** 2, jacobian.shape[:-1])
    if ok is not None:
        w = w * np.asarray(ok, dtype=float)[..., None]
    return np.einsum("nsak,nsa,nsal->nkl", jacobian, w, jacobian)


@dataclass
class Bound:
    """Per pose: the bound on the geodesic RMS error and its worst direction."""

    rms_rad: np.ndarray  # (N,) sqrt(trace F^-1); inf where not observable
    worst_std_rad: np.ndarray  # (N,) sqrt(largest eigenvalue of F^-1)
    worst_axis: np.ndarray  # (N, 3) its unit direction (body frame of the ball)

    def __len__(self) -> int:
        return len(self.rms_rad)


def bound_from_fisher(fisher: np.ndarray) -> Bound:
    """Invert ``(N, 3, 3)`` Fisher matrices through their eigen-decomposition."""
    vals, vecs = np.linalg.eigh(fisher)  # ascending
    scale = np.maximum(vals[:, -1:], 1e-300)
    singular = vals[:, 0] <= 1e-12 * scale[:, 0]
    with np.errstate(divide="ignore"):
        inv = np.where(vals > 0, 1.0 / np.maximum(vals, 1e-300), np.inf)
    rms = np.sqrt(inv.sum(axis=1))
    worst = np.sqrt(inv[:, 0])
    rms[singular] = np.inf
    worst[singular] = np.inf
    return Bound(rms, worst, vecs[:, :, 0])


def bound_at(
    geom: Geometry, rotation: np.ndarray, noise: ReadingNoise, ok: np.ndarray | None = None
) -> Bound:
    """The one-reading bound at joint rotations ``(N, 3, 3)``; ``ok`` ``(N, S)`` leaves flagged
    sensors out (fewer than :data:`MIN_SENSORS` usable → ``inf``)."""
    _, jac = field_jacobian(geom, rotation)
    b = bound_from_fisher(fisher_information(jac, noise.sigma_mT, ok))
    if ok is not None:
        few = np.asarray(ok).sum(axis=1) < MIN_SENSORS
        b.rms_rad[few] = np.inf
        b.worst_std_rad[few] = np.inf
    return b


def summary(rms_rad: np.ndarray) -> dict[str, Any]:
    """RMS (the figure to compare with an RMSE), median, p95 and max in degrees, finite poses."""
    finite = np.isfinite(rms_rad)
    r = np.degrees(rms_rad[finite])
    if len(r) == 0:
        return {"poses": 0, "unobservable": int((~finite).sum())}
    return {
        "poses": int(len(r)),
        "unobservable": int((~finite).sum()),
        "rms_deg": float(np.sqrt(np.mean(r**2))),
        "median_deg": float(np.median(r)),
        "p95_deg": float(np.percentile(r, 95)),
        "max_deg": float(r.max()),
    }


# ---- the map over the limits ------------------------------------------------------------------


def limits_grid(rig: Rig, step_rad: float) -> np.ndarray:
    """Joint angles ``(K, 3)`` on a regular grid (cell centres) inside the rig's limits."""
    box = rig.limits.bounds()
    axes = []
    for lo, hi in box:
        n = max(1, int(math.ceil((hi - lo) / step_rad)))
        axes.append(lo + (np.arange(n) + 0.5) * (hi - lo) / n)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid[rig.limits.contains(grid)]


@dataclass
class BoundMap:
    """The bound over a grid of poses inside the limits."""

    q: np.ndarray  # (K, 3) rad
    bound: Bound
    noise: ReadingNoise
    step_rad: float

    def report(self, *, bad_factor: float = BAD_FACTOR, cells: int = 3) -> dict[str, Any]:
        """Median / p95 / worst over the limits, the weakest direction, badly observable areas
        (bound above ``bad_factor`` × median) and the worst regions (a ``cells``³ partition of
        the limits' bounding box in joint-angle space, empty cells left out)."""
        rms = self.bound.rms_rad
        out: dict[str, Any] = {"grid_step_deg": math.degrees(self.step_rad), **summary(rms)}
        finite = np.isfinite(rms)
        if not finite.any():
            return out
        worst = int(np.argmax(np.where(finite, rms, -1.0)))
        out["worst_pose_rad"] = self.q[worst].tolist()
        axis = np.abs(self.bound.worst_axis[finite])
        counts = np.bincount(np.argmax(axis, axis=1), minlength=3)
        out["weakest_axis_share"] = {
            a: float(c / counts.sum()) for a, c in zip(AXES, counts, strict=True)
        }
        median = float(np.median(rms[finite]))
        bad = ~finite | (rms > bad_factor * median)
        out["bad_factor"] = bad_factor
        out["bad_threshold_deg"] = math.degrees(bad_factor * median)
        out["bad_fraction"] = float(bad.mean())
        out["regions"] = self._regions(bad, cells)
        return out

    def _regions(self, bad: np.ndarray, cells: int) -> list[dict[str, Any]]:
        lo, hi = self.q.min(axis=0), self.q.max(axis=0)
        span = np.where(hi > lo, hi - lo, 1.0)
        idx = np.minimum(((self.q - lo) / span * cells).astype(int), cells - 1)
        key = (idx[:, 0] * cells + idx[:, 1]) * cells + idx[:, 2]
        rms = np.degrees(self.bound.rms_rad)
        regions = []
        for k in np.unique(key):
            sel = key == k
            r = rms[sel]
            fin = r[np.isfinite(r)]
            regions.append(
                {
                    "q_min_rad": self.q[sel].min(axis=0).tolist(),
                    "q_max_rad": self.q[sel].max(axis=0).tolist(),
                    "poses": int(sel.sum()),
                    "median_deg": float(np.median(fin)) if len(fin) else math.inf,
                    "p95_deg": float(np.percentile(fin, 95)) if len(fin) else math.inf,
                    "bad_fraction": float(bad[sel].mean()),
                }
            )
        return sorted(regions, key=lambda r: -r["p95_deg"])

    def frame(self):  # -> pandas.DataFrame
        """One row per pose: q0..q2 (rad), bound and worst-direction std (deg), that direction."""
        import pandas as pd

        ax = self.bound.worst_axis
        return pd.DataFrame(
            {
                "q0": self.q[:, 0],
                "q1": self.q[:, 1],
                "q2": self.q[:, 2],
                "bound_deg": np.degrees(self.bound.rms_rad),
                "worst_std_deg": np.degrees(self.bound.worst_std_rad),
                "worst_axis_x": ax[:, 0],
                "worst_axis_y": ax[:, 1],
                "worst_axis_z": ax[:, 2],
            }
        )


def bound_map(rig: Rig, geom: Geometry, noise: ReadingNoise, step_rad: float) -> BoundMap:
    q = limits_grid(rig, step_rad)
    return BoundMap(q, bound_at(geom, euler_to_matrix(q, rig.joint.euler), noise), noise, step_rad)


def rig_geometry(rig: Rig, sensor_count: int | None = None) -> tuple[Geometry, str]:
    """The rig's magnet/sensor layout, or the default rig's when the rig has none (a real rig
    imported without a simulator twin), with a note saying which."""
    from joint_calib.rig import load_rig

    if rig.sim is not None:
        geom, note = Geometry.from_rig(rig), "the rig's [[sim.magnets]] and [[sim.sensors]]"
    else:
        geom = Geometry.from_rig(load_rig())
        note = (
            "the default rig's layout (this rig has no [[sim.magnets]]; `train --rig` or "
            "`bound --rig` chooses one)"
        )
    if sensor_count is not None and geom.sensor_count != sensor_count:
        from joint_calib.errors import RigError

        raise RigError(
            f"the layout ({note}) has {geom.sensor_count} sensors but the data has "
            f"{sensor_count}; give `train --rig` or `bound --rig` a rig with a [[sim.sensors]] "
            "table per sensor"
        )
    return geom, note
