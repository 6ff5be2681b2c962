"""``calibration.json``: clock offset, tracker mountings and robot response per log, and combined.

The file is versioned and self-describing: every estimate carries its uncertainty or residual,
the method that produced it and the software version; ``align`` embeds it in the dataset's
``meta/info.json``. Simulated logs also get a ``truth_check`` (the estimate against the
simulator's injected values), clearly labelled, so the accuracy of a calibration is a measured
figure.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from joint_calib.errors import LogError, UserError, validation_line
from joint_calib.files import dumps_json, load_json, write_text_atomic
from joint_calib.rotations import compose
from joint_calib.versions import Raw, migrate

from .calibration_model import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MIGRATIONS,
    READS_VERSIONS,
    Calibration,
    CalibrationEntry,
    ClockEntry,
    Combined,
    Frame,
    GivenCalibration,
    JointRef,
    LogRef,
    Mounting,
    MountingCheck,
    MountingPair,
    OwnFigures,
    Reference,
    RobotResponse,
    TruthCheck,
    plain,
)
from .mounting import ERROR_KNOT_S, calibrate_mounting

if TYPE_CHECKING:
    from .logs import LogData

MIN_CORRELATION = 0.2
"""Below this normalised motion-energy correlation the clock offset is suspect
(simulated logs: ~0.6-0.8)."""

CONVENTIONS = {
    "time": (
        "int64 ns since the Unix epoch; tracker_to_magnetic_offset_ns: a magnetic reading with "
        "publish time p shows the physical instant of the tracker poll stamped p - offset"
    ),
    "frames": (
        "R_rel = R_base_tracker^-1 · R_moving_tracker = X · R(q) · Y; X = mount_base_quat (base "
        "tracker -> joint base frame), Y = mount_moving_quat (moving link -> moving tracker); "
        "quaternions (x, y, z, w)"
    ),
    "robot_response": (
        "q(t) = first-order lag tau_s of the zero-order-hold targets delayed by delay_s (target "
        "publish time -> tracker stamp, includes the tracker latency) "
        "+ slowly varying tracking error"
    ),
}


class CalibrationError(UserError):
    """A calibration file is missing, malformed or of another version."""


def _rot_err_deg(a: list[float], b: list[float]) -> float:
    return float(np.degrees((Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude()))


def known_clock_offset(log: Any) -> tuple[float, str] | None:
    """A clock offset an imported log states (its import record's owner reads it); ``None``
    where the log states none."""
    if "import" not in log.metadata:  # a recorded log: no importer module loaded for it
        return None
    from joint_calib.collect.importers.record import stated_clock_offset

    return stated_clock_offset(log)


def calibrate_log(
    data: LogData,
    euler: str,
    *,
    mounting: MountingPair | None = None,
    reuse_mounting: bool = False,
    error_knot_s: float | None = ERROR_KNOT_S,
    given: Calibration | None = None,
    trust_given: bool = False,
    threads: int = 1,
) -> CalibrationEntry:
    """Calibrate one log (``threads``: how many cores it may use).

    ``mounting`` (X, Y from another calibration) is used when the log cannot determine its own
    (no targets), or always with ``reuse_mounting`` (then only the clock is estimated); it is then
    checked against this log (:mod:`~joint_calib.calibrate.check`, using the figures the
    calibration ``given`` recorded about its own log): a clear mismatch is refused in one line
    (a warning with ``trust_given``), a moderate one warned about.
    """
    # the computing modules only where a log is calibrated: viz and info read a calibration's
    # mounting through this module and need none of them
    from .check import own_figures, tracker_residual

    truth = data.truth
    warnings: list[str] = list(data.warnings)
    log = LogRef(
        path=str(data.path),
        sha256=data.sha256,
        duration_s=round(data.duration_s, 3),
        complete=data.log.recovery.complete,
        recovered_fraction=round(data.log.recovery.fraction, 4),
    )
    source_frame = log_truth_frame(data)
    clock_warnings: list[str] = []
    mounting_warnings: list[str] = []
    from_field = (
        truth.kind != "joint_orientation"
        and source_frame != "joint"
        and data.target_t_ns is None
        and mounting is None
    )
    if from_field:
        # No targets: the field finds the mounting, at the readings' times (clock first).
        clock_entry, clock_s = _timed(_clock_entry, data, clock_warnings)
        (mounted, response), mounting_s = _timed(
            _field_mounting_entry, data, clock_entry, mounting_warnings
        )
        residual = None
    else:
        # The clock and the mountings are independent (trackers against the magnetic readings,
        # trackers against the targets); with a core to spare they run side by side (numpy and
        # BLAS release the interpreter in their heavy parts).
        with ThreadPoolExecutor(max_workers=1) if threads > 1 else nullcontext() as pool:
            clock = pool.submit(_timed, _clock_entry, data, clock_warnings) if pool else None
            (mounted, response), mounting_s = _timed(
                _mounting_entry,
                data,
                euler,
                mounting,
                reuse_mounting,
                error_knot_s,
                mounting_warnings,
                source_frame,
            )
            # the part of the log's own figures that needs no clock (while the clock still runs)
            own = mounted.source is None
            residual = tracker_residual(data, mounted, response, euler) if own else None
            clock_entry, clock_s = (
                clock.result() if clock else _timed(_clock_entry, data, clock_warnings)
            )
    t_checks = time.perf_counter()
    frame, frame_note = _written_frame(source_frame, mounted)
    entry = CalibrationEntry(
        log=log,
        ground_truth_source=truth.kind,
        source_frame=source_frame,
        frame=frame,
        frame_note=frame_note,
        clock=clock_entry,
        mounting=mounted,
    )
    if response is not None:
        entry.robot_response = response
    warnings += clock_warnings + mounting_warnings
    limits = _limits(data)
    if mounted.given is not None or mounted.source is not None:
        _check_given(data, entry, given, euler, limits, trust_given, warnings, residual)
    else:
        entry.checks = own_figures(data, entry, euler, limits, GT_MAX_GAP_PERIODS, residual)
    entry.health = _json_object(data.health())
    entry.timings_s = {
        "clock": round(clock_s, 3),
        "mounting": round(mounting_s, 3),
        "checks": round(time.perf_counter() - t_checks, 3),
    }
    entry.warnings = warnings
    check = truth_check(data, entry)
    if check:
        entry.truth_check = check
    return entry


def _json_object(value: object) -> Raw:
    out = plain(value)
    assert isinstance(out, dict)
    return out


_R = TypeVar("_R")


def _timed(fn: Callable[..., _R], *args: Any) -> tuple[_R, float]:
    """``fn(*args)`` and the seconds it took."""
    t = time.perf_counter()
    return fn(*args), time.perf_counter() - t


GT_MAX_GAP_PERIODS = 3.5
"""Ground truth is interpolated between valid polls at most this many tracker periods apart."""


def _limits(data: LogData) -> Any:
    try:
        return data.log.rig.limits
    except Exception:  # noqa: BLE001 - a foreign log's rig may be absent or invalid: no limits
        return None


def _clock_entry(data: LogData, warnings: list[str]) -> ClockEntry:
    """The tracker → magnetic clock offset: known from the log, else estimated from the data."""
    truth = data.truth
    known = known_clock_offset(data.log)
    if known is not None:
        warnings.append(
            f"{data.path}: clock offset known from the log: {known[0] / 1e6:g} ms ({known[1]}); "
            "not estimated"
        )
        return ClockEntry(
            offset_ns=known[0],
            uncertainty_ns=0.0,
            method="known from the log (import metadata); not estimated",
            known=True,
            note=known[1],
        )
    t_ok, q_ok = truth.t_ns[truth.valid], truth.quat[truth.valid]
    if len(t_ok) < 100:
        raise LogError(
            f"only {len(t_ok)} valid ground-truth samples ({truth.health.get('source')}); "
            "need trackers that were tracking",
            path=data.path,
        )
    from .clock import estimate_clock_offset

    try:
        est = estimate_clock_offset(t_ok, q_ok, data.mag_t_ns, data.field_mT, data.flags.ok)
        clock = ClockEntry.model_validate(plain(est.to_dict()))
    except ValueError as exc:
        if truth.kind != "joint_orientation":
            raise LogError(
                f"cannot estimate the tracker/magnetic clock offset ({exc}); "
                "the joint must move during the log",
                path=data.path,
            ) from None
        clock = ClockEntry(offset_ns=0.0, uncertainty_ns=None, method="assumed zero", note=None)
        warnings.append(
            f"{data.path}: the motion does not determine the clock offset of "
            f"{truth.health.get('source')} ({exc}); assumed zero"
        )
    peak = clock.coarse_peak
    if peak is not None and peak < MIN_CORRELATION:
        warnings.append(
            f"{data.path}: the motion-energy correlation between the streams is weak (peak "
            f"{peak:.2f} < {MIN_CORRELATION}); "
            "the clock offset may be wrong — record a session with more motion"
        )
    if clock.note:
        warnings.append(f"{data.path}: clock: {clock.note}")
    return clock


IDENTITY = [0.0, 0.0, 0.0, 1.0]


def _mounting_entry(
    data: LogData,
    euler: str,
    mounting: MountingPair | None,
    reuse_mounting: bool,
    error_knot_s: float | None,
    warnings: list[str],
    source_frame: str | None = None,
) -> tuple[Mounting, RobotResponse | None]:
    """``mounting`` (and ``robot_response``) of the entry: skipped, reused or estimated."""
    truth = data.truth
    if truth.kind != "joint_orientation" and source_frame == "joint":
        # trackers whose pose the import was told is the joint's ([truth] frame = "joint")
        warnings.append(
            f"{data.path}: ground truth stated in the joint's frame; mounting calibration skipped"
        )
        return Mounting(
            skipped="the import states the ground truth is in the joint's frame",
            mount_base_quat=IDENTITY,
            mount_moving_quat=IDENTITY,
        ), None
    if truth.kind == "joint_orientation":
        warnings.append(
            f"{data.path}: ground truth from /joint/orientation; mounting calibration skipped"
        )
        skipped = Mounting(
            skipped=(
                "the log carries /joint/orientation (ground truth already in the joint "
                "frame); no mounting calibration needed"
            ),
            mount_base_quat=IDENTITY,
            mount_moving_quat=IDENTITY,
        )
        return skipped, None
    if data.target_t_ns is None or (reuse_mounting and mounting is not None):
        assert mounting is not None  # checked by the caller
        reused = Mounting(
            mount_base_quat=mounting.mount_base_quat,
            mount_moving_quat=mounting.mount_moving_quat,
            source="from the given calibration"
            + (" (this log has no targets)" if data.target_t_ns is None else ""),
        )
        return reused, None
    t_ok, q_ok = truth.t_ns[truth.valid], truth.quat[truth.valid]
    assert data.target_q is not None  # read with the targets' times
    try:
        est = calibrate_mounting(
            t_ok, q_ok, data.target_t_ns, data.target_q, euler, error_knot_s=error_knot_s
        )
    except ValueError as exc:
        raise LogError(f"mounting calibration failed ({exc})", path=data.path) from None
    m = _json_object(est.to_dict())
    estimated = Mounting.model_validate({k: m[k] for k in MOUNTING_KEYS})
    estimated.identified_by = "targets"
    response = RobotResponse(
        delay_s=est.delay_s,
        delay_std_s=est.delay_std_s,
        tau_s=est.tau_s,
        tau_std_s=est.tau_std_s,
        effective_lag_s=est.delay_s + est.tau_s,
    )
    warnings += [f"{data.path}: {w}" for w in est.warnings]
    if mounting is not None:
        estimated.given = mounting.pair()
    return estimated, response


MOUNTING_KEYS = (
    "mount_base_quat",
    "mount_moving_quat",
    "mount_base_std_deg",
    "mount_moving_std_deg",
    "residual_rms_deg",
    "residual_median_deg",
    "residual_p95_deg",
    "tracking_error_rms_deg",
    "samples",
    "outlier_percent",
    "sensitivity",
    "angle_span_rad",
    "method",
    "closed_form",
)


def log_truth_frame(data: LogData) -> Frame | None:
    """The frame a log's ground truth comes in: what its import record states (an older
    record's as it was treated); a recorded log's trackers are relative poses, its joint topic
    the joint's."""
    if "import" in data.log.metadata:
        from joint_calib.collect.importers.record import ground_truth_frame

        frame, _ = ground_truth_frame(data.log)
        if frame in ("joint", "tracker-world", "tracker-relative"):
            return frame  # type: ignore[return-value]
    return "joint" if data.truth.kind == "joint_orientation" else "tracker-relative"


def _written_frame(source_frame: Frame | None, mounted: Mounting) -> tuple[Frame | None, str]:
    """The frame align writes the ground truth in, and why."""
    if source_frame == "joint":
        return "joint", "the ground truth comes in the joint's frame"
    if mounted.identified_by == "field":
        return "joint", "mounting rotations identified from the field on the nominal layout"
    if mounted.identified_by == "targets":
        return "joint", "mounting rotations identified from the commanded targets"
    if mounted.source is not None:
        return "joint", f"mounting rotations {mounted.source}"
    return source_frame, (
        f"the mounting rotations could not be identified ({mounted.skipped}); the ground truth "
        f"stays in the tracker's frame ({source_frame}), not the joint's"
    )


def _field_mounting_entry(
    data: LogData, clock: ClockEntry, warnings: list[str]
) -> tuple[Mounting, RobotResponse | None]:
    """The mounting from the field on the rig's nominal layout (no targets); where it cannot be
    identified (no layout, or one the readings do not fit), identity, saying why."""
    from .interp import nominal_period_ns, slerp
    from .mounting import calibrate_mounting_from_field

    def kept(why: str, fit: Raw | None = None) -> tuple[Mounting, None]:
        warnings.append(
            f"{data.path}: the mounting rotations cannot be identified ({why}); the ground truth "
            "stays in the tracker's frame, not the joint's"
        )
        out = Mounting(skipped=why, mount_base_quat=IDENTITY, mount_moving_quat=IDENTITY)
        if fit is not None:
            out.field_fit = fit
        return out, None

    try:
        rig = data.log.rig
    except UserError:
        rig = None
    if rig is None or rig.sim is None:
        return kept(
            "the log has no commanded targets and its rig no nominal layout ([[sim.magnets]], "
            "[[sim.sensors]]); import or align with a rig that has one (--rig)"
        )
    from joint_calib.field import Geometry

    truth = data.truth
    quat, ok_gt = slerp(
        truth.t_ns[truth.valid],
        truth.quat[truth.valid],
        data.mag_t_ns - int(round(clock.offset_ns)),
        GT_MAX_GAP_PERIODS * nominal_period_ns(truth.t_ns),
    )
    ok = np.asarray(data.readings.ok, bool) & ok_gt[:, None]
    step = float(rig.magnetic.lsb_mT)  # the step in the readout mode
    try:
        est = calibrate_mounting_from_field(
            quat,
            data.field_mT,
            ok,
            Geometry.from_rig(rig),
            bounds=rig.limits.bounds(),
            noise_floor_mT=step / np.sqrt(12),
        )
    except ValueError as exc:
        return kept(f"the field fit failed: {exc}")
    fit = _json_object({k: v for k, v in est.to_dict().items() if "quat" not in k})
    if not est.identified:
        return kept("; ".join(est.warnings), fit)
    warnings += [f"{data.path}: {w}" for w in est.warnings]
    return Mounting(
        mount_base_quat=est.mount_base_quat,
        mount_moving_quat=est.mount_moving_quat,
        mount_base_std_deg=est.mount_base_std_deg,
        mount_moving_std_deg=est.mount_moving_std_deg,
        samples=est.samples,
        method=est.method,
        identified_by="field",
        field_fit=fit,
    ), None


def _check_given(
    data: LogData,
    entry: CalibrationEntry,
    given: Calibration | None,
    euler: str,
    limits: Any,
    trust: bool,
    warnings: list[str],
    residual: float | None,
) -> None:
    """Check a mounting from another calibration against this log; refuse or warn
    (``residual``: :func:`~.check.tracker_residual` where the mounting was estimated here)."""
    from .check import check_mounting, own_figures

    assert entry.mounting is not None
    if entry.mounting.source is None:  # estimated here (the given one was only a hint)
        entry.checks = own_figures(data, entry, euler, limits, GT_MAX_GAP_PERIODS, residual)
        return
    reference = reference_figures(given) if given else Reference()
    result = check_mounting(data, entry, reference, euler, limits, GT_MAX_GAP_PERIODS)
    entry.mounting_check = result
    if result.verdict == "ok":
        return
    why = "; ".join(result.reasons)
    if result.verdict == "refuse" and not trust:
        raise CalibrationError(
            f"the given calibration does not fit this log ({why}): the trackers were probably "
            "mounted differently; calibrate this log itself (leave out --calibration), or pass "
            "--trust-calibration to use it anyway",
            path=data.path,
        )
    warnings.append(f"{data.path}: the given calibration fits this log poorly ({why})")


def reference_figures(cal: Calibration) -> Reference:
    """What a calibration recorded about its own logs, to check its mounting elsewhere: the first
    estimated entry's field model, the largest residual and share outside the limits (the most
    lenient), and its robot response. A version-1 file recorded no checks: its residual is taken
    from the mounting fit (p95 plus the tracking error), and the rest is not checked."""
    est = [e for e in cal.logs if e.robot_response is not None and e.mounting is not None]
    if not est:
        return Reference()
    checks: list[OwnFigures] = []
    for e in est:
        if e.checks is not None:
            checks.append(e.checks)
        else:
            assert e.mounting is not None
            m = e.mounting
            fallback = None
            if m.residual_p95_deg is not None:
                fallback = float(m.residual_p95_deg) + max(m.tracking_error_rms_deg or [0])
            checks.append(OwnFigures(raw_residual_median_deg=fallback))

    def most(values: list[float | None]) -> float | None:
        vals = [v for v in values if v is not None]
        return max(vals) if vals else None

    return Reference(
        field_model=next((c.field_model for c in checks if c.field_model), None),
        outside_limits_percent=most([c.outside_limits_percent for c in checks]),
        raw_residual_median_deg=most([c.raw_residual_median_deg for c in checks]),
        robot_response=est[0].robot_response,
    )


def truth_check(data: LogData, entry: CalibrationEntry) -> TruthCheck | None:
    """For simulated logs: the estimates against what the simulator injected."""
    sim = data.log.meta_json("sim_truth")
    if not sim:
        return None
    out = TruthCheck(note="simulated log: estimates compared with the simulator's injected values")
    if "tracker_to_magnetic_offset_ns" in sim:
        out.clock_offset_error_ms = (
            entry.clock.offset_ns - sim["tracker_to_magnetic_offset_ns"]
        ) / 1e6
        out.true_clock_offset_ns = sim["tracker_to_magnetic_offset_ns"]
    mnt = entry.mounting
    if mnt is not None and mnt.skipped is None and "mount_base_quat" in sim:
        out.mount_base_error_deg = _rot_err_deg(mnt.mount_base_quat, sim["mount_base_quat"])
        out.mount_moving_error_deg = _rot_err_deg(mnt.mount_moving_quat, sim["mount_moving_quat"])
    rr, robot = entry.robot_response, sim.get("robot", {})
    if rr and "delay_s" in robot:
        true_delay = robot["delay_s"] + sim.get("tracker_latency_ns", 0) / 1e9
        out.delay_error_s = rr.delay_s - true_delay
        out.tau_error_s = rr.tau_s - robot.get("lag_s", 0.0)
    return out


def combine(entries: Sequence[CalibrationEntry]) -> Combined:
    """Precision-weighted mean of the logs' mounting rotations, with a consistency check."""
    est = [e.mounting for e in entries if e.mounting is not None and e.mounting.estimated]
    out = Combined(logs=len(entries), mounting_logs=len(est))
    if not est:
        return out
    consistent = True
    spreads: list[float] = []
    for key in ("mount_base", "mount_moving"):
        rots = Rotation.from_quat([getattr(m, f"{key}_quat") for m in est])
        var = np.array([np.mean(np.square(getattr(m, f"{key}_std_deg"))) for m in est])
        w = 1.0 / np.maximum(var, 1e-12)
        mean = Rotation.from_matrix(np.einsum("i,ijk->jk", w / w.sum(), rots.as_matrix()))
        dev = np.degrees(compose(mean.inv(), rots).magnitude())
        tol = np.maximum(0.1, 5 * np.sqrt(var))
        consistent &= bool(np.all(dev <= tol))
        setattr(out, f"{key}_quat", mean.as_quat().tolist())
        setattr(out, f"{key}_std_deg", float(np.sqrt(1.0 / w.sum())))
        setattr(out, f"{key}_spread_deg", float(dev.max()))
        spreads.append(float(dev.max()))
    out.consistent = consistent
    out.method = "precision-weighted chordal mean of the per-log estimates"
    if not consistent and len(est) > 1:
        out.warning = (
            f"the logs' mounting rotations disagree beyond their uncertainties (spread "
            f"{max(spreads):.2f}°): "
            "they were not recorded with the same mounting; align uses each log's own estimate"
        )
    return out


def build_calibration(
    entries: list[CalibrationEntry],
    *,
    euler: str,
    joint: str,
    command: str | None = None,
    options: dict[str, float | None] | None = None,
) -> Calibration:
    from joint_calib import __version__

    combined = combine(entries)
    warnings = [w for e in entries for w in e.warnings]
    if combined.warning:
        warnings.append(combined.warning)
    return Calibration(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        software_version=__version__,
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"),
        command=command,
        joint=JointRef(name=joint, euler=euler),
        conventions=CONVENTIONS,
        options=options or {},
        logs=entries,
        combined=combined,
        warnings=warnings,
    )


def to_json(cal: Calibration) -> str:
    return dumps_json(cal.to_json_dict())


def write_calibration(path: str | Path, cal: Calibration, *, force: bool = False) -> Path:
    """Write a calibration file whole (a temporary sibling renamed into place); an existing file
    is replaced only with ``force``; a missing folder is created."""
    return write_text_atomic(path, to_json(cal), force=force)


# ---- reading ------------------------------------------------------------------------------------


def _too_new(path: Path) -> Callable[[str, object], Exception]:
    def refuse(version: str, by: object) -> Exception:
        return CalibrationError(
            f"written by calibration format version {version or '(none)'}"
            + (f" (joint-calib {by})" if by else "")
            + f"; this joint-calib reads versions {', '.join(READS_VERSIONS)}: upgrade "
            "joint-calib, or re-run this joint-calib's calibrate",
            path=path,
        )

    return refuse


def calibration_from_json(raw: object, *, path: str | Path) -> Calibration:
    """A calibration's JSON object checked, migrated and typed (one-line
    :class:`CalibrationError` naming ``path`` and the field otherwise)."""
    path = Path(path)
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_NAME:
        raise CalibrationError(
            f"format is not {FORMAT_NAME!r}; expected a file written by joint-calib calibrate",
            path=path,
        )
    raw = migrate(raw, current=FORMAT_VERSION, steps=MIGRATIONS, refuse=_too_new(path))
    logs = raw.get("logs")
    if not isinstance(logs, list) or not all(isinstance(e, dict) for e in logs):
        raise CalibrationError("has no 'logs' list; re-run joint-calib calibrate", path=path)
    for k, e in enumerate(logs):
        assert isinstance(e, dict)
        _check_offset(e, k, path)
        m = e.get("mounting")
        if m is not None and not _is_mounting(m):
            raise CalibrationError(
                f"logs[{k}].mounting: mount_base_quat/mount_moving_quat are not two unit "
                "quaternions (x, y, z, w); re-run joint-calib calibrate",
                path=path,
            )
    try:
        return Calibration.model_validate(raw)
    except ValidationError as err:
        raise CalibrationError(_one_line(err), path=path) from None


MAX_OFFSET_NS = 2**62  # a clock offset that keeps ns-since-epoch timestamps within int64


def _check_offset(entry: dict, k: int, path: Path) -> None:
    """``clock.offset_ns`` a finite number that int64 time stamps can take (NaN, inf, 1e300 or a
    string would fail deep inside align instead of here)."""
    clock = entry.get("clock")
    if not isinstance(clock, dict) or "offset_ns" not in clock:
        return  # the model says what is missing
    v = clock["offset_ns"]
    ok = isinstance(v, int | float) and not isinstance(v, bool)
    if not ok or not math.isfinite(v) or abs(v) >= MAX_OFFSET_NS:
        shown = repr(v)[:40]
        raise CalibrationError(
            f"logs[{k}].clock.offset_ns: {shown} is not a finite number of nanoseconds within "
            f"±{MAX_OFFSET_NS:.2g}; re-run joint-calib calibrate",
            path=path,
        )


def _one_line(err: ValidationError) -> str:
    return validation_line(
        err,
        unknown_key=lambda loc: (
            "unknown key (a file of another joint-calib?); re-run this joint-calib's calibrate"
        ),
    )


def read_calibration(path: str | Path) -> Calibration:
    """Read, check and migrate a calibration file (one-line :class:`CalibrationError`
    otherwise). This is the one reader of calibration files."""
    path = Path(path)
    raw = load_json(path, what="calibration file", error=CalibrationError)
    return calibration_from_json(raw, path=path)


def _is_mounting(m: Any) -> bool:
    if not isinstance(m, dict):
        return False
    try:
        x = np.asarray(m.get("mount_base_quat"), dtype=float)
        y = np.asarray(m.get("mount_moving_quat"), dtype=float)
    except (TypeError, ValueError):
        return False
    return (
        x.shape == (4,)
        and y.shape == (4,)
        and bool(np.all(np.isfinite(x)) and np.all(np.isfinite(y)))
        and abs(np.linalg.norm(x) - 1) < 1e-3
        and abs(np.linalg.norm(y) - 1) < 1e-3
    )


def find_mounting(data: Any, depth: int = 3) -> tuple[np.ndarray, np.ndarray] | None:
    """The first JSON object (breadth-first, ``depth`` levels) holding both mounting
    quaternions, each normalised; ``None`` if there is none."""
    level = [data]
    for _ in range(depth + 1):
        nxt = []
        for d in level:
            if not isinstance(d, dict):
                continue
            x, y = d.get("mount_base_quat"), d.get("mount_moving_quat")
            if x is not None and y is not None:
                try:
                    xq, yq = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
                except (TypeError, ValueError):
                    xq = yq = np.zeros(0)
                if (
                    xq.shape == (4,)
                    and yq.shape == (4,)
                    and np.all(np.isfinite(xq))
                    and np.all(np.isfinite(yq))
                    and np.linalg.norm(xq) > 0
                    and np.linalg.norm(yq) > 0
                ):
                    return xq / np.linalg.norm(xq), yq / np.linalg.norm(yq)
            nxt += [v for v in d.values() if isinstance(v, dict)]
        level = nxt
    return None


def read_mounting(path: str | Path) -> tuple[np.ndarray, np.ndarray, str]:
    """The mounting rotations ``(X, Y, what)`` from a calibration file, a dataset (its directory
    or ``meta/info.json``: the calibration it embeds) or any JSON holding ``mount_base_quat`` and
    ``mount_moving_quat`` (e.g. a mounting estimate). One line if there is none."""
    path = Path(path)
    if path.is_dir():
        path = path / "meta" / "info.json"
    data = load_json(path, what="calibration", error=CalibrationError)
    m: MountingPair | None = None
    if isinstance(data, dict) and data.get("format") == FORMAT_NAME:
        m = default_mounting(calibration_from_json(data, path=path))
        what = f"calibration {path.name}"
    elif isinstance(data, dict) and isinstance(data.get("calibration"), dict):
        # a dataset's info.json
        m = default_mounting(calibration_from_json(data["calibration"], path=path))
        what = f"the calibration of dataset {path.parent.parent.name}"
    else:
        what = f"calibration {path.name}"
    found = find_mounting(m.to_json_dict() if m is not None else data)
    if found is None:
        raise CalibrationError(
            "calibration has no mount_base_quat/mount_moving_quat (x, y, z, w); "
            "pass the file joint-calib calibrate wrote",
            path=path,
        )
    return found[0], found[1], what


def entry_for(cal: Calibration, sha256: str) -> CalibrationEntry | None:
    """The calibration entry of a log (matched by content hash), if the file has one."""
    return next((e for e in cal.logs if e.log.sha256 == sha256), None)


def default_mounting(cal: Calibration) -> MountingPair | None:
    """The mounting to reuse for logs the file does not cover: the combined
    one, else the only one."""
    combined = cal.combined.pair()
    if combined is not None:
        return combined
    for e in cal.logs:
        if e.mounting is not None and e.mounting.skipped is None:
            return e.mounting.pair()
    return None


def clock_offsets_ns(cal: Calibration) -> list[float]:
    """Every log's clock offset (ns), in the file's order."""
    return [e.clock.offset_ns for e in cal.logs]


__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Calibration",
    "CalibrationEntry",
    "ClockEntry",
    "Combined",
    "GivenCalibration",
    "JointRef",
    "LogRef",
    "Mounting",
    "MountingCheck",
    "MountingPair",
    "OwnFigures",
    "Reference",
    "RobotResponse",
    "TruthCheck",
]
