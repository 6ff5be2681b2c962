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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from joint_calib.calibrate.dataset_info import dataset_frame
from joint_calib.errors import DatasetError

from .data import Normalisation, Rows
from .family import Bound, FitContext, Fitted, ModelFamily, Prediction
from .fit_records import FitRecord, GeometryFit
from .physics import (
    LM_ITERATIONS,
    LOOSE_SIGMA,
    MIN_SENSORS_LEFT,
    OUTLIER_CHI2,
    RESTART_CHI2,
    TRACK_STEPS,
    TRACK_TOL_QUADRATIC_RAD,
    TRACK_TOL_RAD,
    Geometry,
    Layout,
    PhysicsEstimator,
    ReadingFit,
    Solution,
    data_step,
    fit_geometry,
)
from .physics import GeometryFit as FitGeometry

if TYPE_CHECKING:
    from joint_calib.calibrate.dataset import Dataset

    from .bound import ReadingNoise

_GEOMETRY_KEYS = tuple(Geometry.__dataclass_fields__)

INIT_READINGS = 600
"""Train readings the data-driven starts are fitted on (the best is then refitted on all)."""
INIT_KEEP = 2
"""Random starts fitted per magnet count (the lowest residual after the linear sensor solve)."""
INIT_EVALUATIONS = 25
"""Least-squares evaluations per start."""
INIT_SCORED = 4
"""Fitted starts (lowest train cost first) scored on val."""
INIT_REFITS = 2
"""Of those, the best on val refitted on every fit reading; val chooses among all."""
MISFIT_RATIO = 3.0
"""A nominal layout whose fit leaves a median residual above this many times the noise per axis
does not explain the readings; the data-driven starts are then tried too (the better on val is
kept, and the report says which)."""
BARELY_MOVES_DEG = 15.0
"""Train poses spread less than this (RMS about their mean) are a joint that barely moves, in the
line that refuses a physics model kNN beats."""
WORST_POSES = 5
"""Poses the fit report names as the worst fitted."""
ONE_SENSOR_STARTS = 32
"""Train poses whose field is nearest a row with one usable sensor, among which the one nearest
the last well-posed estimate is kept."""
TABLE_POSES = 20_000
"""At most this many train poses (spread evenly over the split) make the inversion's start table
where the limits' box is not the joint's (no layout given, or a tracker's frame)."""


@dataclass
class StartLayout:
    """Where the geometry fit starts: a nominal layout and what it is, or None (from the data);
    the limits' box for the inversion's start table (None: from the data)."""

    geometry: Geometry | None
    note: str
    box: np.ndarray | None


def nominal_layout(ds: Dataset, rig_option: str | None, sensor_count: int) -> StartLayout:
    """``train --rig FILE``'s layout, else the dataset's rig's, else none (a data-driven start).
    A rig without ``[[sim.magnets]]`` and ``[[sim.sensors]]`` has no layout to start from."""
    from joint_calib.errors import RigError
    from joint_calib.rig import load_rig

    if rig_option is not None:
        rig = load_rig(rig_option)
        if rig.sim is None:
            raise RigError(
                "--rig: this rig has no [sim] table with [[sim.magnets]] and [[sim.sensors]]; "
                "give a rig that has the joint's layout, or leave --rig out to fit one from the "
                "data",
                path=rig_option,
            )
        where = f"--rig {rig_option}"
    elif ds.info.rig is not None and ds.rig.sim is not None:
        rig, where = ds.rig, "the dataset's rig"
    else:
        box = ds.rig.limits.bounds() if ds.info.rig is not None else None
        return StartLayout(None, "no layout given", box)
    geom = Geometry.from_rig(rig)
    if geom.sensor_count != sensor_count:
        raise RigError(
            f"the layout of {where} has {geom.sensor_count} sensors but the data has "
            f"{sensor_count}; give --rig a rig with a [[sim.sensors]] table per sensor",
            path=rig_option if rig_option is not None else ds.path,
        )
    return StartLayout(
        geom, f"from the nominal layout of {where} ([[sim.magnets]], [[sim.sensors]])",
        rig.limits.bounds(),
    )  # fmt: skip


