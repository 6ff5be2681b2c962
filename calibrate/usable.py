"""Can a model learn from these readings? One line saying what makes a log or a dataset unusable.

A recording can be valid and still teach a model nothing: the joint never moved (every reading
then stands for one orientation), or no sensor reads anything that changes (all zeros, one value
throughout, a dead axis, flagged throughout), or no reading has valid ground truth. ``info`` and
``align`` say so in one line (``the joint moved 0.01° over 13 s; 2 of 3 sensors read 0 on every
axis``) instead of leaving the user to find out from a model that does not train.

The one threshold, :data:`STILL_DEG`, is the span of orientations below which a joint counts as
still; it is reported with the figure measured, and overridable (``still_deg``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

STILL_DEG = 1.0
"""A joint whose orientations stay within this many degrees of their mean never moved, for a
model: the mounting and tracker errors alone are larger (a few mm to cm and a fraction of a degree
for Vive trackers), and the paper's models' errors are several degrees, so nothing about the
field's dependence on the orientation can be learned from it."""
FLAGGED_SHARE = 0.99
"""A sensor flagged on at least this share of its readings gives a model nothing."""


def joint_motion_deg(quat: np.ndarray, valid: np.ndarray) -> float | None:
    """The span of the valid orientations: the 99th percentile of their geodesic distance from
    their mean (degrees; a single glitch does not count as motion). None without two valid."""
    from scipy.spatial.transform import Rotation

    from joint_calib.rotations import compose

    q = np.asarray(quat, np.float64)
    good = np.asarray(valid, bool) & np.isfinite(q).all(axis=1)
    good &= np.abs(np.linalg.norm(np.nan_to_num(q), axis=1) - 1) < 1e-3
    if good.sum() < 2:
        return None
    r = Rotation.from_quat(q[good])
    mean = r.mean()
    # compose: scipy's ``*`` to the last bit, at a fraction of its cost on an hour's rows
    return float(np.degrees(np.percentile(compose(mean.inv(), r).magnitude(), 99)))


def sensor_reasons(
    field_mT: np.ndarray,
    flagged_share: np.ndarray,
    sensor_ids: list[int],
    missing_axes: np.ndarray | None = None,
) -> tuple[list[str], int]:
    """``(what is wrong with the sensors, how many give a model something)``.

    ``field_mT`` ``(N, S, 3)``; ``flagged_share`` ``(S,)`` the share of each sensor's readings
    that are flagged; ``missing_axes`` ``(S, 3)`` the dead axes cleaning found."""
    field_mT = np.asarray(field_mT)
    n, s, _ = field_mT.shape
    zero, const, flagged, axes = [], [], [], []
    usable = 0
    for k in range(s):
        v = field_mT[:, k]
        v = v[np.isfinite(v).all(axis=-1)]
        sid = sensor_ids[k] if k < len(sensor_ids) else k
        if len(v) and np.all(v == 0):
            zero.append(sid)
        elif len(v) < 2 or np.all(v == v[0]):
            const.append(sid)
        elif missing_axes is not None and np.asarray(missing_axes)[k].any():
            names = "/".join(a for a, m in zip("xyz", missing_axes[k], strict=True) if m)
            axes.append(f"sensor {sid}'s {names} axis reads one value")
        elif flagged_share[k] >= FLAGGED_SHARE:
            flagged.append(f"sensor {sid} is flagged on {100 * flagged_share[k]:.0f} % of readings")
        else:
            usable += 1
    out = []
    if zero:
        out.append(f"{len(zero)} of {s} sensors read 0 on every axis ({_ids(zero)})")
    if const:
        out.append(
            f"{_ids(const)} read{'s' if len(const) == 1 else ''} one value throughout"
            if len(const) < s - len(zero) or len(const) > 1
            else f"the live sensor ({_ids(const)}) reads one value throughout"
        )
    return out + axes + flagged, usable


def _ids(ids: list[int]) -> str:
    return ("sensor " if len(ids) == 1 else "sensors ") + ", ".join(str(i) for i in ids)


def usability(
    *,
    duration_s: float,
    quat: np.ndarray | None,
    gt_valid: np.ndarray | None,
    field_mT: np.ndarray,
    flagged_share: np.ndarray,
    sensor_ids: list[int],
    missing_axes: np.ndarray | None = None,
    still_deg: float = STILL_DEG,
) -> dict[str, Any]:
    """Whether a model can learn from these readings, and one line saying why not.

    Returns ``usable``, ``line`` (None when usable), ``reasons``, the measured ``joint_motion_deg``
    and the ``still_deg`` it was compared with, and how many sensors give a model something."""
    reasons: list[str] = []
    motion = None
    if quat is None or gt_valid is None or not np.any(gt_valid):
        reasons.append("no reading has valid ground truth")
    else:
        motion = joint_motion_deg(quat, gt_valid)
        if motion is not None and motion < still_deg:
            reasons.append(f"the joint moved {motion:.2g}° over {duration_s:.3g} s")
    sensor_lines, live = sensor_reasons(field_mT, flagged_share, sensor_ids, missing_axes)
    blocking = bool(reasons) or live == 0
    reasons += sensor_lines
    return {
        "usable": not blocking,
        "line": "; ".join(reasons) if blocking else None,
        "reasons": reasons,
        "joint_motion_deg": None if motion is None else round(motion, 4),
        "still_deg": still_deg,
        "sensors_usable": live,
    }


def cannot_train_line(where: str, u: dict[str, Any]) -> str | None:
    """The one warning line for an unusable log or dataset, None when it is usable."""
    if u.get("usable", True) or not u.get("line"):
        return None
    return f"{where}: cannot train a model on it: {u['line']}"
