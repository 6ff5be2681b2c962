"""The live error against the trackers, through a calibration (``--calibration``).

The trackers' relative orientation is mapped to the joint by the calibration's mountings
(``R(q) = X⁻¹ · R_rel · Y⁻¹``) and interpolated (SLERP, never across a gap of more than 3.5 poll
periods) at each estimate's sample time shifted by the calibration's clock offset (the median of
its logs'). That offset holds for a session only as long as the sensor clock keeps its offset to
the host between sessions, so this is the status line's figure; ``--report`` calibrates the
session's own log for its accuracy table.
"""

from __future__ import annotations

import threading
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import TRACKING_RUNNING_OK, TrackerBatch
from joint_calib.errors import UserError
from joint_calib.rotations import relative_rotation

from .loop import LiveEstimate

MAX_GAP_POLLS = 3.5
KEEP_POLLS = 2048


class TrackerReference:
    def __init__(self, mount_base: np.ndarray, mount_moving: np.ndarray, offset_ns: int):
        self.x_inv = Rotation.from_quat(mount_base).inv()
        self.y_inv = Rotation.from_quat(mount_moving).inv()
        self.offset_ns = int(offset_ns)
        self._lock = threading.Lock()
        self._polls: deque[tuple[int, np.ndarray, bool]] = deque(maxlen=KEEP_POLLS)
        self._pending: deque[tuple[int, np.ndarray]] = deque(maxlen=4096)
        self.errors_deg: deque[float] = deque(maxlen=1024)  # the latest, for the status line
        self.all_errors: list[float] = []

    @classmethod
    def from_file(cls, path: Path) -> TrackerReference:
        from joint_calib.calibrate.calibration import (
            clock_offsets_ns,
            default_mounting,
            read_calibration,
        )

        cal = read_calibration(path)
        m = default_mounting(cal)
        offsets = clock_offsets_ns(cal)
        if m is None or not offsets:
            raise UserError(
                "--calibration: holds no mounting and clock offset; pass the file joint-calib "
                "calibrate wrote for this joint",
                path=path,
            )
        return cls(
            np.asarray(m.mount_base_quat),
            np.asarray(m.mount_moving_quat),
            int(np.median(offsets)),
        )

    # -- from the joint's threads
    def add(self, item: Any) -> None:
        if not isinstance(item, TrackerBatch) or not len(item):
            return
        rel = relative_rotation(item.quat[:, 0], item.quat[:, 1]).reshape(-1, 4)
        ok = (item.pose_valid & (item.tracking_result == TRACKING_RUNNING_OK)).all(axis=1)
        with self._lock:
            for t, q, v in zip(item.publish_time_ns.tolist(), rel, ok.tolist(), strict=True):
                self._polls.append((t, q, v))

    def add_estimate(self, est: LiveEstimate) -> None:
        if est.valid and est.quat is not None:
            with self._lock:
                self._pending.append((est.sample_ns - self.offset_ns, est.quat))

    # -- from the main thread
    def update(self) -> None:
        """Score the estimates whose instant the trackers have passed."""
        with self._lock:
            if len(self._polls) < 2 or not self._pending:
                return
            t_last = self._polls[-1][0]
            ready = []
            while self._pending and self._pending[0][0] <= t_last:
                ready.append(self._pending.popleft())
            polls = list(self._polls)
        if not ready:
            return
        from joint_calib.calibrate.interp import slerp

        tp = np.array([p[0] for p in polls], np.int64)
        good = np.array([p[2] for p in polls])
        qp = np.array([p[1] for p in polls])[good]
        tp = tp[good]
        if len(tp) < 2:
            return
        period = float(np.median(np.diff(tp)))
        t = np.array([r[0] for r in ready], np.int64)
        rel, ok = slerp(tp, qp, t, MAX_GAP_POLLS * period)
        if not ok.any():
            return
        joint = self.x_inv * Rotation.from_quat(rel[ok]) * self.y_inv
        est = Rotation.from_quat(np.array([r[1] for r in ready])[ok])
        err = np.degrees((est.inv() * joint).magnitude())
        self.errors_deg.extend(err.tolist())
        self.all_errors.extend(err.tolist())

    def recent_median(self, n: int = 130) -> float:
        e = list(self.errors_deg)[-n:]
        return float(np.median(e)) if e else float("nan")