def data_box(rows: Rows) -> np.ndarray:
    """The limits' box ``(3, 2)`` when no rig gives one: the train poses' angle range."""
    sel = (rows.split == "train") & rows.gt_valid
    q = rows.q[sel].astype(np.float64)
    if len(q) == 0:
        return np.array([[-1.0, 1.0]] * 3)
    return np.stack([q.min(axis=0), q.max(axis=0)], axis=1)


def train_poses(rows: Rows, euler: str) -> np.ndarray:
    """The train split's poses (valid ground truth), at most :data:`TABLE_POSES` spread evenly,
    as angles ``(P, 3)``: the start table where the limits' box is not the joint's reachable
    set. In a tracker's frame the box of the angles is nearly all of SO(3), over which a layout's
    field repeats itself, so the nearest field in the box is often a wrong pose; the poses the
    joint was seen in are where it goes."""
    from joint_calib.rotations import matrix_to_euler

    sel = np.flatnonzero((rows.split == "train") & rows.gt_valid)
    if len(sel) > TABLE_POSES:
        sel = sel[np.linspace(0, len(sel) - 1, TABLE_POSES).round().astype(int)]
    return matrix_to_euler(rows.rotation[sel].astype(np.float64), euler)


def fit_noise(ds: Dataset, y: np.ndarray, ok: np.ndarray) -> tuple[ReadingNoise, np.ndarray]:
    """The noise model, with each sensor axis' quantisation step learned from the fit readings
    themselves (:func:`~joint_calib.train.physics.data_step`); where the readings show no step,
    the step calibrate learned (or the rig's)."""
    from .bound import ReadingNoise, noise_for_dataset

    noise = noise_for_dataset(ds)
    own = data_step(y, ok)
    step = np.where(own > 0, own, noise.step_mT)
    source = noise.source + ", quantisation step learned from the train readings"
    return ReadingNoise(noise.noise_mT, step, source), step


def refuse_if_useless(rows: Rows, val_rmse: float, path: Any, note: str) -> None:
    """One line instead of a model that does no better on val than the train split's mean
    orientation (a joint that barely moves, or a layout the data cannot pin down)."""
    from joint_calib.rotations import geodesic_angle_matrix

    from .baselines import project_to_rotation

    tr = (rows.split == "train") & rows.gt_valid
    va = (rows.split == "val") & rows.gt_valid
    r_tr, r_va = rows.rotation[tr].astype(np.float64), rows.rotation[va].astype(np.float64)
    if len(r_tr) == 0 or len(r_va) == 0:
        return
    mean = project_to_rotation(r_tr.mean(axis=0)[None])[0]
    mean_rmse = float(np.degrees(np.sqrt(np.mean(geodesic_angle_matrix(r_va, mean) ** 2))))
    spread = float(np.degrees(np.sqrt(np.mean(geodesic_angle_matrix(r_tr, mean) ** 2))))
    if math.isfinite(val_rmse) and val_rmse < mean_rmse:
        return
    raise DatasetError(
        f"the physics model cannot be fitted here: its val error {val_rmse:.3g}° is no better "
        f"than the train mean orientation's {mean_rmse:.3g}° (the train poses spread "
        f"{spread:.3g}° about their mean; {note}): the joint barely moves, the layout cannot "
        "be pinned down, or the ground truth is not the joint's orientation (a tracker's pose); "
        "use a learned model or give --rig a nominal layout",
        path=path,
    )


