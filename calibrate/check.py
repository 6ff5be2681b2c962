"""Is a calibration right for this log? Checks of a mounting applied to a log it did not come from.

A rig's mounting changes whenever a tracker is taken off and put back (and the simulated rig draws
new mountings per seed), so a calibration from another session can put the ground truth tens of
degrees off without anything looking wrong. Three checks, each against what the calibration's own
log showed, so no threshold is a constant of our simulator:

* **residuals**: the joint angles the mounting gives, against the robot's response to the
  commanded targets (delay and lag from the calibration): their median geodesic residual;
* **limits**: the share of ground-truth poses outside the joint's limits (by more than a few
  degrees: tracking error and overshoot);
* **field consistency**: the calibrating log's field as a smooth function of the joint
  orientation (:class:`FieldModel`, stored in the calibration), evaluated at this log's ground
  truth near the poses it was fitted on: with the right mounting it predicts this log's readings
  about as well as its own, with a wrong one it does not.

A check fails ("refuse") when this log is far beyond the calibration's own figure, and warns when
it is moderately beyond; :func:`check_mounting` says which, with the figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.rotations import compose

from .calibration_model import (
    CalibrationEntry,
    Judged,
    MountingCheck,
    MountingPair,
    OwnFigures,
    Reference,
    RobotResponse,
    Verdict,
    plain,
)
from .interp import euler_rotation, nominal_period_ns, slerp

FIELD_MODEL_DEGREE = 4
FIELD_FIT_SAMPLES = 20_000
FIELD_MODEL_POSES = 500
"""Poses of the calibrating log kept in the calibration file (where its field model holds)."""
FIELD_MATCH_DEG = 5.0
"""The field model is trusted within this angle of a pose it was fitted on."""
LIMIT_TOLERANCE_DEG = 3.0
"""Poses this far beyond the limits still count as inside (tracking error, overshoot)."""
REFUSE_RATIO, WARN_RATIO = 3.0, 1.5
"""A figure this many times the calibration's own (plus its floor) refuses / warns."""


def orientation_at(
    truth_t_ns: np.ndarray,
    truth_quat: np.ndarray,
    truth_valid: np.ndarray,
    t_ns: np.ndarray,
    entry: CalibrationEntry,
    max_gap_periods: float,
) -> tuple[Rotation, np.ndarray]:
    """The joint orientation ``X⁻¹ · R_rel · Y⁻¹`` at magnetic sample times ``t_ns`` (sensor
    clock) through the entry's clock offset and mounting, and where it is valid."""
    offset = int(round(entry.clock.offset_ns))
    tv, qv = truth_t_ns[truth_valid], truth_quat[truth_valid]
    quat, ok = slerp(tv, qv, t_ns - offset, max_gap_periods * nominal_period_ns(truth_t_ns))
    m = _mounting(entry)
    x, y = Rotation.from_quat(m.mount_base_quat), Rotation.from_quat(m.mount_moving_quat)
    return compose(x.inv(), Rotation.from_quat(quat), y.inv()), ok


def _mounting(entry: CalibrationEntry) -> MountingPair:
    if entry.mounting is None:
        raise ValueError(f"the calibration entry of {entry.log.path} has no mounting")
    return entry.mounting


def joint_orientation(
    data: Any, entry: CalibrationEntry, max_gap_periods: float
) -> tuple[Rotation, np.ndarray]:
    """:func:`orientation_at` the log's readings, computed once per clock offset and mounting:
    the log's own figures, the check of a given mounting and the ground truth all need it (about
    a quarter of a second per hour of log)."""
    m = _mounting(entry)
    key = (
        int(round(entry.clock.offset_ns)),
        tuple(m.mount_base_quat),
        tuple(m.mount_moving_quat),
        float(max_gap_periods),
    )
    if data.memo.get("joint_orientation", (None,))[0] != key:
        truth = data.truth
        rot, ok = orientation_at(
            truth.t_ns, truth.quat, truth.valid, data.mag_t_ns, entry, max_gap_periods
        )
        data.memo["joint_orientation"] = (key, rot, ok)
    _, rot, ok = data.memo["joint_orientation"]
    return rot, ok


