"""The simulated world: the joint's true motion, the trackers' mounting, the clocks.

:class:`SimWorld` is the one source of physical truth shared by the simulated devices:

* **The robot** follows the commanded targets imperfectly, as a tendon-driven arm does: a dead
  time ``delay_s``, then a first-order lag ``lag_s`` whose speed is capped at ``rate_limit``
  (exact per command interval: a zero-order-hold command, ramp at the rate limit while the gap
  is large, exponential approach after), plus a smooth random tracking error of amplitude
  ``error_amplitude_rad`` and period about ``error_period_s``. True angles = lagged response +
  error.
* **Commands** arrive through :class:`~joint_calib.collect.sim.SimRobotSink` (host times of the
  batch's ``publish_time_ns``) and take effect ``delay_s`` later. A command arriving after the world
  has already answered for its effect time (the sources ran ahead) takes effect when it arrives, as
  on a real robot; in lock-step (``--speed max``) that never happens. If no sink is connected when
  the world starts (``robot.sink = "none"``, a dry run), the world drives itself along the rig's own
  trajectory (same seed), so the simulated joint still moves.
* **Trackers**: base tracker on the torso (fixed pose plus a slow sway), moving tracker on the
  arm: ``R_moving = R_base · X · R(q) · Y`` with ``X``, ``Y`` the mounting rotations (uniformly
  random per seed and never near identity when ``mount_random``), positions from a lever arm.
* **Clocks**: the magnetic device clock runs ``magnetic_clock_offset_ns`` ahead of the host
  clock; readings reach the host ``magnetic_transport_delay_ns`` (+ jitter) after they are taken.
  Tracker poses describe ``tracker_latency_ns`` before the poll.

Time origin: ``start_ns`` (host clock) is fixed at the first use (a source's first read, the
sink's first command or :meth:`SimWorld.sim_truth_metadata`) from the clock, unless given.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.field import Geometry, field_mT
from joint_calib.rig import Rig, SimImperfectionsConfig
from joint_calib.rotations import (
    canonical_quat,
    compose_quat,
    euler_to_quat,
    euler_to_rotation,
    rotation_of_quat,
)
from joint_calib.sensors import error_value_mT

from ..devices import Clock
from ..log_format import TargetBatch
from .noise import SmoothSignal, rng_for

# seed-sequence keys of the world's random streams
STREAM_WORLD = 0x100
STREAM_ROBOT_ERROR = 0x101
STREAM_SWAY = 0x102
STREAM_IMPERFECTIONS = 0x103

MIN_MOUNT_ANGLE_DEG = 20.0  # random mounts are redrawn until at least this far from identity


class _Grow:
    """An append-only array with amortised O(1) appends (capacity doubling)."""

    def __init__(self, shape: tuple[int, ...], dtype: Any):
        self._a = np.empty((64,) + shape, dtype=dtype)
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=self._a.dtype).reshape((-1,) + self._a.shape[1:])
        need = self.n + len(rows)
        if need > len(self._a):
            cap = max(need, 2 * len(self._a))
            grown = np.empty((cap,) + self._a.shape[1:], dtype=self._a.dtype)
            grown[: self.n] = self._a[: self.n]
            self._a = grown
        self._a[self.n : need] = rows
        self.n = need

    @property
    def data(self) -> np.ndarray:
        return self._a[: self.n]


class RobotResponse:
    """Exact response of ``dx/dt = clip((u − x)/τ, −r, r)`` per joint to a piecewise-constant
    command ``u`` (each command holds from its effect time until the next one's)."""

    def __init__(self, lag_s: float, rate_limit: float):
        self.tau = max(float(lag_s), 1e-6)  # lag 0 = pure rate limit (exponential tail vanishes)
        self.rate = float(rate_limit)
        self._start = _Grow((), np.int64)  # effect time of each command interval, host ns
        self._x = _Grow((3,), float)  # state at the interval start
        self._u = _Grow((3,), float)  # command held over the interval
        self.x_init: np.ndarray | None = None

    def __len__(self) -> int:
        return self._start.n

    @property
    def last_start_ns(self) -> int | None:
        return int(self._start.data[-1]) if self._start.n else None

    def add(self, t_ns: np.ndarray, u: np.ndarray) -> None:
        """Append commands with non-decreasing effect times ``t_ns``."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        u = np.asarray(u, dtype=float).reshape(-1, 3)
        if len(t_ns) == 0:
            return
        if self.x_init is None:
            # The robot starts at rest at its first target.
            self.x_init = u[0].copy()
        tau, r = self.tau, self.rate
        lim = r * tau
        starts: list[int] = []
        xs: list[list[float]] = []
        us: list[list[float]] = []
        if self._start.n:
            t_prev = int(self._start.data[-1])
            x_prev = self._x.data[-1].tolist()
            u_prev = self._u.data[-1].tolist()
        else:
            t_prev, x_prev, u_prev = int(t_ns[0]), self.x_init.tolist(), self.x_init.tolist()
        for t, cmd in zip(t_ns.tolist(), u.tolist(), strict=True):
            if t <= t_prev and (starts or self._start.n):
                # same effect time as the last interval: the newer command wins
                if starts:
                    us[-1] = cmd
                else:
                    self._u.data[-1] = cmd
                u_prev = cmd
                continue
            dt = (t - t_prev) * 1e-9
            x0, x1, x2 = x_prev
            u0, u1, u2 = u_prev
            x = [
                _advance(x0, u0, dt, tau, r, lim),
                _advance(x1, u1, dt, tau, r, lim),
                _advance(x2, u2, dt, tau, r, lim),
            ]
            starts.append(t)
            xs.append(x)
            us.append(cmd)
            t_prev, x_prev, u_prev = t, x, cmd
        if starts:
            self._start.append(np.array(starts, dtype=np.int64))
            self._x.append(np.array(xs))
            self._u.append(np.array(us))

    def state(self, t_ns: np.ndarray) -> np.ndarray:
        """Joint response ``(N, 3)`` at host times ``t_ns`` (vectorised)."""
        t_ns = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if self.x_init is None:
            raise RuntimeError("no command received yet")
        if self._start.n == 0:
            return np.repeat(self.x_init[None], len(t_ns), axis=0)
        starts = self._start.data
        k = np.searchsorted(starts, t_ns, side="right") - 1
        before = k < 0
        k = np.maximum(k, 0)
        x0, u = self._x.data[k], self._u.data[k]
        dt = ((t_ns - starts[k]) * 1e-9)[:, None]
        out = _advance_np(x0, u, np.maximum(dt, 0.0), self.tau, self.rate)
        out[before] = self.x_init
        return out

    def to_dict(self) -> dict[str, float]:
        return {"lag_s": self.tau, "rate_limit": self.rate}


def _advance(x: float, u: float, dt: float, tau: float, r: float, lim: float) -> float:
    gap = u - x
    ag = abs(gap)
    s = 1.0 if gap >= 0 else -1.0
    if ag > lim:
        ts = (ag - lim) / r  # time spent ramping at the rate limit
        if dt < ts:
            return x + s * r * dt
        return u - s * lim * math.exp(-(dt - ts) / tau)
    return u - gap * math.exp(-dt / tau)


def _advance_np(x: np.ndarray, u: np.ndarray, dt: np.ndarray, tau: float, r: float) -> np.ndarray:
    gap = u - x
    ag = np.abs(gap)
    s = np.where(gap >= 0, 1.0, -1.0)
    lim = r * tau
    ts = np.maximum(ag - lim, 0.0) / r
    ramp = x + s * r * dt
    tail = u - s * np.minimum(ag, lim) * np.exp(-np.maximum(dt - ts, 0.0) / tau)
    return np.where(dt < ts, ramp, tail)


def _random_mount(rng: np.random.Generator) -> Rotation:
    while True:
        rot = Rotation.random(random_state=rng)
        if np.degrees(rot.magnitude()) >= MIN_MOUNT_ANGLE_DEG:
            return rot


def imperfect_geometry(
    nominal: Geometry, imp: SimImperfectionsConfig, rng: np.random.Generator
) -> Geometry:
    """The nominal geometry with each magnet moved and turned and each sensor axis given a gain
    and an offset, uniformly within the ``imp`` bounds (the nominal one itself when all are 0)."""
    if not imp.any:
        return nominal
    m, s = nominal.magnet_count, nominal.sensor_count
    shift = np.stack([_unit(rng) for _ in range(m)]) * (
        imp.magnet_displacement_m * np.cbrt(rng.uniform(size=(m, 1)))  # uniform in the ball
    )
    turn = np.stack([_unit(rng) for _ in range(m)]) * np.radians(
        imp.magnet_turn_deg * rng.uniform(size=(m, 1))
    )
    gain = 1.0 + imp.sensor_gain * rng.uniform(-1.0, 1.0, (s, 3))
    offset = imp.sensor_offset_mT * rng.uniform(-1.0, 1.0, (s, 3))
    return nominal.replace(
        magnet_position_m=nominal.magnet_position_m + shift,
        magnet_rotation=Rotation.from_rotvec(turn).as_matrix() @ nominal.magnet_rotation,
        sensor_gain=gain,
        sensor_offset_mT=offset,
    )


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


class SimWorld:
    """Physical truth of one simulated session (see the module docstring)."""

    def __init__(
        self,
        rig: Rig,
        seed: int,
        start_ns: int | None = None,
        *,
        clock: Clock | None = None,
        command_wait_s: float = 0.5,
    ):
        if rig.sim is None:
            raise ValueError("the rig has no [sim] table")
        self.rig = rig
        self.sim = rig.sim
        self.seed = int(seed)
        self.clock = clock
        self.start_ns: int | None = int(start_ns) if start_ns is not None else None
        self.command_wait_s = float(command_wait_s)
        self.euler = rig.joint.euler
        self.nominal_geometry = Geometry.from_rig(rig)  # the drawing
        # the joint as built: the drawing with [sim.imperfections] (its own random stream, so the
        # other draws do not depend on it)
        self.geometry = imperfect_geometry(
            self.nominal_geometry, self.sim.imperfections, rng_for(seed, STREAM_IMPERFECTIONS)
        )
        self._cv = threading.Condition()
        self._events: list[tuple[int, str, str]] = []

        rng = rng_for(seed, STREAM_WORLD)
        clk = self.sim.clock
        # magnetic device clock vs host clock
        offset_s = clk.magnetic_offset_s
        if clk.random_offset:
            spread = max(0.5 * abs(offset_s), 0.01)
            offset_s = float(rng.uniform(offset_s - spread, offset_s + spread))
        else:
            rng.uniform()  # keep later draws independent of the flag
        self.magnetic_clock_offset_ns = int(round(offset_s * 1e9))
        self.magnetic_transport_delay_ns = int(round(clk.magnetic_transport_delay_s * 1e9))
        self.magnetic_phase_ns = int(rng.integers(0, int(1e9 / rig.magnetic.rate_hz)))
        self.tracker_latency_ns = int(round(self.sim.trackers.latency_s * 1e9))

        # tracker mounting and geometry (tracking world: SteamVR's, y up, metres)
        if self.sim.trackers.mount_random:
            self.mount_base = _random_mount(rng)  # X: base tracker -> joint base (socket) frame
            self.mount_moving = _random_mount(rng)  # Y: moving link (ball) -> moving tracker
        else:
            self.mount_base = Rotation.from_euler("xyz", [90.0, 0.0, 0.0], degrees=True)
            self.mount_moving = Rotation.from_euler("xyz", [0.0, -90.0, 180.0], degrees=True)
        self.base_rotation0 = Rotation.random(random_state=rng)
        self.base_position0 = np.array(
            [rng.uniform(-0.5, 0.5), rng.uniform(1.1, 1.5), rng.uniform(-0.5, 0.5)]
        )
        self._mount_base_q = self.mount_base.as_quat()
        self._mount_moving_q = self.mount_moving.as_quat()
        self._base_rotation0_q = self.base_rotation0.as_quat()
        self.joint_in_base_tracker_m = _unit(rng) * rng.uniform(0.12, 0.25)
        self.moving_tracker_in_ball_m = _unit(rng) * rng.uniform(0.15, 0.30)

        # robot response
        rc = self.sim.robot
        self.delay_ns = int(round(rc.delay_s * 1e9))
        self.robot = RobotResponse(rc.lag_s, rc.rate_limit)
        self.tracking_error = SmoothSignal.draw(
            rng_for(seed, STREAM_ROBOT_ERROR), 3, rc.error_amplitude_rad, rc.error_period_s
        )
        tc = self.sim.trackers
        sway_rng = rng_for(seed, STREAM_SWAY)
        self.sway_rotation = SmoothSignal.draw(
            sway_rng, 3, np.radians(tc.torso_sway_deg), tc.torso_sway_period_s
        )
        # the torso sways about the hips: the tracker moves ~0.3 m × the sway angle
        self.sway_position = SmoothSignal.draw(
            sway_rng, 3, 0.3 * np.radians(tc.torso_sway_deg), tc.torso_sway_period_s
        )

        self.target_period_ns = 1e9 / rig.trajectory.target_rate_hz
        self._last_command_ns: int | None = None  # publish time of the newest command
        self._committed_ns: int | None = None  # answers were given up to here without commands
        self._commands = 0
        self._late_commands = 0
        self.sink_connected = False
        self.autopilot: bool | None = None  # decided at start
        self._trajectory: Any = None
        self._autopilot_k = 0
        self._device_truth: dict[str, dict[str, Any]] = {}

    def register_truth(self, device: str, values: dict[str, Any]) -> None:
        """A device's own injected constants (JSON-ready), listed in :meth:`sim_truth_metadata`."""
        self._device_truth[device] = values

    # -- lifecycle
    def ensure_started(self) -> int:
        """Fix the time origin (and whether commands or the world's own
        trajectory drive the joint)."""
        with self._cv:
            if self.start_ns is None:
                self.start_ns = (
                    int(self.clock.now_ns()) if self.clock is not None else time.time_ns()
                )
            if self.autopilot is None:
                self.autopilot = not self.sink_connected
                if self.autopilot:
                    from ..trajectory import make_trajectory

                    self._trajectory = make_trajectory(self.rig, self.seed)
            return self.start_ns

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._cv:
            out, self._events = self._events, []
        return out

    # -- commands
    def command(self, batch: TargetBatch) -> None:
        """Commanded targets (host ``publish_time_ns``, sorted) from the robot sink."""
        self.ensure_started()
        t = np.asarray(batch.publish_time_ns, dtype=np.int64)
        if len(t) == 0:
            return
        with self._cv:
            self._intake(t, np.asarray(batch.q, dtype=float))
            self._cv.notify_all()

    def _intake(self, t_pub: np.ndarray, q: np.ndarray) -> None:
        if self._last_command_ns is not None:
            keep = t_pub >= self._last_command_ns
            t_pub, q = t_pub[keep], q[keep]
            if len(t_pub) == 0:
                return
        eff = t_pub + self.delay_ns
        if self._committed_ns is not None:
            late = eff < self._committed_ns
            if late.any():
                self._late_commands += int(late.sum())
                eff = np.maximum(eff, self._committed_ns)
        last = self.robot.last_start_ns
        if last is not None:
            eff = np.maximum(eff, last)
        self.robot.add(np.maximum.accumulate(eff), q)
        self._last_command_ns = int(t_pub[-1])
        self._commands += len(t_pub)

    def _covered_until(self) -> int | None:
        if self._last_command_ns is None:
            return None
        # the next command is at least one target period away and acts delay_s later
        return self._last_command_ns + self.delay_ns + int(self.target_period_ns)

    def _ensure_commands(self, horizon_ns: int) -> None:
        """Make sure every command that acts before ``horizon_ns`` has arrived (lock held)."""
        if self.autopilot:
            self._autopilot_until(horizon_ns)
            return
        covered = self._covered_until()
        if covered is not None and horizon_ns <= covered:
            return
        if self._committed_ns is not None and horizon_ns <= self._committed_ns:
            return
        deadline = time.monotonic() + self.command_wait_s
        while True:
            covered = self._covered_until()
            if covered is not None and horizon_ns <= covered:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._cv.wait(left)
        # No command came in time: the robot holds its last target; later commands act on arrival.
        if self._last_command_ns is None:
            from ..trajectory import make_trajectory

            start_q = make_trajectory(self.rig, self.seed).targets(np.zeros(1))
            self.robot.add(np.array([self.start_ns], dtype=np.int64), start_q)
            self._last_command_ns = self.start_ns
        if self._committed_ns is None or horizon_ns > self._committed_ns:
            self._committed_ns = horizon_ns
            self._events.append(
                (
                    horizon_ns,
                    "WARNING",
                    "simulated robot: no target arrived in time; holding the last target",
                )
            )

    def _autopilot_until(self, horizon_ns: int) -> None:
        assert self.start_ns is not None
        need = horizon_ns - self.delay_ns
        k1 = int(np.floor((need - self.start_ns) / self.target_period_ns)) + 2
        if k1 <= self._autopilot_k:
            return
        k = np.arange(self._autopilot_k, k1)
        t = self.start_ns + np.round(k * self.target_period_ns).astype(np.int64)
        self._intake(t, self._trajectory.targets((t - self.start_ns) / 1e9))
        self._autopilot_k = k1

    # -- truth
    def joint_angles(self, t_ns: np.ndarray) -> np.ndarray:
        """True joint angles ``(N, 3)`` rad at host times ``t_ns`` (waits for the commands)."""
        start_ns = self.ensure_started()
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if len(t) == 0:
            return np.zeros((0, 3))
        with self._cv:
            self._ensure_commands(int(t.max()))
            x = self.robot.state(t)
        return x + self.tracking_error((t - start_ns) * 1e-9)

    def field_mT(self, joint: Rotation) -> np.ndarray:
        """Noise-free field ``(N, S, 3)`` mT at the sensors for joint rotations (length ``N``)."""
        return field_mT(self.geometry, joint.as_matrix())

    def field_at_angles_mT(self, q: np.ndarray) -> np.ndarray:
        """Noise-free field ``(N, S, 3)`` mT for joint angles ``q`` ``(N, 3)`` rad."""
        return self.field_mT(
            euler_to_rotation(np.asarray(q, dtype=float).reshape(-1, 3), self.euler)
        )

    def joint_quat(self, q: np.ndarray) -> np.ndarray:
        return euler_to_quat(q, self.euler)

    def tracker_poses(self, t_ns: np.ndarray) -> dict[str, Any]:
        """Noise-free tracker poses at physical times ``t_ns``.

        Returns ``q`` (N, 3), ``base`` / ``moving`` :class:`Rotation` (world), ``position_m``
        (N, 2, 3) and ``relative`` :class:`Rotation` ``X·R(q)·Y``.
        """
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        q = self.joint_angles(t)
        t_rel = (t - self.ensure_started()) * 1e-9
        rq = euler_to_rotation(q, self.euler)
        # compositions on quaternions (bit for bit Rotation's *, without its cost per call)
        base_q = compose_quat(
            Rotation.from_rotvec(self.sway_rotation(t_rel)).as_quat(), self._base_rotation0_q
        )
        relative_q = compose_quat(
            compose_quat(self._mount_base_q, rq.as_quat()), self._mount_moving_q
        )
        base = rotation_of_quat(base_q)
        p_base = self.base_position0 + self.sway_position(t_rel)
        arm = self.joint_in_base_tracker_m + self.mount_base.apply(
            rq.apply(self.moving_tracker_in_ball_m)
        )
        p_moving = p_base + base.apply(arm)
        return {
            "q": q,
            "base": base,
            "moving": rotation_of_quat(compose_quat(base_q, relative_q)),
            "relative": rotation_of_quat(relative_q),
            "position_m": np.stack([p_base, p_moving], axis=1),
        }

    def sim_truth_metadata(self) -> dict[str, Any]:
        """Everything the simulator injected, JSON-ready (the log's ``sim_truth`` metadata)."""
        start = self.ensure_started()
        sim = self.sim
        return {
            "seed": self.seed,
            "start_ns": start,
            "euler": self.euler,
            "frames": (
                "R_moving_world = R_base_world · X · R(q) · Y; X = mount_base_quat, Y = "
                "mount_moving_quat (x, y, z, w)"
            ),
            "mount_base_quat": canonical_quat(self.mount_base.as_quat()).tolist(),
            "mount_moving_quat": canonical_quat(self.mount_moving.as_quat()).tolist(),
            "magnetic_clock_offset_ns": self.magnetic_clock_offset_ns,
            "magnetic_transport_delay_ns": self.magnetic_transport_delay_ns,
            "magnetic_jitter_s": sim.clock.magnetic_jitter_s,
            "magnetic_phase_ns": self.magnetic_phase_ns,
            "tracker_latency_ns": self.tracker_latency_ns,
            "tracker_jitter_s": sim.clock.tracker_jitter_s,
            "tracker_to_magnetic_offset_ns": self.magnetic_clock_offset_ns
            - self.tracker_latency_ns,
            "robot": {
                "driven_by": "trajectory (no sink connected)" if self.autopilot else "commands",
                "delay_s": sim.robot.delay_s,
                "lag_s": sim.robot.lag_s,
                "rate_limit": sim.robot.rate_limit,
                "error_amplitude_rad": sim.robot.error_amplitude_rad,
                "error_period_s": sim.robot.error_period_s,
                "tracking_error": self.tracking_error.to_dict(),
            },
            "trackers": {
                "base_rotation0_quat": self.base_rotation0.as_quat().tolist(),
                "base_position0_m": self.base_position0.tolist(),
                "joint_in_base_tracker_m": self.joint_in_base_tracker_m.tolist(),
                "moving_tracker_in_ball_m": self.moving_tracker_in_ball_m.tolist(),
                "torso_sway": {
                    "rotation_rad": self.sway_rotation.to_dict(),
                    "position_m": self.sway_position.to_dict(),
                },
                "orientation_noise_deg": sim.trackers.orientation_noise_deg,
                "position_noise_m": sim.trackers.position_noise_m,
                "dropout_rate_hz": sim.trackers.dropout_rate_hz,
                "dropout_duration_s": [
                    sim.trackers.dropout_duration_s.min,
                    sim.trackers.dropout_duration_s.max,
                ],
                "jump_deg": sim.trackers.jump_deg,
                "jump_decay_s": sim.trackers.jump_decay_s,
            },
            "magnetic": {
                "noise_mT": sim.magnetic.noise_mT,
                "sensor": self.rig.magnetic.sensor,
                "readout_mode": self.rig.magnetic.readout_mode,
                "lsb_mT": self.rig.magnetic.lsb_mT,
                "range_mT": self.rig.magnetic.range_mT,
                "error_value_mT": error_value_mT(
                    self.rig.magnetic.lsb_mT, self.rig.magnetic.readout_mode
                ),
                "field_frame": (
                    "each sensor's own right-handed frame (as published "
                    "after the firmware negates z)"
                ),
                "temperature_C": sim.magnetic.temperature_C,
                "temperature_drift_C": sim.magnetic.temperature_drift_C,
                "faults": sim.magnetic.faults.model_dump(mode="json"),
                "delivery": sim.delivery.model_dump(mode="json"),
            },
            "imperfections": {
                **sim.imperfections.model_dump(mode="json"),
                # the joint as built (the rig's [[sim.magnets]]/[[sim.sensors]] are the drawing)
                **({"geometry": self.geometry.to_dict()} if sim.imperfections.any else {}),
            },
            "devices": self._device_truth,
            "truth_channels": {
                "/sim/truth": (
                    "one row per magnetic reading (dropped ones too); "
                    "true_time_ns = physical instant"
                ),
                "/sim/tracker_truth": (
                    "one row per tracker poll; true_time_ns = poll − tracker latency"
                ),
            },
        }

    def stats(self) -> dict[str, int]:
        with self._cv:
            return {"commands": self._commands, "late_commands": self._late_commands}