def refuse_if_knn_does_better(rows: Rows, val_rmse: float, path: Any, note: str) -> Any:
    """One line instead of a physics model that does no better on val than kNN, the lookup of
    the train poses by their readings: a joint that barely moves (every val pose is near a train
    pose, and a fitted layout's error is then more than a lookup's), or a fit that found a layout
    only roughly (a short log). kNN's val figure is the one its ``k`` was chosen on. Returns
    :func:`~.baselines.fit_baselines`'s result (the finish reuses it)."""
    from joint_calib.rotations import geodesic_angle_matrix

    from .baselines import fit_baselines, project_to_rotation

    fitted = fit_baselines(rows)
    knn = next((b for b in fitted[1] if b.name == "knn"), None)
    if knn is None or not math.isfinite(knn.val_rmse_deg) or val_rmse < knn.val_rmse_deg:
        return fitted
    tr = (rows.split == "train") & rows.gt_valid
    r_tr = rows.rotation[tr].astype(np.float64)
    mean = project_to_rotation(r_tr.mean(axis=0)[None])[0]
    spread = float(np.degrees(np.sqrt(np.mean(geodesic_angle_matrix(r_tr, mean) ** 2))))
    why = (
        f"the joint barely moves (the train poses spread {spread:.3g}° about their mean): a "
        "lookup of the train poses does better than a fitted layout"
        if spread < BARELY_MOVES_DEG
        else f"the layout was found only roughly (the train poses spread {spread:.3g}°; record "
        "a longer session or give --rig a nominal layout)"
    )
    raise DatasetError(
        f"the physics model cannot be fitted here: its val error {val_rmse:.3g}° does not beat "
        f"kNN's {knn.val_rmse_deg:.3g}° ({note}): {why}; use a learned model",
        path=path,
    )


def fit_report(
    fit: FitGeometry,
    noise: ReadingNoise,
    sigma: np.ndarray,
    rows: Rows,
    idx: np.ndarray,
    note: str,
) -> dict[str, Any]:
    """What the fit found and how well: every parameter with its std, the residual per sensor
    against its noise floor, the poses where it fits worst (metrics.json's ``fit_report``)."""
    res = fit.residual_std_mT
    sensors = []
    for k in range(res.shape[0]):
        r_k = float(np.sqrt(np.nanmean(res[k] ** 2))) if np.isfinite(res[k]).all() else None
        floor = float(np.sqrt(np.mean(noise.sigma_mT[k] ** 2)))
        sensors.append(
            {
                "sensor": k,
                "residual_std_mT": r_k,
                "noise_floor_mT": floor,
                "over_floor": (r_k / floor) if r_k is not None and floor > 0 else None,
                "step_mT": float(np.mean(noise.step_mT[k])),
            }
        )
    worst = []
    if fit.chi2 is not None and len(fit.chi2):
        dof = np.maximum(3 * (rows.ok[idx]).sum(axis=1), 1)
        per_axis = fit.chi2 / dof
        t0 = rows.time_ns[idx].min()
        for i in np.argsort(-per_axis)[:WORST_POSES]:
            worst.append(
                {
                    "episode": int(rows.episode[idx[i]]),
                    "time_s": float((rows.time_ns[idx[i]] - t0) / 1e9),
                    "q_deg": np.degrees(rows.q[idx[i]].astype(np.float64)).round(2).tolist(),
                    "chi2_per_axis": float(per_axis[i]),
                }
            )
    return {
        "layout": note,
        "magnets": fit.geometry.magnet_count,
        "sensors": sensors,
        "parameters": fit.parameters(),
        "worst_poses": worst,
        "noise": noise.describe(),
    }


def report_lines(report: dict[str, Any]) -> list[str]:
    """The fit report in a few lines (what ``train`` prints)."""
    lines = [f"geometry fit ({report['layout']}; {report['magnets']} magnet(s)):"]
    groups: dict[str, list[dict[str, Any]]] = {}
    for p in report["parameters"]:
        who, what = p["name"].split(".")[:2]
        groups.setdefault(f"{who} {what}", []).append(p)
    per: dict[str, list[str]] = {}
    for key, ps in groups.items():
        who, what = key.split(" ")
        big = max(ps, key=lambda p: abs(p["change"]))
        std = max(p["std"] for p in ps)
        label = what.removesuffix("_mT").removesuffix("_rad").removesuffix("_m")
        per.setdefault(who, []).append(f"{label} {big['change']:+.3g} ± {std:.2g} {big['unit']}")
    for who, parts in per.items():
        lines.append(f"  {who}: largest change " + ", ".join(parts))
    for s in report["sensors"]:
        r = s["residual_std_mT"]
        if r is None or not math.isfinite(r):
            lines.append(
                f"  sensor {s['sensor']}: never usable in the fitted readings (its parameters "
                "stay at their prior)"
            )
            continue
        lines.append(
            f"  sensor {s['sensor']}: residual {r if r is not None else math.nan:.3g} mT against "
            f"a noise floor of {s['noise_floor_mT']:.3g} mT (step {s['step_mT']:.3g} mT)"
        )
    if report["worst_poses"]:
        w = report["worst_poses"][0]
        lines.append(
            f"  worst fitted pose: episode {w['episode']} at {w['time_s']:.1f} s, q "
            f"{w['q_deg']}°, χ² per axis {w['chi2_per_axis']:.3g}"
        )
    return lines


