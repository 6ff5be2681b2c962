"""Measuring the ground truth against a simulated log's truth, and the robot's old method beside it.

For simulated logs only (they carry ``/sim/truth`` and ``/sim/tracker_truth``). Used by the tests
and ``tests/benchmarks/bench_align.py`` so that every accuracy claim is a measured figure:

* ``floor`` — the error the simulated tracker noise alone implies: the median geodesic angle
  between the logged relative tracker orientation and its noise-free truth, over valid polls.
* ``ours`` — the dataset's ground truth (``gt_valid`` rows) against the true joint orientation
  at the reading's physical instant.
* ``nearest_receive_time`` — the robot repository's method: for each magnetic reading, the
  tracker poll whose *receive* time is nearest to the reading's receive time, through our
  mounting rotations (so only the synchronisation differs) and, as the robot did it, with no
  mounting calibration at all (the relative tracker orientation taken as the joint's).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import (
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRACKER_TRUTH,
    TOPIC_SIM_TRUTH,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    read_log,
)
from joint_calib.errors import LogError

from .calibration_model import CalibrationEntry
from .dataset import arrays_from_frames


def _stats(err_deg: np.ndarray) -> dict[str, float]:
    err_deg = err_deg[np.isfinite(err_deg)]
    if len(err_deg) == 0:
        return {
            "median_deg": float("nan"),
            "p99_deg": float("nan"),
            "mean_deg": float("nan"),
            "n": 0,
        }
    return {
        "median_deg": float(np.median(err_deg)),
        "p99_deg": float(np.percentile(err_deg, 99)),
        "mean_deg": float(np.mean(err_deg)),
        "max_deg": float(np.max(err_deg)),
        "n": int(len(err_deg)),
    }


def compare_with_sim_truth(
    log_path: str | Path, frames: pd.DataFrame, entry: CalibrationEntry
) -> dict[str, Any]:
    """Errors of one log's dataset rows against the simulator's truth (see the module docstring).

    ``frames`` are the dataset rows of this log (any split), ``entry`` its calibration entry.
    """
    log = read_log(
        log_path,
        topics=[
            TOPIC_MAGNETIC,
            TOPIC_SIM_TRUTH,
            TOPIC_SIM_TRACKER_TRUTH,
            TOPIC_TRACKER_RELATIVE,
            TOPIC_TRACKER_STATE,
        ],
    )
    if TOPIC_SIM_TRUTH not in log.streams:
        raise LogError(
            "not a simulated log (no /sim/truth); nothing to compare with", path=log_path
        )
    sim, mag = log.streams[TOPIC_SIM_TRUTH], log.streams[TOPIC_MAGNETIC]
    meta = log.meta_json("sim_truth") or {}
    euler = meta.get("euler", "xyz")
    offset = int(round(entry.clock.offset_ns))
    rows = arrays_from_frames(frames)
    # dataset row -> truth row: time_ns = publish - offset
    pub = rows.time_ns + offset
    i = np.searchsorted(sim.publish_time_ns, pub)
    i = np.clip(i, 0, len(sim) - 1)
    matched = sim.publish_time_ns[i] == pub
    q_true = Rotation.from_quat(sim["quat"][i])
    ours = np.degrees((Rotation.from_quat(rows.quat).inv() * q_true).magnitude())
    valid = rows.gt_valid & matched
    out: dict[str, Any] = {
        "ours": _stats(ours[valid]),
        "gt_valid_percent": 100 * float(valid.mean()),
    }
    out["ours_angles_rmse_deg"] = np.degrees(
        np.sqrt(np.mean((rows.q[valid] - sim["q"][i][valid]) ** 2, axis=0))
    ).tolist()

    # floor: logged relative orientation vs its noise-free truth, valid polls
    rel, st, tt = (
        log.streams[TOPIC_TRACKER_RELATIVE],
        log.streams[TOPIC_TRACKER_STATE],
        log.streams[TOPIC_SIM_TRACKER_TRUTH],
    )
    j = np.clip(np.searchsorted(tt.publish_time_ns, rel.publish_time_ns), 0, len(tt) - 1)
    same = tt.publish_time_ns[j] == rel.publish_time_ns
    ok = same & st["relative_valid"][: len(rel)] & (tt["injected"][j] == 0).all(axis=1)
    noise = np.degrees(
        (
            Rotation.from_quat(tt["relative_quat"][j]).inv() * Rotation.from_quat(rel["quat"])
        ).magnitude()
    )
    out["floor"] = _stats(noise[ok])
    out["floor_median_deg"] = out["floor"]["median_deg"]
    out["ratio_to_floor"] = (
        out["ours"]["median_deg"] / out["floor_median_deg"]
        if out["floor_median_deg"]
        else float("nan")
    )

    # the robot's method: nearest tracker poll by receive time
    m = entry.mounting
    if m is None:
        raise ValueError(f"the calibration entry of {entry.log.path} has no mounting")
    x, y = Rotation.from_quat(m.mount_base_quat), Rotation.from_quat(m.mount_moving_quat)
    order = np.argsort(mag.publish_time_ns, kind="stable")
    mp = mag.publish_time_ns[order]
    at = np.clip(np.searchsorted(mp, pub), 0, len(mp) - 1)
    has = mp[at] == pub
    recv = mag.log_time_ns[order][at]  # the reading's receive time
    k = np.clip(np.searchsorted(rel.log_time_ns, recv), 1, len(rel) - 1)
    k = np.where(
        np.abs(rel.log_time_ns[k - 1] - recv) <= np.abs(rel.log_time_ns[k] - recv), k - 1, k
    )
    nn_ok = has & matched & st["relative_valid"][k]
    r_nn = Rotation.from_quat(rel["quat"][k])
    nn_cal = np.degrees(((x.inv() * r_nn * y.inv()).inv() * q_true).magnitude())
    nn_raw = np.degrees((r_nn.inv() * q_true).magnitude())
    out["nearest_receive_time_with_our_mounting"] = _stats(nn_cal[nn_ok])
    out["nearest_receive_time_no_mounting"] = _stats(nn_raw[nn_ok])
    out["euler"] = euler
    return out


def fault_figures(
    path: str | Path, readings: Any | None = None, *, dead_sensors: tuple[int, ...] = ()
) -> dict[str, Any]:
    """How the cleaning's flags of a simulated log compare with the faults the simulator injected.

    Per fault kind (spike, frozen, error value, and a dead sensor where the simulator has them):
    the share of all sensor readings injected and flagged as that kind (percent), the recall (the
    share of injected readings flagged at all) and, over readings with nothing injected, the share
    flagged (false flags). ``dead_sensors`` are sensors whose readings were zeroed after the
    simulation (a dead sensor made from a log that has none): their readings count as dead only.
    """
    from joint_calib.collect import log_format as lf

    from .health import FLAG_ERROR_VALUE, FLAG_FROZEN, FLAG_MISSING, FLAG_SPIKE
    from .readings import read_readings

    r = readings if readings is not None else read_readings(path)
    sim = read_log(path, topics=[TOPIC_SIM_TRUTH])
    if TOPIC_SIM_TRUTH not in sim.streams:
        raise LogError("not a simulated log (no /sim/truth); nothing to compare with", path=path)
    truth = sim.streams[TOPIC_SIM_TRUTH]
    order = np.argsort(truth.publish_time_ns, kind="stable")
    t = truth.publish_time_ns[order]
    i = np.clip(np.searchsorted(t, r.t_ns), 0, len(t) - 1)
    matched = t[i] == r.t_ns
    injected = np.asarray(truth["injected"])[order][i][matched]
    flags = r.flags.flags[matched]
    kinds = [
        ("spike", lf.INJECT_SPIKE, FLAG_SPIKE),
        ("frozen", lf.INJECT_FROZEN, FLAG_FROZEN),
        ("error_value", lf.INJECT_ERROR_VALUE, FLAG_ERROR_VALUE),
    ]
    dead_bit = getattr(lf, "INJECT_DEAD", 1 << 4)
    if hasattr(lf, "INJECT_DEAD") or dead_sensors:
        kinds.append(("dead", dead_bit, FLAG_MISSING))
    for k in dead_sensors:
        injected[:, k] = dead_bit
    out: dict[str, Any] = {"readings": int(matched.sum()), "sensors": int(flags.shape[1])}
    for name, bit, flag in kinds:
        inj = (injected & bit) != 0
        out[name] = {
            "injected_percent": 100 * float(inj.mean()),
            "flagged_percent": 100 * float(((flags & flag) != 0).mean()),
            "recall": float((flags[inj] != 0).mean()) if inj.any() else None,
            "recall_as_kind": float(((flags[inj] & flag) != 0).mean()) if inj.any() else None,
        }
    clean = injected == 0
    out["false_flag_percent"] = 100 * float((flags[clean] != 0).mean()) if clean.any() else 0.0
    out["flagged_percent"] = 100 * float((flags != 0).mean())
    return out