@dataclass
class FieldModel:
    """The calibrating log's field as a smooth function of the joint orientation: per sensor axis a
    Chebyshev polynomial of the orientation's rotation vector about ``ref_quat`` (scaled into
    [-1, 1] by ``centre``/``scale``), with a sample of the poses it was fitted on. It is trusted
    only within :data:`FIELD_MATCH_DEG` of those poses (a polynomial is wild where it saw no
    data). ``misfit_mT`` is its median misfit on the calibrating log itself."""

    ref_quat: list[float]
    centre: list[float]
    scale: list[float]
    degree: int
    coef: list[list[float]]  # (terms, S * 3)
    poses: list[list[float]]  # (K, 4) sampled joint orientations it was fitted on
    misfit_mT: float

    @classmethod
    def fit(cls, rot: Rotation, field_mT: np.ndarray, ok: np.ndarray) -> FieldModel | None:
        from .clock import chebyshev_features, n_terms

        use = np.flatnonzero(ok.all(axis=1))
        if len(use) < 10 * n_terms(FIELD_MODEL_DEGREE):
            return None
        use = use[np.linspace(0, len(use) - 1, min(len(use), FIELD_FIT_SAMPLES)).astype(int)]
        r = rot[use]
        ref = r.mean()
        u = compose(ref.inv(), r).as_rotvec()
        centre = 0.5 * (u.max(axis=0) + u.min(axis=0))
        scale = np.maximum(0.5 * (u.max(axis=0) - u.min(axis=0)), 1e-6) * 1.05
        phi = chebyshev_features(np.clip((u - centre) / scale, -1, 1), FIELD_MODEL_DEGREE)
        y = field_mT[use].reshape(len(use), -1).astype(np.float64)
        coef, *_ = np.linalg.lstsq(phi, y, rcond=None)
        poses = r[np.linspace(0, len(r) - 1, min(len(r), FIELD_MODEL_POSES)).astype(int)]
        model = cls(
            ref.as_quat().tolist(),
            centre.tolist(),
            scale.tolist(),
            FIELD_MODEL_DEGREE,
            np.round(np.asarray(coef), 6).tolist(),
            np.round(poses.as_quat(), 6).tolist(),
            float("nan"),
        )
        model.misfit_mT = float(np.median(np.sqrt(np.mean((phi @ coef - y) ** 2, axis=1))))
        return model

    def misfit(self, rot: Rotation, field_mT: np.ndarray, ok: np.ndarray) -> float | None:
        """Median over usable readings within :data:`FIELD_MATCH_DEG` of a fitted pose of the RMS
        (over sensor axes) of reading minus model (mT); ``None`` with fewer than 100 of them."""
        from scipy.spatial import cKDTree

        from .clock import chebyshev_features

        use = np.flatnonzero(ok.all(axis=1))
        if len(use) < 100:
            return None
        use = use[np.linspace(0, len(use) - 1, min(len(use), FIELD_FIT_SAMPLES)).astype(int)]
        q = np.asarray(self.poses, np.float64)
        tree = cKDTree(np.concatenate([q, -q]))  # q and -q are one rotation
        d, _ = tree.query(rot[use].as_quat(), distance_upper_bound=_chord(FIELD_MATCH_DEG))
        near = np.isfinite(d)
        if near.sum() < 100:
            return None
        use = use[near]
        u = compose(Rotation.from_quat(self.ref_quat).inv(), rot[use]).as_rotvec()
        uc = np.clip((u - np.asarray(self.centre)) / np.asarray(self.scale), -1, 1)
        pred = chebyshev_features(uc, self.degree) @ np.asarray(self.coef)
        y = field_mT[use].reshape(len(use), -1).astype(np.float64)
        return float(np.median(np.sqrt(np.mean((pred - y) ** 2, axis=1))))

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: Any) -> FieldModel | None:
        try:
            m = cls(**{k: d[k] for k in cls.__dataclass_fields__})
            np.asarray(m.poses, float).reshape(-1, 4)
            return m
        except (KeyError, TypeError, ValueError):
            return None


def _chord(deg: float) -> float:
    """Euclidean distance of unit quaternions ``deg`` apart: ``2 sin(θ / 4)``."""
    return float(2 * np.sin(np.radians(deg) / 4))


def outside_limits_percent(q: np.ndarray, limits: Any) -> float | None:
    """Share (percent) of joint-angle rows outside the limits by more than
    :data:`LIMIT_TOLERANCE_DEG`; ``None`` without limits or rows."""
    if limits is None or len(q) == 0:
        return None
    inside = limits.contains(q, tol=np.radians(LIMIT_TOLERANCE_DEG))
    return 100.0 * float(1 - np.mean(inside))


