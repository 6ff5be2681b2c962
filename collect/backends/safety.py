"""The last line of defence before a joint target reaches real hardware.

The trajectory generator already keeps its targets inside the rig's limits and under its speed
bound; a hardware sink checks again, itself, so that a bug upstream (or a hand-edited rig) cannot
drive the joint into its end stops. :class:`TargetGuard`, for every target about to be sent:

* drops a target with a non-finite angle: it is never sent and never becomes "the last target";
* clamps the target into the limits;
* bounds the step from the previously *sent* target by ``max_speed`` times the time since that
  send on the monotonic clock, never by the targets' own stamps: a stall of the process, a burst
  of late targets or a jump of the stamps moves the joint no faster. The time credited to one
  step is capped at one target period, so after a pause (a stall, a lost link) the joint ramps
  back onto the trajectory at ``max_speed`` instead of jumping there in one message. A target
  that would pass after a wait of a few milliseconds (it follows a late send, so it comes early)
  is held back that long by the sink (:meth:`TargetGuard.pace_s`) rather than clamped, so a
  valid trajectory reaches the robot whole on a busy computer too.

Every target it had to change or drop is reported on /events: the first of a run as a ``WARNING``
with what was asked and what was sent, the end of the run as an ``INFO`` with how many targets in
a row were affected (a ramp after a gap spans many targets; one line per target would bury
everything else).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from joint_calib.rig import BoxLimits, PolygonLimits, Rig

from ..log_format import TargetBatch
from .configs import SPEED_MARGIN, guard_max_speed

Event = tuple[int, str, str]  # (t_ns, level, text), as Device.drain_events() returns them

__all__ = ["SPEED_MARGIN", "TargetGuard", "clamp_to_limits", "project_to_polygon"]

MAX_PACE = 0.25
"""A sink may hold a target back by up to this share of a target period so that it passes the
speed bound whole (see :meth:`TargetGuard.pace_s`)."""

FAR_RAD = 1e6
"""Angles beyond this are clipped to it before the polygon projection, whose squared distances
would overflow for angles near the float range; any such target is far outside every limit."""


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
    """Finite targets ``(N, 3)`` moved to the nearest point inside ``limits`` (unchanged if
    inside)."""
    q = np.clip(np.array(q, dtype=float, copy=True).reshape(-1, 3), -FAR_RAD, FAR_RAD)
    if isinstance(limits, BoxLimits):
        b = limits.bounds()
        return np.clip(q, b[:, 0], b[:, 1])
    q[:, 2] = np.clip(q[:, 2], limits.q2.min, limits.q2.max)
    poly = np.asarray(limits.q0q1, float)
    outside = ~limits.contains(q)
    if outside.any():
        q[outside, :2] = project_to_polygon(q[outside, :2], poly)
    return q


class _Run:
    """A run of consecutive targets the guard changed (or dropped), for one event at each end."""

    def __init__(self, what: str):
        self.what = what  # "clamped" or "dropped"
        self.count = 0
        self.start_ns = 0
        self.last_ns = 0

    def add(self, t_ns: int) -> bool:
        """Count a target; True if it opens the run."""
        first = self.count == 0
        if first:
            self.start_ns = t_ns
        self.count += 1
        self.last_ns = t_ns
        return first

    def close(self, t_ns: int, then: str) -> Event | None:
        if not self.count:
            return None
        n, span = self.count, (self.last_ns - self.start_ns) / 1e9
        self.count = 0
        return (
            t_ns,
            "INFO",
            f"{n} target{'s' if n > 1 else ''} in a row {self.what} over {span:.2f} s; {then}",
        )


class TargetGuard:
    """Drop non-finite targets, clamp to the limits, bound the speed on the send clock.

    ``max_speed`` (rad/s, per joint) bounds the step between consecutive *sent* targets by
    ``max_speed × min(Δt, period_s)``, Δt being the time between their sends on ``clock``
    (monotonic ns). Without a predecessor the first target is only clamped to the limits; a sink
    gives it one with :meth:`start_ramp` (the robot's measured state), and ramps from there.
    """

    def __init__(
        self,
        limits: BoxLimits | PolygonLimits,
        max_speed: float,
        joint_names: list[str] | tuple[str, ...] | None = None,
        *,
        period_s: float = 0.02,
        clock: Callable[[], int] = time.monotonic_ns,
    ):
        if not (math.isfinite(max_speed) and max_speed > 0):
            raise ValueError(f"max_speed {max_speed!r}: expected a positive, finite speed (rad/s)")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s {period_s!r}: expected a positive, finite period (s)")
        if not np.isfinite(limits.bounds()).all():
            raise ValueError("limits: expected finite joint limits")
        self.limits = limits
        self.max_speed = float(max_speed)
        self.period_ns = int(round(period_s * 1e9))
        self.joint_names = list(joint_names or ["q0", "q1", "q2"])
        self.clock = clock
        self.last_q: np.ndarray | None = None
        self.last_send_ns: int | None = None
        self.ramp_speed: float | None = None  # while ramping onto the trajectory: its bound
        self.hold_until_ns: int | None = None  # no motion before this (a burst's worth of time)
        self.clamped = 0
        self.dropped = 0
        self._clamp_run = _Run("clamped")
        self._drop_run = _Run("dropped as not finite")
        self._last_clamp: tuple[bytes, np.ndarray] | None = None

    def _clamped(self, q: np.ndarray) -> np.ndarray:
        """``clamp_to_limits`` of one target, remembered for the next call (pace, then step)."""
        key = q.tobytes()
        if self._last_clamp is None or self._last_clamp[0] != key:
            self._last_clamp = (key, clamp_to_limits(q, self.limits)[0])
        return self._last_clamp[1].copy()

    @classmethod
    def for_rig(cls, rig: Rig, *, clock: Callable[[], int] = time.monotonic_ns) -> TargetGuard:
        return cls.from_values(
            limits=rig.limits,
            max_speed=guard_max_speed(rig),
            joint_names=tuple(rig.robot.joint_names),
            target_rate_hz=rig.trajectory.target_rate_hz,
            clock=clock,
        )

    @classmethod
    def from_values(
        cls,
        *,
        limits: BoxLimits | PolygonLimits,
        max_speed: float,
        joint_names: tuple[str, ...],
        target_rate_hz: float,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> TargetGuard:
        return cls(limits, max_speed, joint_names, period_s=1.0 / target_rate_hz, clock=clock)

    @property
    def speed(self) -> float:
        """The bound on the next step: the ramp's while ramping, else ``max_speed``."""
        return self.ramp_speed if self.ramp_speed is not None else self.max_speed

    def start_ramp(
        self, q_from: np.ndarray, speed: float, *, hold_until_ns: int | None = None
    ) -> None:
        """Move on from ``q_from`` (where the robot is, or the last target it got) at ``speed``
        until a target passes unclamped; no motion at all before ``hold_until_ns``."""
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"ramp speed {speed!r}: expected a positive, finite speed (rad/s)")
        q = np.asarray(q_from, float).reshape(3)
        if not np.isfinite(q).all():
            raise ValueError("ramp start: expected finite angles")
        self.last_q = clamp_to_limits(q, self.limits)[0]
        self.last_send_ns = self.clock()
        self.ramp_speed = min(float(speed), self.max_speed)
        self.hold_until_ns = hold_until_ns

    def pace_s(self, q_in: np.ndarray, now_ns: int | None = None) -> float:
        """How long to wait before sending ``q_in`` so that its step passes unclamped.

        A send that follows a late one comes early by the lateness, and a valid trajectory's step
        then asks for a little more than ``max_speed`` over that shorter interval: waiting the
        difference sends it whole instead of clamping it. Only up to :data:`MAX_PACE` of a period;
        beyond that (a burst, a runaway target) it is 0 and :meth:`step` clamps.
        """
        if self.last_q is None or self.last_send_ns is None:
            return 0.0
        q = np.asarray(q_in, float).reshape(3)
        if not np.isfinite(q).all():
            return 0.0
        now = self.clock() if now_ns is None else int(now_ns)
        need = float(np.max(np.abs(self._clamped(q) - self.last_q)))
        need /= self.speed
        wait = need - max(now - self._since_ns(), 0) / 1e9
        if wait <= 0 or need > self.period_ns / 1e9 or wait > MAX_PACE * self.period_ns / 1e9:
            return 0.0
        return wait

    def _since_ns(self) -> int:
        """The time the next step's bound counts from: the last send, or the end of a hold."""
        assert self.last_send_ns is not None
        hold = self.hold_until_ns
        return self.last_send_ns if hold is None else max(self.last_send_ns, hold)

    def _text(self, q: np.ndarray) -> str:
        return ", ".join(f"{n}={v:+.3f}" for n, v in zip(self.joint_names, q, strict=True))

    def step(
        self, t_ns: int, q_in: np.ndarray, now_ns: int | None = None
    ) -> tuple[np.ndarray | None, list[Event]]:
        """The target to send for ``q_in`` (stamped ``t_ns``) now, or ``None`` to send nothing.

        Call it right before sending: ``now_ns`` (default: the clock) becomes the time of this
        send, from which the next target's step is bounded.
        """
        now = self.clock() if now_ns is None else int(now_ns)
        q_in = np.asarray(q_in, float).reshape(3)
        events: list[Event] = []
        if not np.isfinite(q_in).all():
            self.dropped += 1
            if self._drop_run.add(t_ns):
                events.append(
                    (
                        t_ns,
                        "WARNING",
                        f"target dropped (not finite): got {self._text(q_in)} rad; nothing sent, "
                        "the robot holds its last target",
                    )
                )
            return None, events
        end = self._drop_run.close(t_ns, "finite targets again")
        if end:
            events.append(end)

        q = self._clamped(q_in)
        why = []
        if not np.allclose(q, q_in, rtol=0, atol=1e-12):
            why.append("outside the limits")
        if self.last_q is not None and self.last_send_ns is not None:
            since = self._since_ns()
            speed = self.speed
            dt = min(max(now - since, 0), self.period_ns) / 1e9
            bound = speed * dt
            step = np.clip(q - self.last_q, -bound, bound)
            if np.any(np.abs(step - (q - self.last_q)) > 1e-12):
                elapsed = max(now - since, 0) / 1e9
                asked = np.max(np.abs(q - self.last_q)) / elapsed if elapsed > 0 else math.inf
                what = "ramping onto the trajectory" if self.ramp_speed is not None else "too fast"
                why.append(f"{what} ({asked:.2f} rad/s > {speed:.2f})")
            elif self.ramp_speed is not None and (self.hold_until_ns or 0) <= now:
                self.ramp_speed = None  # on the trajectory again: its own bound from here
            q = self.last_q + step
            if not self.limits.contains(q[None])[0]:
                # A non-convex polygon: the bounded step left it; stay where we are.
                q = self.last_q.copy()
        if why:
            self.clamped += 1
            if self._clamp_run.add(t_ns):
                got = ", ".join(f"{v:+.3f}" for v in q)
                events.append(
                    (
                        t_ns,
                        "WARNING",
                        f"target clamped ({'; '.join(why)}): wanted {self._text(q_in)} rad, "
                        f"sent {got}",
                    )
                )
        else:
            end = self._clamp_run.close(t_ns, "targets pass unclamped again")
            if end:
                events.append(end)
        self.last_q, self.last_send_ns = q.copy(), now
        return q, events

    def apply(self, batch: TargetBatch) -> tuple[TargetBatch, list[Event]]:
        """The batch as it may be sent now, and the events about the targets that had to change.

        Every target of the batch counts as sent at the moment of this call, so only the first
        may move the joint; send targets one at a time, as they fall due.
        """
        q_in = np.asarray(batch.q, float).reshape(-1, 3)
        keep = np.zeros(len(q_in), bool)
        out = np.empty_like(q_in)
        events: list[Event] = []
        now = self.clock()
        # Sequential by nature: each step is bounded relative to the previous *sent* target.
        for i, t in enumerate(batch.publish_time_ns.tolist()):
            q, ev = self.step(int(t), q_in[i], now)
            events.extend(ev)
            if q is not None:
                keep[i] = True
                out[i] = q
        return (
            TargetBatch(batch.log_time_ns[keep], batch.publish_time_ns[keep], out[keep]),
            events,
        )
