"""What a session did: per joint readings, estimates, latency, faults, and accuracy.

Accuracy is ``evaluate``'s figures (:func:`joint_calib.train.metrics.accuracy`: the paper's MSE
over the Euler angles, RMSE in degrees, the geodesic error) of the published estimates against

* the simulator's truth at each reading (simulated rigs), and
* the trackers, after calibration (``--report`` with ``-o``): the session's own log is calibrated
  as ``joint-calib calibrate`` would (or mapped through ``--calibration``), its ground truth
  taken at each reading's sample time, exactly as ``align`` builds a dataset's.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.collect.log_format import TOPIC_SIM_TRUTH, estimate_topic, read_log
from joint_calib.rotations import quat_to_matrix
from joint_calib.train.metrics import accuracy

from .loop import SessionResult, latency_summary


def _finite(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def matched_accuracy(
    est_t: np.ndarray,
    est_quat: np.ndarray,
    ref_t: np.ndarray,
    ref_quat: np.ndarray,
    ref_q: np.ndarray,
    ref_valid: np.ndarray,
    euler: str,
) -> dict[str, Any]:
    """``accuracy`` of the valid estimates whose stamp has a valid reference at the same
    sample time."""
    ok = np.isfinite(est_quat).all(axis=1)
    order = np.argsort(ref_t, kind="stable")
    rt = ref_t[order]
    k = np.clip(np.searchsorted(rt, est_t), 0, max(len(rt) - 1, 0))
    if not len(rt):
        return {"frames": 0}
    hit = ok & (rt[k] == est_t)
    idx = order[k[hit]]
    good = ref_valid[idx]
    idx = idx[good]
    est = est_quat[hit][good]
    if not len(idx):
        return {"frames": 0}
    return accuracy(quat_to_matrix(est), quat_to_matrix(ref_quat[idx]), ref_q[idx], euler)


def log_accuracy(path: Path, joint: str, euler: str, calibration: Path | None) -> dict[str, Any]:
    """Accuracy of a session log's estimates: against the simulator's truth when the log has
    it, and against the calibrated trackers when it has trackers."""
    out: dict[str, Any] = {}
    topic = estimate_topic(joint)
    log = read_log(path, topics=[topic, TOPIC_SIM_TRUTH], require=[topic])
    est = log.stream(topic)
    if TOPIC_SIM_TRUTH in log.streams and len(log.streams[TOPIC_SIM_TRUTH]):
        st = log.streams[TOPIC_SIM_TRUTH]
        out["vs_simulator_truth"] = matched_accuracy(
            est.publish_time_ns,
            est["quat"],
            st.publish_time_ns,
            st["quat"],
            st["q"],
            np.ones(len(st), bool),
            euler,
        )
    out["vs_trackers"] = tracker_accuracy(path, est, euler, calibration)
    return out


def tracker_accuracy(path: Path, est: Any, euler: str, calibration: Path | None) -> dict[str, Any]:
    """Against the trackers, after calibration (the session's own, or ``calibration``'s)."""
    from joint_calib.calibrate.align import ground_truth
    from joint_calib.calibrate.calibration import (
        calibrate_log,
        default_mounting,
        entry_for,
        read_calibration,
    )
    from joint_calib.calibrate.logs import load_log_data
    from joint_calib.errors import UserError

    try:
        data = load_log_data(path)
        if calibration is not None:
            cal = read_calibration(calibration)
            entry = entry_for(cal, data.sha256) or calibrate_log(
                data, euler, mounting=default_mounting(cal), reuse_mounting=True
            )
            source = f"calibration {calibration}"
        else:
            entry = calibrate_log(data, euler)
            source = "this session's own calibration"
        gt = ground_truth(data, entry, euler)
    except UserError as exc:
        return {"frames": 0, "unavailable": str(exc)}
    acc = matched_accuracy(
        est.publish_time_ns, est["quat"], data.mag_t_ns, gt["quat"], gt["q"], gt["gt_valid"], euler
    )
    acc["calibration"] = source
    return acc


def _error_figures(errors: list[float]) -> dict[str, Any] | None:
    if not errors:
        return None
    e = np.asarray(errors, float)
    return {
        "frames": len(e),
        "median": float(np.median(e)),
        "rmse": float(np.sqrt(np.mean(e**2))),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
    }


def session_summary(session: Any, result: SessionResult) -> dict[str, Any]:
    joints: dict[str, Any] = {}
    for j in session.joints:
        st = j.loop.stats
        received = getattr(j.source, "received", st.readings)
        lat = latency_summary([st])
        flagged = {
            f"s{sid}": int(n)
            for sid, n in zip(j.plan.rig.magnetic.sensor_ids, st.flagged_readings, strict=True)
        }
        entry: dict[str, Any] = {
            "model": j.kind,
            "model_dir": str(j.plan.model_dir),
            "topic": j.topic,
            "joint_names": list(j.plan.rig.robot.joint_names),
            "watchdog_s": j.loop.watchdog_s,
            "readings_received": int(received),
            "readings_estimated": int(st.readings),
            # neither estimated nor accounted for below (refused, dropped as stale)
            "readings_skipped": int(
                received - st.readings - sum(st.refused.values()) - st.stale_dropped
            ),
            # messages the source refused as malformed (counted, one event each, never guessed)
            "readings_refused": int(getattr(getattr(j.source, "source", None), "dropped", 0)),
            # every input that gave no valid estimate, by what was wrong with it
            "malformed": _malformed(j, st),
            "estimates_dropped_stale": int(st.stale_dropped),
            "estimates_published": int(st.published),
            "estimates_invalid": int(st.invalid),
            "invalid_episodes": int(st.invalid_episodes),
            # readings through the model per second (those dropped as too old included)
            "rate_hz": (st.readings + st.stale_dropped) / result.wall_s
            if result.wall_s > 0
            else 0.0,
            "latency_ms": {k: lat[k] for k in ("p50_ms", "p99_ms", "max_ms")},
            "max_gap_ms": st.max_gap_ns / 1e6,
            "flagged_readings": flagged,
            "error_vs_reference_deg": _error_figures(st.errors_deg),
            "error_vs_trackers_live_deg": _error_figures(j.reference.all_errors)
            if j.reference is not None
            else None,
            "notes": j.notes,
        }
        if j.plan.rig.magnetic.source == "sim":
            entry["reference"] = "the simulator's truth at each reading"
        path = session.log_paths.get(j.name)
        if path is not None:
            entry["log"] = str(path)
            if session.opts.report:
                entry["accuracy"] = log_accuracy(
                    path, j.name, j.plan.rig.joint.euler, j.plan.calibration
                )
        joints[j.name] = entry
    pub = session.publisher
    return _finite(
        {
            "wall_s": result.wall_s,
            "stopped_by": result.stopped_by,
            "latency_ms": latency_summary([j.loop.stats for j in session.joints]),
            # the same over the joints of each model kind (a slow kind shows as itself)
            "latency_by_model_ms": latency_by_model(session.joints),
            "published": {
                "url": session.publish_url,
                "sent": pub.sent if pub is not None else 0,
                "dropped": pub.dropped if pub is not None else 0,
                "dropped_link_not_draining": getattr(pub, "stalled", 0) if pub is not None else 0,
            },
            # frames off the links that are no rosbridge message at all, by kind
            "link_frames_dropped": _link_frames(session),
            "joints": joints,
            "notes": session.notes,
        }
    )


def latency_by_model(joints: Any) -> dict[str, dict[str, float]]:
    """Per model kind (``lstm``, ``physics``, ``mlp+physics`` …): readings, p50 / p99 / max
    latency (ms) over every reading of every joint running that kind."""
    kinds: dict[str, list[Any]] = {}
    for j in joints:
        kinds.setdefault(str(j.kind), []).append(j.loop.stats)
    return {kind: latency_summary(stats) for kind, stats in sorted(kinds.items())}


def _malformed(j: Any, st: Any) -> dict[str, int]:
    """A joint's refused inputs by kind: the source's malformed messages, the loop's refused
    stamps, readings without a usable sensor and non-finite model outputs."""
    out: dict[str, int] = {}
    source = getattr(j.source, "source", None)
    for kind, n in dict(getattr(source, "dropped_kinds", {})).items():
        out[kind] = out.get(kind, 0) + int(n)
    for kind, n in st.refused.items():
        out[kind] = out.get(kind, 0) + int(n)
    if st.no_usable_sensor:
        out["no usable sensor"] = int(st.no_usable_sensor)
    if st.model_faults:
        out["model output not finite"] = int(st.model_faults)
    return out


def _link_frames(session: Any) -> dict[str, int]:
    links = {id(sub.link): sub.link for sub in session.shared.values()}
    pub = session.publisher
    if pub is not None:
        links[id(pub.link)] = pub.link
    out: dict[str, int] = {}
    for link in links.values():
        for kind, n in dict(getattr(link, "malformed", {})).items():
            out[kind] = out.get(kind, 0) + int(n)
    foreign = sum(getattr(sub, "foreign", 0) for sub in session.shared.values())
    if foreign:
        out["another joint's id"] = int(foreign)
    return out


def _fmt(x: Any, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def summary_text(summary: dict[str, Any]) -> str:
    """The summary as a few lines per joint (what --report prints; --json prints it all)."""
    lines = [
        f"session: {summary['wall_s']:.1f} s, stopped by {summary['stopped_by']}; "
        f"latency over every reading p50 {_fmt(summary['latency_ms']['p50_ms'])} / p99 "
        f"{_fmt(summary['latency_ms']['p99_ms'])} / max {_fmt(summary['latency_ms']['max_ms'])} ms"
    ]
    for kind, lat in (summary.get("latency_by_model_ms") or {}).items():
        lines.append(
            f"  {kind}: {lat.get('readings', 0)} readings, p50 {_fmt(lat.get('p50_ms'))} / p99 "
            f"{_fmt(lat.get('p99_ms'))} / max {_fmt(lat.get('max_ms'))} ms"
        )
    pub = summary["published"]
    if pub["url"]:
        stalled = pub.get("dropped_link_not_draining", 0)
        lines.append(
            f"published to {pub['url']}: {pub['sent']} messages, {pub['dropped']} dropped"
            + (f" ({stalled} while the link did not drain)" if stalled else "")
        )
    if summary.get("link_frames_dropped"):
        lines.append(f"frames dropped off the links: {summary['link_frames_dropped']}")
    for name, j in summary["joints"].items():
        lat = j["latency_ms"]
        lines.append(
            f"{name} ({j['model']}): {j['readings_estimated']} readings at {j['rate_hz']:.1f} Hz, "
            f"{j['readings_skipped']} skipped; {j['estimates_published']} estimates, "
            f"{j['estimates_invalid']} invalid in {j['invalid_episodes']} stretches; latency "
            f"p50 {_fmt(lat['p50_ms'])} / p99 {_fmt(lat['p99_ms'])} ms; max gap "
            f"{_fmt(j['max_gap_ms'], '.0f')} ms (watchdog {j['watchdog_s'] * 1e3:.0f} ms)"
        )
        flagged = {k: v for k, v in j["flagged_readings"].items() if v}
        if flagged:
            lines.append(f"  flagged readings per sensor: {flagged}")
        if j.get("malformed"):
            lines.append(f"  inputs refused or invalid, by kind: {j['malformed']}")
        if j.get("estimates_dropped_stale"):
            lines.append(
                f"  {j['estimates_dropped_stale']} estimates dropped: their reading was older than "
                "the watchdog time when they were ready"
            )
        err = j.get("error_vs_reference_deg")
        if err:
            lines.append(
                f"  geodesic error vs {j.get('reference', 'reference')}: median "
                f"{err['median']:.3f}° rmse {err['rmse']:.3f}° p95 {err['p95']:.3f}°"
            )
        live = j.get("error_vs_trackers_live_deg")
        if live:
            lines.append(
                f"  geodesic error vs the trackers (live, through the calibration): median "
                f"{live['median']:.3f}° rmse {live['rmse']:.3f}° p95 {live['p95']:.3f}°"
            )
        for what, acc in (j.get("accuracy") or {}).items():
            if acc.get("frames"):
                g, mse = acc["geodesic_deg"], acc["mse_rad2"]["combined"]
                extra = f" ({acc['calibration']})" if "calibration" in acc else ""
                lines.append(
                    f"  {what.replace('_', ' ')}{extra}: {acc['frames']} estimates, MSE "
                    f"{mse:.3g} rad², geodesic rmse {g['rmse']:.3f}° median {g['median']:.3f}° "
                    f"p95 {g['p95']:.3f}°"
                )
            elif "unavailable" in acc:
                lines.append(f"  {what.replace('_', ' ')}: unavailable ({acc['unavailable']})")
        if "log" in j:
            lines.append(f"  log: {j['log']}")
    return "\n".join(lines)
