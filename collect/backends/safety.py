"""The last line of defence before a joint target reaches real hardware.

The trajectory generator already keeps its targets inside the rig's limits and under its speed
bound; a hardware sink checks again, itself, so that a bug upstream (or a hand-edited rig) cannot
drive the joint into its end stops. :class:`TargetGuard` clamps every target into the limits and
bounds the step from the previously sent target. Every target it had to change is reported on
/events: the first of a run of clamped targets as a ``WARNING`` with what was asked and what was
sent, the end of the run as an ``INFO`` with how many targets in a row were clamped (after a
connection gap the speed bound ramps the joint back onto the trajectory over many targets; one
line per target would bury everything else).
"""

from __future__ import annotations

import numpy as np

from joint_calib.rig import BoxLimits, PolygonLimits, Rig

from ..log_format import TargetBatch

Event = tuple[int, str, str]  # (t_ns, level, text), as Device.drain_events() returns them

SPEED_MARGIN = 1.1
"""Default sink speed bound relative to ``trajectory.max_speed``: generous enough that a valid
trajectory (and its interpolation round-off) never trips it, tight enough to stop a runaway."""


def project_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Closest point of the polygon's boundary to each point, shape ``(N, 2)`` (vectorised)."""
    p = np.asarray(points, float)[:, None, :]  # (N, 1, 2)
    a = np.asarray(polygon, float)[None, :, :]  # (1, M, 2)
    b = np.roll(a, -1, axis=1)
    e = b - a
    t = np.clip(np.sum((p - a) * e, axis=-1) / np.maximum(np.sum(e * e, axis=-1), 1e-300), 0.0, 1.0)
    closest = a + t[..., None] * e  # (N, M, 2)
    d2 = np.sum((p - closest) ** 2, axis=-1)
    return closest[np.arange(len(closest)), np.argmin(d2, axis=1)]


def clamp_to_limits(q: np.ndarray, limits: BoxLimits | PolygonLimits) -> np.ndarray:
    """Targets ``(N, 3)`` moved to the nearest point inside ``limits`` (unchanged if inside)."""
    q = np.array(q, dtype=float, copy=True).reshape(-1, 3)
    if isinstance(limits, BoxLimits):
        b = limits.bounds()
        return np.clip(q, b[:, 0], b[:, 1])
    q[:, 2] = np.clip(q[:, 2], limits.q2.min, limits.q2.max)
    poly = np.asarray(limits.q0q1, float)
    outside = ~limits.contains(q)
    if outside.any():
        q[outside, :2] = project_to_polygon(q[outside, :2], poly)
    return q


class TargetGuard:
    """Clamp targets to the rig's limits and bound their speed; report what was changed.

    ``max_speed`` (rad/s, per joint) bounds the step between consecutive *sent* targets by
    ``max_speed × Δt`` of their publish times. The first target after start has no predecessor
    and is only clamped to the limits.
    """

    def __init__(
        self,
        limits: BoxLimits | PolygonLimits,
        max_speed: float,
        joint_names: list[str] | None = None,
    ):
        self.limits = limits
        self.max_speed = float(max_speed)
        self.joint_names = joint_names or ["q0", "q1", "q2"]
        self.last_q: np.ndarray | None = None
        self.last_t_ns: int | None = None
        self.clamped = 0
        self._run = 0  # clamped targets in the current run
        self._run_start_ns = 0
        self._run_last_ns = 0

    @classmethod
    def for_rig(cls, rig: Rig) -> TargetGuard:
        speed = rig.robot.max_speed or SPEED_MARGIN * rig.trajectory.max_speed
        return cls(rig.limits, speed, list(rig.robot.joint_names))

    def apply(self, batch: TargetBatch) -> tuple[TargetBatch, list[Event]]:
        """The batch as it may be sent, and the events about the targets that had to change."""
        q_in = np.asarray(batch.q, float).reshape(-1, 3)
        inside = clamp_to_limits(q_in, self.limits)
        out = np.empty_like(inside)
        events: list[Event] = []
        # Sequential by nature: each step is bounded relative to the previous *sent* target.
        for i in range(len(inside)):
            t = int(batch.publish_time_ns[i])
            q = inside[i]
            why = []
            if not np.allclose(q, q_in[i], rtol=0, atol=1e-12):
                why.append("outside the limits")
            if self.last_q is not None and self.last_t_ns is not None:
                dt = max(t - self.last_t_ns, 0) / 1e9
                bound = self.max_speed * dt
                step = np.clip(q - self.last_q, -bound, bound)
                if np.any(np.abs(step - (q - self.last_q)) > 1e-12):
                    speed = np.max(np.abs(q - self.last_q)) / dt if dt > 0 else np.inf
                    why.append(f"too fast ({speed:.2f} rad/s > {self.max_speed:.2f})")
                q = self.last_q + step
                if not self.limits.contains(q[None])[0]:
                    # A non-convex polygon: the bounded step left it; stay where we are.
                    q = self.last_q.copy()
            if why:
                self.clamped += 1
                if self._run == 0:
                    want = ", ".join(
                        f"{n}={v:+.3f}" for n, v in zip(self.joint_names, q_in[i], strict=True)
                    )
                    got = ", ".join(f"{v:+.3f}" for v in q)
                    events.append(
                        (
                            t,
                            "WARNING",
                            f"target clamped ({'; '.join(why)}): wanted {want} rad, sent {got}",
                        )
                    )
                    self._run_start_ns = t
                self._run += 1
                self._run_last_ns = t
            elif self._run:
                span = (self._run_last_ns - self._run_start_ns) / 1e9
                events.append(
                    (
                        t,
                        "INFO",
                        f"{self._run} target{'s' if self._run > 1 else ''} in a row clamped over "
                        f"{span:.2f} s; targets pass unclamped again",
                    )
                )
                self._run = 0
            out[i] = q
            self.last_q, self.last_t_ns = q.copy(), t
        return TargetBatch(batch.log_time_ns, batch.publish_time_ns, out), events