def bound_layout(
    model: Any, where: str = "this model"
) -> tuple[Geometry, str, ReadingNoise] | None:
    """The geometry a physics model fitted and its noise per axis (the step it learned from the
    readings ⊕ the noise), for the bound row (which then says so); None for other models."""
    from .bound import ReadingNoise

    phys = model if isinstance(model, PhysicsModel) else getattr(model, "physics", None)
    if not isinstance(phys, PhysicsModel):
        return None
    sigma = phys.estimator.sigma_mT
    noise = ReadingNoise(sigma, np.zeros_like(sigma), f"the per-axis σ {where}'s physics fit used")
    return phys.geometry, f"the geometry {where}'s physics fit found", noise


def fitted_layout(model: Any) -> Geometry | None:
    """The geometry a physics model (or a ``+physics`` model's prior) fitted; None for others."""
    if isinstance(model, PhysicsModel):
        return model.geometry
    physics = getattr(model, "physics", None)
    return physics.geometry if isinstance(physics, PhysicsModel) else None


def _model(
    fit: FitGeometry, sigma: np.ndarray, euler: str, box: np.ndarray, poses: np.ndarray | None
) -> PhysicsModel:
    """The model of a geometry fit: residuals above the noise are misfit the per-reading fit
    must not over-trust (a sensor the fit never used, residual NaN, keeps its noise)."""
    s = np.maximum(sigma, np.nan_to_num(fit.residual_std_mT, nan=0.0))
    return PhysicsModel(fit.geometry, s, euler, box, poses)


class PhysicsModel:
    """A fitted geometry and noise model; inverted per reading by :class:`PhysicsEstimator`."""

    kind = "physics"
    window = 1

    def __init__(
        self,
        geometry: Geometry,
        sigma_mT: np.ndarray,
        euler: str,
        box: np.ndarray,
        poses: np.ndarray | None = None,
    ):
        self.estimator = PhysicsEstimator(
            geometry, np.asarray(sigma_mT, dtype=float), euler, np.asarray(box, dtype=float),
            None if poses is None else np.asarray(poses, dtype=float).reshape(-1, 3),
        )  # fmt: skip

    @property
    def geometry(self) -> Geometry:
        return self.estimator.geometry

    def solve_rows(self, field_mT: np.ndarray, ok: np.ndarray, run_ids: np.ndarray) -> Solution:
        """Every row from the start table; rows whose fit is poor are tried again from the
        previous row's estimate in the same run (what the streaming engine's warm start does).
        With the train poses as the table, a row with one usable sensor takes the train pose
        its reading and the run's last well-posed estimate agree on
        (:meth:`_follow_one_sensor_rows`)."""
        est = self.estimator
        f = np.asarray(field_mT, dtype=float)
        ok = np.asarray(ok, dtype=bool) & np.isfinite(f).all(axis=-1)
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
        self._follow_one_sensor_rows(sol, f, ok, run_ids)
        return sol

    def _follow_one_sensor_rows(
        self, sol: Solution, f: np.ndarray, ok: np.ndarray, run_ids: np.ndarray
    ) -> None:
        """Rows with one usable sensor, where the start table is the poses the joint was seen
        in: three readings for three angles, and a fit that is not fitted in the whole space,
        so the exact solutions scatter (several poses fit, the 1.56 mT steps blur each). Of
        the :data:`ONE_SENSOR_STARTS` train poses whose field is nearest the reading, the one
        nearest the estimate of the run's last row with two sensors or more is kept, with an
        infinite covariance (the reading alone does not identify it). Without such a row
        before it in its run, a row keeps its own fit."""
        est = self.estimator
        if est.poses is None:
            return  # the limits' box: each row's own fit, as before
        single = ok.sum(axis=1) == 1
        rows = np.flatnonzero(single)
        if len(rows) == 0:
            return
        i = np.arange(len(f))
        first = np.maximum.accumulate(np.where(np.r_[True, run_ids[1:] != run_ids[:-1]], i, 0))
        last = np.maximum.accumulate(np.where(~single, i, -1))
        ref = last[rows]
        rows, ref = rows[ref >= first[rows]], ref[ref >= first[rows]]
        if len(rows) == 0:
            return
        near = est.start(f[rows], ok[rows], ONE_SENSOR_STARTS)  # (r, k, 3, 3)
        # the cosine of the angle to the reference: trace(refᵀ R)
        cos = np.einsum("nij,nkij->nk", sol.rotation[ref], near)
        sol.rotation[rows] = near[np.arange(len(rows)), np.argmax(cos, axis=1)]
        sol.cov[rows] = np.inf


