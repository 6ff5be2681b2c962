"""``--model physics``: the physics estimator (:mod:`joint_calib.train.physics`) as a model family.

Training fits the geometry to the train split's readings at their ground-truth orientations (a few
seconds of data are enough; ``fit_seconds`` limits it to the split's first seconds, ``fit_readings``
spreads at most that many readings over what is used) and scores the result on val. The model
directory holds the fitted geometry, the noise per axis and the start table's box; nothing else is
learned. Inference inverts the field per reading, so every row is an independent estimate with a
covariance (``std``: its geodesic RMS spread, ``sqrt(trace Σ)``).
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numpy as np

from joint_calib.errors import DatasetError

from .data import Normalisation, Rows
from .family import Bound, FitContext, Fitted, ModelFamily, Prediction
from .fit_records import FitRecord, GeometryFit
from .physics import RESTART_CHI2, Geometry, PhysicsEstimator, Solution, fit_geometry

_GEOMETRY_KEYS = tuple(Geometry.__dataclass_fields__)


class PhysicsModel:
    """A fitted geometry and noise model; inverted per reading by :class:`PhysicsEstimator`."""

    kind = "physics"
    window = 1

    def __init__(self, geometry: Geometry, sigma_mT: np.ndarray, euler: str, box: np.ndarray):
        self.estimator = PhysicsEstimator(
            geometry, np.asarray(sigma_mT, dtype=float), euler, np.asarray(box, dtype=float)
        )

    @property
    def geometry(self) -> Geometry:
        return self.estimator.geometry

    def solve_rows(self, field_mT: np.ndarray, ok: np.ndarray, run_ids: np.ndarray) -> Solution:
        """Every row from the start table; rows whose fit is poor are tried again from the
        previous row's estimate in the same run (what the streaming engine's warm start does)."""
        est = self.estimator
        f = np.asarray(field_mT, dtype=float)
        sol = est.solve_robust(f, ok)
        dof = np.maximum(sol.dof, 1)
        poor = np.flatnonzero(sol.chi2 > RESTART_CHI2 * dof)
        poor = poor[(poor > 0) & (run_ids[np.maximum(poor - 1, 0)] == run_ids[poor])]
        if len(poor):
            warm = est.solve_robust(f[poor], ok[poor], sol.rotation[poor - 1])
            better = warm.chi2 < sol.chi2[poor]
            rows = poor[better]
            sol.rotation[rows] = warm.rotation[better]
            sol.cov[rows] = warm.cov[better]
            sol.chi2[rows] = warm.chi2[better]
        return sol


class PhysicsEngine:
    """Streaming: each reading warm-started from the previous estimate (two or three iterations);
    a first reading or a poor fit starts from the table; a reading without a usable sensor holds
    the previous estimate (std ∞). Agrees with the batch path: both keep the better of the two
    starts wherever the first is poor."""

    def __init__(self, model: PhysicsModel):
        self.model = model
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        est = self.model.estimator
        ok = np.asarray(usable, dtype=bool)[None]
        if not ok.any():
            return (np.eye(3) if self._prev is None else self._prev.copy()), math.inf
        f = np.asarray(field_mT, dtype=float)[None]
        sol = None if self._prev is None else est.solve_robust(f, ok, self._prev[None])
        if sol is None or sol.chi2[0] > RESTART_CHI2 * max(int(sol.dof[0]), 1):
            cold = est.solve_robust(f, ok)  # first reading, or the warm fit is poor: from the table
            if sol is None or cold.chi2[0] < sol.chi2[0]:
                sol = cold
        self._prev = sol.rotation[0]
        return sol.rotation[0].copy(), float(sol.std_rad[0])


class PhysicsFamily(ModelFamily):
    name = "physics"
    summary = (
        "no neural network: the rig's geometry fitted to the train split, the field inverted per "
        "reading (extrapolates; needs the rig's magnet/sensor layout)"
    )
    default_arch: ClassVar[dict[str, Any]] = {"fit_seconds": 0.0, "fit_readings": 4000}
    arch_bounds: ClassVar[dict[str, Bound]] = {
        "fit_seconds": Bound(float, 0.0, 1e7),
        "fit_readings": Bound(int, 10, 200_000),
    }
    has_uncertainty = True
    arch_options = ("fit_seconds",)

    def build(self, sensor_count: int, norm: Normalisation | None, arch: dict[str, Any]) -> Any:
        from joint_calib.rig import load_rig

        from .bound import ReadingNoise, rig_geometry

        rig = load_rig()
        geom, _ = rig_geometry(rig, sensor_count)
        return PhysicsModel(
            geom, ReadingNoise.from_rig(rig, sensor_count).sigma_mT, rig.joint.euler,
            rig.limits.bounds(),
        )  # fmt: skip

    # ---- fit ---------------------------------------------------------------------------------

    @staticmethod
    def fit_rows(rows: Rows, arch: dict[str, Any]) -> np.ndarray:
        """Train rows the geometry is fitted on: valid ground truth and a usable sensor, the
        split's first ``fit_seconds`` (0: all), thinned evenly to ``fit_readings``."""
        usable = rows.ok & np.isfinite(rows.field_mT).all(axis=-1)
        idx = np.flatnonzero((rows.split == "train") & rows.gt_valid & usable.any(axis=1))
        idx = idx[np.argsort(rows.time_ns[idx], kind="stable")]
        if arch["fit_seconds"] > 0 and len(idx):
            t = (rows.time_ns[idx] - rows.time_ns[idx[0]]) / 1e9
            idx = idx[t <= arch["fit_seconds"]]
        if len(idx) > arch["fit_readings"]:
            idx = idx[np.linspace(0, len(idx) - 1, arch["fit_readings"]).round().astype(int)]
        return np.sort(idx)

    def fit(self, ctx: FitContext) -> Fitted:
        from joint_calib.calibrate.dataset import load_dataset

        from .bound import noise_for_dataset, rig_geometry

        ds = ctx.dataset if ctx.dataset is not None else load_dataset(ctx.dataset_path)
        if ds.info.rig is None:
            raise DatasetError(
                "meta/info.json has no 'rig': --model physics needs the rig's magnet and sensor "
                "layout; re-create the dataset with joint-calib align",
                path=ctx.dataset_path,
            )
        rig = ds.rig
        nominal, note = rig_geometry(rig, ctx.sensor_count)
        noise = noise_for_dataset(ds)
        idx = self.fit_rows(ctx.rows, ctx.arch)
        if len(idx) < 10:
            raise DatasetError(
                f"the train split holds {len(idx)} readings with valid ground truth and a usable "
                "sensor; the physics model needs at least 10 (record a longer session)",
                path=ctx.dataset_path,
            )
        r = ctx.rows
        ctx.progress.note(f"fitting the geometry to {len(idx)} train readings ({note})")
        fit = fit_geometry(
            nominal,
            r.rotation[idx].astype(np.float64),
            r.field_mT[idx].astype(np.float64),
            r.ok[idx],
            noise.sigma_mT,
        )
        # residuals above the noise are misfit the per-reading fit must not over-trust
        sigma = np.maximum(noise.sigma_mT, np.nan_to_num(fit.residual_std_mT, nan=0.0))
        model = PhysicsModel(fit.geometry, sigma, rig.joint.euler, rig.limits.bounds())
        rmse, median = ctx.score_val(model)
        seconds = time.monotonic() - ctx.t0
        span = (r.time_ns[idx[-1]] - r.time_ns[idx[0]]) / 1e9
        row = {
            "epoch": 1,
            "steps": fit.evaluations,
            "train_loss": fit.cost,
            "val_rmse_deg": rmse,
            "val_median_deg": median,
            "best_val_rmse_deg": rmse,
            "elapsed_s": seconds,
            "improved": True,
        }
        ctx.progress.update(1, row)
        summary = fit.summary() | {"layout": note, "span_s": span, "noise": noise.describe()}
        return Fitted(
            model=model,
            stop_reason="converged" if "satisf" in fit.message else "max-evaluations",
            best_epoch=1,
            best_val_rmse_deg=rmse,
            curve=[row],
            steps=fit.evaluations,
            config=FitRecord(geometry_fit=GeometryFit.model_validate(summary)),
        )

    # ---- inference ---------------------------------------------------------------------------

    def predict(
        self,
        model: Any,
        rows: Rows,
        run_ids: np.ndarray,
        rows_wanted: np.ndarray | None = None,
        *,
        with_std: bool = True,
    ) -> Prediction:
        n = len(rows)
        rot = np.tile(np.eye(3), (n, 1, 1))
        std = np.full(n, math.inf)
        want = np.arange(n) if rows_wanted is None else np.asarray(rows_wanted, dtype=np.int64)
        if len(want) == 0:
            return Prediction(rot, std)
        usable = rows.ok & np.isfinite(rows.field_mT).all(axis=-1)
        has = usable.any(axis=1)
        # a row without a usable sensor holds the last estimate of its run (as streaming does)
        i = np.arange(n)
        start = np.maximum.accumulate(np.where(np.r_[True, run_ids[1:] != run_ids[:-1]], i, 0))
        last = np.maximum.accumulate(np.where(has, i, -1))
        source = np.where(last >= start, last, -1)[want]
        solve = np.unique(source[source >= 0])
        if len(solve):
            sol = model.solve_rows(rows.field_mT[solve], usable[solve], run_ids[solve])
            at = np.searchsorted(solve, source[source >= 0])
            got = want[source >= 0]
            rot[got] = sol.rotation[at]
            std[got] = np.where(has[got], sol.std_rad[at], math.inf)
        return Prediction(rot, std)

    def engine(self, model: Any) -> PhysicsEngine:
        return PhysicsEngine(model)

    # ---- the model directory -----------------------------------------------------------------

    def state(self, model: Any) -> dict[str, np.ndarray]:
        est = model.estimator
        out = {f"geometry.{k}": np.asarray(getattr(est.geometry, k)) for k in _GEOMETRY_KEYS}
        out["sigma_mT"] = np.asarray(est.sigma_mT)
        out["limits_box"] = np.asarray(est.box)
        out["euler_ascii"] = np.frombuffer(est.euler.encode("ascii"), dtype=np.uint8).copy()
        return out

    def from_state(
        self,
        sensor_count: int,
        norm: Normalisation | None,
        arch: dict[str, Any],
        state: dict[str, np.ndarray],
    ) -> Any:
        from joint_calib.rotations import check_euler_sequence

        expected = {f"geometry.{k}" for k in _GEOMETRY_KEYS} | {
            "sigma_mT",
            "limits_box",
            "euler_ascii",
        }
        for k in sorted(expected):
            if k not in state:
                raise ValueError(f"missing tensor {k}")
        extra = sorted(set(state) - expected)
        if extra:
            raise ValueError(f"unexpected tensor {extra[0]}")
        geom = Geometry(**{k: np.asarray(state[f"geometry.{k}"]) for k in _GEOMETRY_KEYS})
        m, s = geom.magnet_count, geom.sensor_count
        shapes = {
            "magnet_position_m": (m, 3),
            "magnet_rotation": (m, 3, 3),
            "magnet_dimension_m": (m, 3),
            "magnet_polarization_T": (m, 3),
            "sensor_position_m": (s, 3),
            "sensor_rotation": (s, 3, 3),
            "sensor_gain": (s, 3),
            "sensor_offset_mT": (s, 3),
        }
        for k, shape in shapes.items():
            if getattr(geom, k).shape != shape:
                raise ValueError(f"tensor geometry.{k} has shape {getattr(geom, k).shape}")
        if s != sensor_count:
            raise ValueError(f"the geometry has {s} sensors, the config {sensor_count}")
        if state["sigma_mT"].shape != (s, 3) or state["limits_box"].shape != (3, 2):
            raise ValueError("tensor sigma_mT or limits_box has the wrong shape")
        euler = check_euler_sequence(bytes(np.asarray(state["euler_ascii"])).decode("ascii"))
        return PhysicsModel(geom, state["sigma_mT"], euler, state["limits_box"])

    def describe(self, arch: dict[str, Any]) -> str:
        span = f"first {arch['fit_seconds']:g} s" if arch["fit_seconds"] else "the whole split"
        return f"geometry fitted on ≤ {arch['fit_readings']} readings of {span}"


PHYSICS = PhysicsFamily()