def raw_residual_deg(
    t_trk_ns: np.ndarray,
    joint: Rotation,
    t_cmd_ns: np.ndarray | None,
    q_cmd: np.ndarray | None,
    robot: RobotResponse | None,
    euler: str,
) -> float | None:
    """Median geodesic angle (deg) between the joint orientations and the robot's response to its
    targets (the calibration's delay and lag), tracking error included."""
    if t_cmd_ns is None or q_cmd is None or not robot or len(t_trk_ns) == 0:
        return None
    from .mounting import robot_response

    inside = t_trk_ns >= t_cmd_ns[0]
    if inside.sum() < 100:
        return None
    model = robot_response(
        t_cmd_ns, q_cmd, t_trk_ns[inside], float(robot.delay_s), float(robot.tau_s)
    )
    ang = compose(euler_rotation(euler, model).inv(), joint[inside]).magnitude()
    return float(np.degrees(np.median(ang)))


def own_figures(
    data: Any,
    entry: CalibrationEntry,
    euler: str,
    limits: Any,
    max_gap_periods: float,
    tracker_residual_deg: float | None,
) -> OwnFigures:
    """The figures a calibration records about its own log, for checks on other logs
    (``tracker_residual_deg``: :func:`tracker_residual` of the entry, computed by the caller
    while the clock offset is still being estimated)."""
    rot, ok = joint_orientation(data, entry, max_gap_periods)
    model = FieldModel.fit(rot[ok], data.field_mT[ok], data.readings.ok[ok])
    return OwnFigures(
        field_model=plain(model.to_dict()) if model else None,
        outside_limits_percent=outside_limits_percent(rot[ok].as_euler(euler), limits),
        raw_residual_median_deg=tracker_residual_deg,
    )


def tracker_residual(
    data: Any, mounting: MountingPair, response: RobotResponse | None, euler: str
) -> float | None:
    """The trackers' joint orientation against the robot's response to its targets (median,
    degrees): needs a log's mounting and response, not its clock offset."""
    truth = data.truth
    return raw_residual_deg(
        truth.t_ns[truth.valid],
        _tracker_joint(truth, mounting),
        data.target_t_ns,
        data.target_q,
        response,
        euler,
    )


def _tracker_joint(truth: Any, m: MountingPair) -> Rotation:
    x, y = Rotation.from_quat(m.mount_base_quat), Rotation.from_quat(m.mount_moving_quat)
    return compose(x.inv(), Rotation.from_quat(truth.quat[truth.valid]), y.inv())


def check_mounting(
    data: Any,
    entry: CalibrationEntry,
    reference: Reference,
    euler: str,
    limits: Any,
    max_gap_periods: float,
) -> MountingCheck:
    """Check the mounting in ``entry`` (from another log's calibration, whose own figures are
    ``reference``) against this log. Returns the figures and a ``verdict``: ``ok``, ``warn`` or
    ``refuse``, with ``reasons`` in words."""
    truth = data.truth
    rot, ok = joint_orientation(data, entry, max_gap_periods)
    out = MountingCheck()

    def judge(name: str, here: float | None, own: float | None, floor: float, unit: str) -> None:
        setattr(out, name, Judged(this_log=here, calibration_log=own))
        if here is None or own is None:
            return
        refuse, warn = REFUSE_RATIO * own + floor, WARN_RATIO * own + floor / 2
        verdict: Verdict = "refuse" if here > refuse else "warn" if here > warn else "ok"
        if verdict != "ok":
            out.reasons.append(
                f"{name.replace('_', ' ')} {here:.2f}{unit} against {own:.2f}{unit} on the "
                "calibration's own log"
            )
        if verdict == "refuse" or (verdict == "warn" and out.verdict == "ok"):
            out.verdict = verdict

    out.verdict = "ok"  # written even where every figure is fine
    out.reasons = []
    model = FieldModel.from_dict(reference.field_model)
    if model is not None and ok.any():
        here = model.misfit(rot[ok], data.field_mT[ok], data.readings.ok[ok])
        judge("field_misfit", here, model.misfit_mT, 2 * float(np.nanmedian(_noise(data))), " mT")
    judge(
        "outside_limits",
        outside_limits_percent(rot[ok].as_euler(euler), limits) if ok.any() else None,
        reference.outside_limits_percent,
        5.0,
        " %",
    )
    judge(
        "target_residual",
        raw_residual_deg(
            truth.t_ns[truth.valid],
            _tracker_joint(truth, _mounting(entry)),
            data.target_t_ns,
            data.target_q,
            reference.robot_response,
            euler,
        ),
        reference.raw_residual_median_deg,
        2.0,
        "°",
    )
    return out


def _noise(data: Any) -> np.ndarray:
    return np.asarray(data.readings.figures.noise_mT, np.float64)