class PhysicsBatchEngine:
    """Streaming through the batch path's solver, one reading at a time (the reference engine,
    ``backend="torch"``, and the streaming benchmark's baseline): each reading warm-started from
    the previous estimate; a first reading or a poor fit starts from the table; a reading
    without a usable sensor holds the previous estimate (std ∞)."""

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


class PhysicsEngine:
    """Streaming at the control loop's rate: :data:`~.physics.TRACK_STEPS` Gauss–Newton steps
    (damped as the first steps of Levenberg–Marquardt) from the previous reading's estimate, on
    the closed-form field and Jacobian (:class:`~.physics.ReadingField`), the previous
    reading's field and Jacobian reused for the first step; where Huber-weighted axes make the
    iteration converge linearly it goes on, to at most :data:`~.physics.LM_ITERATIONS`.

    A converged fit that is poor (χ² per usable axis above :data:`~.physics.OUTLIER_CHI2`, in
    units of the noise the geometry fit left: each axis' σ is the larger of the sensor's noise
    and the fit's residual) is refitted without each sensor in turn, as the batch path does,
    with the same steps from the previous estimate: a spiking or frozen sensor costs a few
    evaluations per reading. The full fit (Levenberg–Marquardt, the refits without a sensor,
    the start table) runs only after a reset (a first reading, a gap), on a fit that does not
    converge, or where no refit is good. The same decisions as the batch path, so both give the
    same estimates (a test checks it); a reading without a usable sensor holds the previous
    estimate (std ∞). A fit that is not finite (a geometry whose field overflows) answers a NaN
    rotation, never a made-up one."""

    def __init__(self, model: PhysicsModel):
        from .physics import ReadingSolver

        self.model = model
        est = model.estimator
        s = est.sensor_count
        # the start table and the k-d trees of every reading with all sensors or all but one
        # usable, now rather than on the first reading of a session (a geometry whose field
        # overflows is answered per reading, as not finite)
        with np.errstate(all="ignore"):
            self.solver = ReadingSolver(est)
            patterns = np.vstack([np.ones((1, s), bool), ~np.eye(s, dtype=bool)])
            _, f_tab = est._table()
            est.start(np.nan_to_num(f_tab[:1]).repeat(len(patterns), axis=0), patterns)
        self._prev: ReadingFit | None = None
        self._y = np.zeros((s, 3))
        self.fast_fits = 0  # readings the tracked steps answered
        self.full_fits = 0  # readings the full fit answered

    def reset(self) -> None:
        self._prev = None

    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        ok = np.asarray(usable, dtype=bool)
        prev = self._prev
        if not ok.any():
            return (np.eye(3) if prev is None else prev.rotation.copy()), math.inf
        y = self._y
        np.copyto(y, field_mT)
        y[~ok] = 0.0
        with np.errstate(all="ignore"):  # a fit that is not finite is answered as NaN below
            sol = self._fit(y, ok, prev)
        if not sol.finite:
            self._prev = None
            return np.full((3, 3), np.nan), math.nan
        self._prev = sol
        return sol.rotation.copy(), sol.std

    def _fit(self, y: np.ndarray, ok: np.ndarray, prev: ReadingFit | None) -> ReadingFit:
        solver = self.solver
        if prev is not None:
            track = solver.solve(
                y, ok, prev.rotation, (prev.field, prev.jacobian),
                iterations=TRACK_STEPS, tol=TRACK_TOL_RAD, tol_quadratic=TRACK_TOL_QUADRATIC_RAD,
            )  # fmt: skip
            if track.finite and track.converged and track.per_axis <= OUTLIER_CHI2:
                self.fast_fits += 1
                return track
            if track.finite and track.per_axis > OUTLIER_CHI2 and ok.sum() > MIN_SENSORS_LEFT:
                # poor: a sensor off (a spike, a frozen value) that the batch path would leave
                # out; the same steps without each sensor in turn (the outlier's Huber weight
                # would make the fit with it converge slowly, to a poor fit)
                alt = self._without_one(y, ok, prev)
                if alt is not None:
                    self.fast_fits += 1
                    return alt
            if track.finite and not track.converged:  # on, from where the steps got (Huber-
                # weighted axes converge linearly): the same iteration, not the whole fit again
                track = solver.solve(
                    y, ok, track.rotation, (track.field, track.jacobian),
                    iterations=LM_ITERATIONS - TRACK_STEPS, tol=TRACK_TOL_RAD,
                    tol_quadratic=TRACK_TOL_QUADRATIC_RAD,
                )  # fmt: skip
                if track.finite and track.converged and track.per_axis <= OUTLIER_CHI2:
                    self.fast_fits += 1
                    return track
        self.full_fits += 1
        sol = None if prev is None else solver.solve_robust(y, ok, prev.rotation)
        if sol is None or not sol.finite or sol.chi2 > RESTART_CHI2 * max(sol.dof, 1):
            cold = solver.cold(y, ok)  # first reading, or the warm fit is poor: from the table
            if sol is None or not sol.finite or cold.chi2 < sol.chi2:
                sol = cold
        return sol

    def _without_one(self, y: np.ndarray, ok: np.ndarray, prev: ReadingFit) -> ReadingFit | None:
        """The best converged fit without one sensor whose χ² per axis is below
        :data:`~.physics.OUTLIER_CHI2` (the batch path's choice), from the previous estimate;
        None if there is none."""
        best: ReadingFit | None = None
        for s in np.flatnonzero(ok):
            ok_s = ok.copy()
            ok_s[s] = False
            fit = self.solver.solve(
                y, ok_s, prev.rotation, (prev.field, prev.jacobian),
                iterations=TRACK_STEPS, tol=TRACK_TOL_RAD, tol_quadratic=TRACK_TOL_QUADRATIC_RAD,
            )  # fmt: skip
            good = fit.finite and fit.converged and fit.per_axis < OUTLIER_CHI2
            if good and (best is None or fit.per_axis < best.per_axis):
                best = fit
        if best is None:
            return None
        # the sensor left out must not fit there: else the fit with every sensor is good too
        # (a reading the steps had not reached yet), and that is the batch path's answer
        everyone = np.sum(((best.field - y) * self.solver.inv_sigma)[ok] ** 2)
        return best if everyone > OUTLIER_CHI2 * 3 * int(ok.sum()) else None


class PhysicsFamily(ModelFamily):
    name = "physics"
    summary = (
        "no neural network: the rig's geometry fitted to the train split, the field inverted per "
        "reading (extrapolates; from the rig's magnet/sensor layout, --rig, or one fitted from "
        "the data)"
    )
    default_arch: ClassVar[dict[str, Any]] = {
        "fit_seconds": 0.0,
        "fit_readings": 4000,
        "init_starts": 24,
    }
    arch_bounds: ClassVar[dict[str, Bound]] = {
        "fit_seconds": Bound(float, 0.0, 1e7),
        "fit_readings": Bound(int, 10, 200_000),
        "init_starts": Bound(int, 1, 1000),
    }
    uses_rig = True  # train --rig: the nominal layout the fit starts from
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

        ds = ctx.dataset if ctx.dataset is not None else load_dataset(ctx.dataset_path)
        start = nominal_layout(ds, getattr(ctx.settings, "rig", None), ctx.sensor_count)
        idx = self.fit_rows(ctx.rows, ctx.arch)
        if len(idx) < 10:
            raise DatasetError(
                f"the train split holds {len(idx)} readings with valid ground truth and a usable "
                "sensor; the physics model needs at least 10 (record a longer session)",
                path=ctx.dataset_path,
            )
        r = ctx.rows
        rot = r.rotation[idx].astype(np.float64)
        y = r.field_mT[idx].astype(np.float64)
        ok = r.ok[idx] & np.isfinite(y).all(axis=-1)
        noise, step = fit_noise(ds, y, ok)
        euler = ds.euler
        box = start.box if start.box is not None else data_box(r)
        frame = dataset_frame(ds.info)
        # the start table: the limits' box where a layout and the joint's frame make it the
        # joint's; else the poses the joint was seen in
        poses = train_poses(r, euler) if start.geometry is None or frame != "joint" else None
        if frame != "joint":
            ctx.progress.note(
                f"ground truth in the tracker's frame ({frame}): the layout is fitted in the "
                "trackers' frames (sensors in the base's, magnets in the moving tracker's) and "
                "the model estimates the tracker's pose, not the joint's angles"
            )
        if start.geometry is not None:
            ctx.progress.note(f"fitting the geometry to {len(idx)} train readings ({start.note})")
            fit = fit_geometry(start.geometry, rot, y, ok, noise.sigma_mT, step_mT=step)
            note, used = start.note, np.arange(len(idx))
        else:
            fit, note, used = self._fit_from_data(ctx, rot, y, ok, noise, step, euler, box, poses)
        model, (rmse, median) = self._scored(ctx, fit, noise, euler, box, poses)
        misfit = float(np.nanmedian(fit.residual_std_mT / noise.sigma_mT))
        if start.geometry is not None and not misfit <= MISFIT_RATIO:
            # the nominal layout does not explain the readings (a layout not as drawn, ground
            # truth in another frame): try the data-driven starts too and keep the better on val
            ctx.progress.note(
                f"the nominal layout leaves residuals {misfit:.3g}× the noise: trying a layout "
                "fitted from the data as well"
            )
            fit2, note2, used2 = self._fit_from_data(
                ctx, rot, y, ok, noise, step, euler, box, poses
            )
            model2, (rmse2, median2) = self._scored(ctx, fit2, noise, euler, box, poses)
            if rmse2 < rmse:
                fit, note, model, rmse, median = fit2, note2, model2, rmse2, median2
                used = used2
            else:
                note += f" (a data-driven layout did worse on val: {rmse2:.3g}°)"
        refuse_if_useless(r, rmse, ctx.dataset_path, note)
        baselines = None
        if getattr(ctx.settings, "model", self.name) == self.name:
            # the model itself must beat the lookup; a network's prior (``+physics``) need not
            baselines = refuse_if_knn_does_better(r, rmse, ctx.dataset_path, note)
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
        report = fit_report(fit, noise, model.estimator.sigma_mT, r, idx[used], note)
        for line in report_lines(report):
            ctx.progress.note(line)
        summary = fit.summary() | {"layout": note, "span_s": span, "noise": noise.describe()}
        return Fitted(
            model=model,
            stop_reason="converged" if "satisf" in fit.message else "max-evaluations",
            best_epoch=1,
            best_val_rmse_deg=rmse,
            curve=[row],
            steps=fit.evaluations,
            config=FitRecord(geometry_fit=GeometryFit.model_validate(summary)),
            report=report,
            baselines=baselines,
        )

    @staticmethod
    def _scored(
        ctx: FitContext,
        fit: FitGeometry,
        noise: ReadingNoise,
        euler: str,
        box: np.ndarray,
        poses: np.ndarray | None,
    ) -> tuple[PhysicsModel, tuple[float, float]]:
        model = _model(fit, noise.sigma_mT, euler, box, poses)
        return model, ctx.score_val(model)

    def _fit_from_data(
        self,
        ctx: FitContext,
        rot: np.ndarray,
        y: np.ndarray,
        ok: np.ndarray,
        noise: ReadingNoise,
        step: np.ndarray,
        euler: str,
        box: np.ndarray,
        poses: np.ndarray | None,
    ) -> tuple[FitGeometry, str, np.ndarray]:
        """No layout written down: multi-start (:mod:`.physics_init`) on a sample of the fit
        readings, the candidates scored on val, the best refitted on every fit reading (kept if
        val agrees); with the fit readings (indices into ``rot``) the fit was made on."""
        from .physics_init import STARTS_PER_PURSUIT, fit_from_data, shipped_starts

        arch = ctx.arch
        sample = np.linspace(0, len(rot) - 1, min(len(rot), INIT_READINGS)).round().astype(int)
        sample = np.unique(sample)
        sigma = noise.sigma_mT
        ctx.progress.note(
            f"no magnet/sensor layout: {max(1, arch['init_starts'] // STARTS_PER_PURSUIT)} "
            f"dipole pursuit(s) and the shipped rigs' layouts with {y.shape[1]} sensors, on "
            f"{len(sample)} train readings (give --rig FILE for a nominal layout)"
        )
        fits = fit_from_data(
            rot[sample], y[sample], ok[sample], sigma, step,
            draws=arch["init_starts"], keep=INIT_KEEP, evaluations=INIT_EVALUATIONS,
            seed=ctx.settings.seed, extra=shipped_starts(y.shape[1]),
            say=ctx.progress.note,
        )  # fmt: skip
        scored = []
        for fit, st in fits[:INIT_SCORED]:
            val = ctx.score_val(_model(fit, sigma, euler, box, poses))[0]
            val = val if math.isfinite(val) else math.inf
            ctx.progress.note(f"  candidate {st.label}: val {val:.3g}°")
            scored.append((val, fit, st, sample, "its fit on the sample"))
        # a start's val after 25 evaluations on the sample says little of its refit's: the
        # INIT_REFITS best are refitted on every fit reading, and val chooses among all
        scored.sort(key=lambda c: c[0])
        for _, fit0, st, _, _ in scored[:INIT_REFITS]:
            fit = fit_geometry(
                fit0.geometry, rot, y, ok, sigma, step_mT=step,
                layout=Layout(fit0.geometry.magnet_count, fit0.geometry.sensor_count,
                              dict(LOOSE_SIGMA)),
            )  # fmt: skip
            val = ctx.score_val(_model(fit, sigma, euler, box, poses))[0]
            val = val if math.isfinite(val) else math.inf
            ctx.progress.note(f"  {st.label} refitted on {len(rot)} readings: val {val:.3g}°")
            scored.append((val, fit, st, np.arange(len(rot)), "refitted on every fit reading"))
        val, fit, st, used, how = min(scored, key=lambda c: c[0])
        note = (
            f"no layout given: a data-driven start ({st.label}, {how}; best on val of "
            f"{len(fits)} fitted starts)"
        )
        return fit, note, used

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

    def reference_engine(self, model: Any) -> PhysicsBatchEngine:
        return PhysicsBatchEngine(model)

    # ---- the model directory -----------------------------------------------------------------

    def state(self, model: Any) -> dict[str, np.ndarray]:
        est = model.estimator
        out = {f"geometry.{k}": np.asarray(getattr(est.geometry, k)) for k in _GEOMETRY_KEYS}
        out["sigma_mT"] = np.asarray(est.sigma_mT)
        out["limits_box"] = np.asarray(est.box)
        out["euler_ascii"] = np.frombuffer(est.euler.encode("ascii"), dtype=np.uint8).copy()
        if est.poses is not None:
            out["start_table_q"] = np.asarray(est.poses)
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
        optional = {"start_table_q"}  # absent: the start table is the limits' box
        extra = sorted(set(state) - expected - optional)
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
        poses = state.get("start_table_q")
        if poses is not None and (poses.ndim != 2 or poses.shape[1] != 3 or not len(poses)):
            raise ValueError(f"tensor start_table_q has shape {poses.shape}")
        euler = check_euler_sequence(bytes(np.asarray(state["euler_ascii"])).decode("ascii"))
        return PhysicsModel(geom, state["sigma_mT"], euler, state["limits_box"], poses)

    def describe(self, arch: dict[str, Any]) -> str:
        span = f"first {arch['fit_seconds']:g} s" if arch["fit_seconds"] else "the whole split"
        return f"geometry fitted on ≤ {arch['fit_readings']} readings of {span}"


PHYSICS = PhysicsFamily()
