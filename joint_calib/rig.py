"""The rig description: one TOML file per joint setup, read by every stage through :class:`Rig`.

A rig says which joint this is, how its angles are defined, where it may move, how to drive it,
where the magnetic readings and the tracker poses come from, and (for the simulated rig) the
physics of the digital twin in SI units. :func:`load_rig` validates a file and turns any mistake
into one :class:`~joint_calib.errors.RigError` line naming the file, the key and what is expected.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import RigError, validation_line
from .rotations import ROBOT_EULER, check_euler_sequence
from .sensors import DEFAULT_LSB_MT, DEFAULT_RANGE_MT, DEFAULT_VARIANT
from .sensors import variant as hall_variant

DEFAULT_RIG_NAME = "sim-shoulder-left.toml"

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]
Vec3 = tuple[float, float, float]
PositiveVec3 = tuple[PositiveFloat, PositiveFloat, PositiveFloat]
# Upper bounds on rates: far above the hardware (TLE493D fast mode ~8 kHz, Vive polling 90-250 Hz),
# low enough that a typo (65000 for 65) is an error instead of a recorder that runs out of memory.
MAX_MAGNETIC_RATE_HZ = 10_000.0
MAX_TRACKER_RATE_HZ = 2_000.0
MAX_TARGET_RATE_HZ = 1_000.0


class _Model(BaseModel):
    # Unknown keys are typos until proven otherwise; TOML's nan/inf are never a valid setting.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Range(_Model):
    """A closed interval ``[min, max]``; written in TOML as ``[min, max]``."""

    min: float
    max: float

    @model_validator(mode="before")
    @classmethod
    def _from_pair(cls, value: Any) -> Any:
        if isinstance(value, list | tuple):
            if len(value) != 2:
                raise ValueError("expected [min, max]")
            return {"min": value[0], "max": value[1]}
        return value

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.min > self.max:
            raise ValueError(f"min {self.min} > max {self.max}; expected min <= max")
        return self

    def contains(self, x: np.ndarray, tol: float = 0.0) -> np.ndarray:
        return (x >= self.min - tol) & (x <= self.max + tol)


def _durations(v: Range) -> Range:
    """A range of durations (s): both ends >= 0."""
    if v.min < 0:
        raise ValueError(f"min {v.min} < 0; expected durations >= 0 s")
    return v


class JointConfig(_Model):
    name: str = Field(min_length=1)
    id: int = Field(0, ge=0, le=255, description="joint id in the robot's messages (0..4)")
    euler: str = Field(ROBOT_EULER, description="scipy Euler sequence applied to (q0, q1, q2)")

    @field_validator("euler")
    @classmethod
    def _seq(cls, v: str) -> str:
        return check_euler_sequence(v)


class BoxLimits(_Model):
    kind: Literal["box"] = "box"
    q0: Range
    q1: Range
    q2: Range

    @property
    def q2_range(self) -> Range:
        return self.q2

    def bounds(self) -> np.ndarray:
        """``(3, 2)`` array of [min, max] per angle (the bounding box)."""
        return np.array([[r.min, r.max] for r in (self.q0, self.q1, self.q2)])

    def contains(self, q: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        q = np.atleast_2d(q)
        return (
            self.q0.contains(q[:, 0], tol)
            & self.q1.contains(q[:, 1], tol)
            & self.q2.contains(q[:, 2], tol)
        )


class PolygonLimits(_Model):
    """A polygon in the (q0, q1) plane plus a range for q2, as the robot describes shoulders."""

    kind: Literal["polygon"] = "polygon"
    q0q1: list[tuple[float, float]] = Field(description="polygon vertices (q0, q1) in rad")
    q2: Range

    @field_validator("q0q1")
    @classmethod
    def _enough_points(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(v) < 3:
            raise ValueError(f"a polygon needs at least 3 points, got {len(v)}")
        pts = np.asarray(v)
        x, y = pts[:, 0], pts[:, 1]
        if abs(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) < 1e-12:
            raise ValueError("polygon has zero area; expected at least 3 non-collinear points")
        return v

    def bounds(self) -> np.ndarray:
        pts = np.asarray(self.q0q1)
        return np.array(
            [
                [pts[:, 0].min(), pts[:, 0].max()],
                [pts[:, 1].min(), pts[:, 1].max()],
                [self.q2.min, self.q2.max],
            ]
        )

    def contains(self, q: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        q = np.atleast_2d(q)
        return points_in_polygon(q[:, :2], np.asarray(self.q0q1), tol) & self.q2.contains(
            q[:, 2], tol
        )


def points_in_polygon(points: np.ndarray, polygon: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Vectorised even-odd test; points within ``tol`` of an edge count as inside."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    inside = (np.sum(crosses & (x < x_at), axis=1) % 2) == 1
    if tol > 0:
        # distance to each edge segment
        ex, ey = x1 - x0, y1 - y0
        length2 = np.maximum(ex**2 + ey**2, 1e-300)
        t = np.clip(((x - x0) * ex + (y - y0) * ey) / length2, 0, 1)
        d2 = (x - (x0 + t * ex)) ** 2 + (y - (y0 + t * ey)) ** 2
        inside |= np.min(d2, axis=1) <= tol**2
    return inside


Limits = Annotated[BoxLimits | PolygonLimits, Field(discriminator="kind")]


class TrajectoryConfig(_Model):
    kind: Literal["random-walk", "coverage"] = "random-walk"
    max_speed: PositiveFloat = Field(0.6, description="bound on each joint's speed, rad/s")
    dwell: Range = Field(
        default_factory=lambda: Range(min=0.0, max=0.5), description="pause at each target, s"
    )
    target_rate_hz: PositiveFloat = Field(50.0, le=MAX_TARGET_RATE_HZ)
    coverage_candidates: int = Field(64, ge=1, description="coverage: candidates drawn per target")
    coverage_grid: int = Field(8, ge=2, le=64, description="coverage: visit-grid cells per angle")

    _dwell = field_validator("dwell")(_durations)


# --- hardware backends (collect on the robot) ----------------------------------------------

# 7-bit I2C addresses of the TLE493D-W2B6 address variants A0..A3 (TLE493D-W2B6 data sheet).
TLE493D_W2B6_ADDRESSES = {0x35: "A0", 0x22: "A1", 0x78: "A2", 0x44: "A3"}


class I2CSensorConfig(_Model):
    """One Hall sensor behind the I2C switch."""

    channel: int = Field(
        ge=0, le=7, description="switch channel (0..3 on a TCA9546A, 0..7 on a TCA9548A)"
    )
    address: int = Field(0x35, ge=0x03, le=0x77, description="7-bit I2C address (W2B6-A0: 0x35)")


class I2CConfig(_Model):
    """``[magnetic.i2c]``: TLE493D sensors on a Linux I2C bus, each behind a
    TCA954x switch channel."""

    bus: int | str = Field(1, description="bus number (/dev/i2c-N) or device path")
    switch: Literal["tca9546a", "tca9548a"] = "tca9546a"
    switch_address: int = Field(0x70, ge=0x70, le=0x77, description="7-bit address of the switch")
    variant: Literal["W2B6"] = Field(
        "W2B6", description="TLE493D type (the gen-1 A1B6 is not supported yet)"
    )
    sensors: list[I2CSensorConfig] = Field(
        min_length=1, description="one entry per magnetic.sensor_ids entry, same order"
    )
    reset_after: int = Field(
        5, ge=1, description="consecutive bad readings before the driver resets a sensor"
    )
    check_parity: bool = Field(
        True, description="flag readings whose bus parity / diagnosis bits are wrong"
    )

    @model_validator(mode="after")
    def _channels(self) -> I2CConfig:
        n_channels = 4 if self.switch == "tca9546a" else 8
        valid = TLE493D_W2B6_ADDRESSES
        seen: set[tuple[int, int]] = set()
        for k, s in enumerate(self.sensors):
            if s.channel >= n_channels:
                raise ValueError(
                    f"sensors[{k}].channel {s.channel}: "
                    f"a {self.switch} has channels 0..{n_channels - 1}"
                )
            if s.address not in valid:
                names = ", ".join(f"{a:#04x} ({n})" for a, n in valid.items())
                raise ValueError(
                    f"sensors[{k}].address {s.address:#04x} is not a TLE493D-{self.variant} "
                    f"address; expected one of {names}"
                )
            if s.address == self.switch_address:
                raise ValueError(
                    f"sensors[{k}].address {s.address:#04x} collides with switch_address"
                )
            if (s.channel, s.address) in seen:
                raise ValueError(
                    f"sensors[{k}]: channel {s.channel} address {s.address:#04x} is listed twice"
                )
            seen.add((s.channel, s.address))
        return self


class RosbridgeConfig(_Model):
    """Where the rosbridge websocket server runs (``rosbridge_server``, ROS 1 or ROS 2)."""

    host: str = Field("localhost", min_length=1)
    port: int = Field(9090, ge=1, le=65535)
    ros_version: Literal[1, 2] = Field(
        1, description="stamp layout of published messages: 1 = secs/nsecs, 2 = sec/nanosec"
    )
    connect_timeout_s: PositiveFloat = Field(
        5.0, description="give up at start after this long (exit 2)"
    )
    reconnect_max_delay_s: PositiveFloat = Field(
        5.0, description="cap of the reconnect back-off after a connection loss"
    )


class MagneticRosbridgeConfig(RosbridgeConfig):
    """``[magnetic.rosbridge]``: the robot's FPGA publishes the readings as ROS messages."""

    topic: str = Field("/roboy/middleware/MagneticSensor", min_length=1)
    message_type: str = Field("roboy_middleware_msgs/MagneticSensor", min_length=1)
    joint_id: int | None = Field(
        None, ge=0, le=255, description="keep messages with this id; default: joint.id"
    )
    tracking_loss_topic: str | None = Field(
        None, description="optional std_msgs/Bool topic, true while a tracker is lost"
    )
    tracking_loss_type: str = "std_msgs/Bool"


class RobotRosbridgeConfig(RosbridgeConfig):
    """``[robot.rosbridge]``: joint targets go out as ``sensor_msgs/JointState``."""

    topic: str = Field("/roboy/middleware/JointTarget", min_length=1)
    message_type: str = Field("sensor_msgs/JointState", min_length=1)


class MagneticConfig(_Model):
    source: Literal["sim", "tle493d-i2c", "rosbridge", "import"] = (
        "sim"  # "import": joint-calib import
    )
    rate_hz: PositiveFloat = Field(65.0, le=MAX_MAGNETIC_RATE_HZ)
    # uint32 in the log's MagneticReading
    sensor_ids: list[Annotated[int, Field(ge=0, le=2**32 - 1)]] = Field(
        default_factory=lambda: [0, 1, 2, 3], min_length=1
    )
    negate_z: bool = Field(
        True, description="negate z to make the sensor frame right-handed (robot firmware)"
    )
    sensor: Literal["TLE493D-W2B6", "TLV493D-A1B6"] = Field(
        "TLE493D-W2B6", description="the Hall sensor part (its steps, range and error value)"
    )
    readout_mode: Literal["12bit", "8bit"] = Field(
        "12bit", description="12bit: the full read; 8bit: the fast read of the top 8 bits"
    )
    lsb_mT: PositiveFloat = Field(
        DEFAULT_LSB_MT, description="mT per step; default: the sensor's step in readout_mode"
    )
    range_mT: PositiveFloat = Field(
        DEFAULT_RANGE_MT, description="saturation, ±mT; default: the sensor's range"
    )
    # Hardware backends: required by (and only read for) the matching source.
    i2c: I2CConfig | None = None
    rosbridge: MagneticRosbridgeConfig | None = None

    @property
    def sensor_count(self) -> int:
        return len(self.sensor_ids)

    @field_validator("sensor_ids")
    @classmethod
    def _unique(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError(f"sensor ids must be unique, got {v}")
        return v

    @model_validator(mode="before")
    @classmethod
    def _steps_from_part(cls, data: Any) -> Any:
        """``lsb_mT`` and ``range_mT`` follow ``sensor`` and ``readout_mode`` unless given; given
        beside an explicit part, the step must be that part's (within 5 %)."""
        if not isinstance(data, dict) or not isinstance(data.get("sensor", ""), str):
            return data
        if data.get("readout_mode", "12bit") not in ("12bit", "8bit"):
            return data  # the field validator names the allowed modes
        try:
            part = hall_variant(data.get("sensor", DEFAULT_VARIANT.name))
        except ValueError:
            return data  # the field validator names the allowed parts
        mode = data.get("readout_mode", "12bit")
        step = part.step_mT(mode)
        given = data.get("lsb_mT")
        explicit = "sensor" in data or "readout_mode" in data
        if (
            explicit
            and isinstance(given, int | float)
            and not isinstance(given, bool)
            and given > 0
            and abs(given / step - 1) > 0.05
        ):
            raise ValueError(
                f"lsb_mT {given:g} is not the {part.name}'s {mode} step ({step:g} mT); leave "
                "lsb_mT out (it follows sensor and readout_mode) or fix sensor / readout_mode"
            )
        out = dict(data)
        out.setdefault("lsb_mT", step)
        out.setdefault("range_mT", part.range_mT)
        return out

    @model_validator(mode="after")
    def _backend_table(self) -> MagneticConfig:
        if self.source == "tle493d-i2c":
            if self.i2c is None:
                raise ValueError(
                    'source "tle493d-i2c" needs a [magnetic.i2c] table (bus, '
                    "switch_address, [[magnetic.i2c.sensors]])"
                )
            if len(self.i2c.sensors) != self.sensor_count:
                raise ValueError(
                    f"sensor_ids lists {self.sensor_count} sensors but [[magnetic.i2c.sensors]] "
                    f"has {len(self.i2c.sensors)}; expected one entry per sensor id, same order"
                )
        if self.source == "rosbridge" and self.rosbridge is None:
            raise ValueError(
                'source "rosbridge" needs a [magnetic.rosbridge] table (host, port, topic)'
            )
        return self


class TrackerConfig(_Model):
    source: Literal["sim", "openvr", "import"] = "sim"  # "import": joint-calib import
    rate_hz: PositiveFloat = Field(90.0, le=MAX_TRACKER_RATE_HZ)
    base_serial: str = Field(
        "LHR-SIM0BASE", min_length=1, description="tracker on the base link (torso)"
    )
    moving_serial: str = Field(
        "LHR-SIM0MOVE", min_length=1, description="tracker on the moving link (arm)"
    )

    @model_validator(mode="after")
    def _distinct(self) -> TrackerConfig:
        if self.base_serial == self.moving_serial:
            raise ValueError("base_serial and moving_serial must differ")
        return self


class RobotConfig(_Model):
    sink: Literal["sim", "none", "rosbridge"] = "sim"
    joint_names: list[str] = Field(
        default_factory=lambda: ["axis0", "axis1", "axis2"], min_length=3, max_length=3
    )
    max_speed: PositiveFloat | None = Field(
        None,
        description=(
            "speed bound a hardware sink enforces, rad/s per joint; "
            "default 1.1 × trajectory.max_speed"
        ),
    )
    rosbridge: RobotRosbridgeConfig | None = None

    @model_validator(mode="after")
    def _backend_table(self) -> RobotConfig:
        if self.sink == "rosbridge" and self.rosbridge is None:
            raise ValueError('sink "rosbridge" needs a [robot.rosbridge] table (host, port, topic)')
        return self


# --- simulator -----------------------------------------------------------------------------


class MagnetConfig(_Model):
    position_m: Vec3
    orientation_deg: Vec3 = Field(description="Euler angles 'xyz' (deg), as in the robot's config")
    dimension_m: PositiveVec3 = (0.01, 0.01, 0.01)
    polarization_T: Vec3 = Field(
        (0.0, 0.0, 1.3), description="magnetic polarization in the magnet's frame, T"
    )


class SensorConfig(_Model):
    position_m: Vec3
    orientation_deg: Vec3 = Field(
        (0.0, 0.0, 90.0), description="Euler angles 'xyz' (deg) of the sensor frame"
    )


class SimRobotConfig(_Model):
    lag_s: NonNegFloat = Field(0.08, description="first-order response time constant of the joint")
    rate_limit: PositiveFloat = Field(1.2, description="max joint speed the robot reaches, rad/s")
    error_amplitude_rad: NonNegFloat = Field(
        0.03, description="slowly varying tracking error amplitude"
    )
    error_period_s: PositiveFloat = Field(7.0, description="typical period of that error")
    delay_s: NonNegFloat = Field(0.02, description="dead time between command and motion")


class SimFaultsConfig(_Model):
    spike_rate_hz: NonNegFloat = Field(
        0.0, description="single-sample spikes per second, per sensor"
    )
    spike_size_mT: PositiveFloat = 20.0
    frozen_rate_hz: NonNegFloat = Field(
        0.0, description="frozen-reading runs per second, per sensor"
    )
    frozen_duration_s: Range = Field(default_factory=lambda: Range(min=0.2, max=2.0))
    error_value_rate_hz: NonNegFloat = Field(
        0.0, description="runs of the sensor's error value per second, per sensor"
    )
    error_value_duration_s: Range = Field(
        default_factory=lambda: Range(min=0.0, max=0.0),
        description="length of each error-value run, s (0: one reading)",
    )
    drop_probability: Probability = Field(
        0.0, description="probability that a whole reading is lost"
    )
    dead_sensors: list[Annotated[int, Field(ge=0)]] = Field(
        default_factory=list,
        description="sensors (0-based positions in magnetic.sensor_ids) that read all zeros",
    )

    _frozen_duration = field_validator("frozen_duration_s")(_durations)
    _error_duration = field_validator("error_value_duration_s")(_durations)

    @field_validator("dead_sensors")
    @classmethod
    def _unique_dead(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError(f"dead_sensors repeats a sensor: {v}")
        return v


class SimDeliveryConfig(_Model):
    """How readings reach the host: directly (every conversion, on time), or through a sensor bus
    and ROS, where the host sees them late, in bursts and repeated.

    ``bus-ros``: the device publishes the newest conversion at random intervals (a gamma renewal
    process of the given mean and std, each interval at most ``max_interval_s``); each message
    takes ``latency_s`` (uniform) to arrive and overtakes none before it (a FIFO queue, so a late
    message holds back the ones behind it, which then arrive in a burst); two publishes within
    one conversion carry the same reading (a repeat). The message carries no frame counter and
    no temperature, as the robot's ``MagneticSensor`` message has neither.
    """

    kind: Literal["direct", "bus-ros"] = "direct"
    interval_mean_s: PositiveFloat = Field(0.030, le=10.0, description="mean publish interval")
    interval_std_s: PositiveFloat = Field(0.017, le=10.0, description="std of publish intervals")
    max_interval_s: PositiveFloat = Field(0.110, le=60.0, description="longest publish interval")
    latency_s: Range = Field(
        default_factory=lambda: Range(min=0.002, max=0.010),
        description="bus + ROS latency of each message, s (uniform)",
    )

    _latency = field_validator("latency_s")(_durations)

    @model_validator(mode="after")
    def _sane(self) -> SimDeliveryConfig:
        if self.max_interval_s < self.interval_mean_s:
            raise ValueError(
                f"max_interval_s {self.max_interval_s:g} is below interval_mean_s "
                f"{self.interval_mean_s:g}; expected max_interval_s >= interval_mean_s"
            )
        if self.latency_s.max > 10.0:
            raise ValueError(f"latency_s max {self.latency_s.max:g} s; expected at most 10 s")
        return self


class SimMagneticConfig(_Model):
    noise_mT: NonNegFloat = Field(0.1, description="white noise std per axis")
    temperature_C: float = 25.0
    temperature_drift_C: NonNegFloat = Field(0.0, description="slow temperature wander amplitude")
    faults: SimFaultsConfig = Field(default_factory=SimFaultsConfig)


class SimTrackerConfig(_Model):
    orientation_noise_deg: NonNegFloat = 0.02
    position_noise_m: NonNegFloat = 0.0003
    latency_s: NonNegFloat = Field(
        0.022, description="pose age at receive time (literature: ~22 ms)"
    )
    torso_sway_deg: NonNegFloat = Field(1.0, description="slow sway of the base tracker")
    dropout_rate_hz: NonNegFloat = Field(0.0, description="tracking losses per second, per tracker")
    dropout_duration_s: Range = Field(default_factory=lambda: Range(min=0.1, max=0.6))
    jump_deg: NonNegFloat = Field(0.0, description="orientation offset jump after a loss (decays)")
    jump_decay_s: PositiveFloat = Field(1.5, description="time constant of that jump's decay")
    torso_sway_period_s: PositiveFloat = Field(6.0, description="typical period of the torso sway")
    mount_random: bool = Field(
        True, description="random mounting rotations per seed (never identity)"
    )

    _dropout_duration = field_validator("dropout_duration_s")(_durations)


class SimClockConfig(_Model):
    magnetic_offset_s: float = Field(0.037, description="magnetic clock minus host clock")
    magnetic_jitter_s: NonNegFloat = Field(
        0.0005, description="receive-time jitter of magnetic readings"
    )
    magnetic_transport_delay_s: NonNegFloat = Field(
        0.002, description="reading taken -> received by the host"
    )
    tracker_jitter_s: NonNegFloat = Field(0.0003, description="poll-time jitter of tracker samples")
    random_offset: bool = Field(
        True, description="draw the offset per seed around magnetic_offset_s"
    )


class SimConfig(_Model):
    magnets: list[MagnetConfig] = Field(min_length=1)
    sensors: list[SensorConfig] = Field(min_length=1)
    robot: SimRobotConfig = Field(default_factory=SimRobotConfig)
    magnetic: SimMagneticConfig = Field(default_factory=SimMagneticConfig)
    trackers: SimTrackerConfig = Field(default_factory=SimTrackerConfig)
    clock: SimClockConfig = Field(default_factory=SimClockConfig)
    delivery: SimDeliveryConfig = Field(default_factory=SimDeliveryConfig)

    @model_validator(mode="after")
    def _dead_in_range(self) -> SimConfig:
        bad = [k for k in self.magnetic.faults.dead_sensors if k >= len(self.sensors)]
        if bad:
            raise ValueError(
                f"magnetic.faults.dead_sensors {bad}: there are {len(self.sensors)} "
                f"[[sim.sensors]]; expected positions 0..{len(self.sensors) - 1}"
            )
        return self


class HealthConfig(_Model):
    """``[health]``: overrides of what ``calibrate`` learns from each log to clean its readings.

    By default every figure is learned from the log itself (per sensor and axis: the quantisation
    step, the noise floor in still stretches, the update rate) and every threshold scales with it;
    set a key here only to override what the data say. A single number applies to every sensor,
    a list gives one per sensor (``magnetic.sensor_ids`` order).
    """

    step_mT: PositiveFloat | list[PositiveFloat] | None = Field(
        None, description="quantisation step per sensor, mT (default: learned from the log)"
    )
    noise_mT: PositiveFloat | list[PositiveFloat] | None = Field(
        None, description="noise floor per sensor, mT (default: learned in still stretches)"
    )
    spike_sigmas: float = Field(
        8.0, ge=3.0, le=100.0, description="a spike is this many local robust stds off its median"
    )
    spike_min_steps: float = Field(
        3.0, ge=1.0, le=1000.0, description="…and never smaller than this many learned steps"
    )
    frozen_false_runs: float = Field(
        0.01,
        gt=0.0,
        le=1.0,
        description="expected false frozen runs per sensor and log, without frame counters",
    )
    missing_constant_fraction: float = Field(
        0.99,
        gt=0.5,
        le=1.0,
        description="a sensor whose reading is this constant over the log is missing",
    )

    @field_validator("step_mT", "noise_mT")
    @classmethod
    def _finite_list(cls, v: Any) -> Any:
        if isinstance(v, list) and not v:
            raise ValueError("expected a number or one number per sensor, got []")
        return v


class Rig(_Model):
    """A validated rig description. Construct with :func:`load_rig`."""

    joint: JointConfig
    limits: Limits
    trajectory: TrajectoryConfig = Field(default_factory=TrajectoryConfig)
    magnetic: MagneticConfig = Field(default_factory=MagneticConfig)
    trackers: TrackerConfig = Field(default_factory=TrackerConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    health: HealthConfig = Field(default_factory=HealthConfig)
    sim: SimConfig | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Rig:
        uses_sim = (
            self.magnetic.source == "sim"
            or self.trackers.source == "sim"
            or self.robot.sink == "sim"
        )
        if uses_sim and self.sim is None:
            raise ValueError("a 'sim' source or sink needs a [sim] table")
        for key in ("step_mT", "noise_mT"):
            v = getattr(self.health, key)
            if isinstance(v, list) and len(v) != self.magnetic.sensor_count:
                raise ValueError(
                    f"health.{key} lists {len(v)} values but magnetic.sensor_ids has "
                    f"{self.magnetic.sensor_count} sensors; give one number or one per sensor"
                )
        if (
            self.sim is not None
            and self.magnetic.source == "sim"
            and len(self.sim.sensors) != self.magnetic.sensor_count
        ):
            raise ValueError(
                f"magnetic.sensor_ids lists {self.magnetic.sensor_count} sensors but "
                f"[[sim.sensors]] has {len(self.sim.sensors)}; expected the same count"
            )
        return self

    @property
    def is_simulated(self) -> bool:
        return self.magnetic.source == "sim" and self.trackers.source == "sim"

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON/TOML-ready dict of the rig as loaded (defaults filled in)."""
        return self.model_dump(mode="json", exclude_none=True)


def _one_line(err: ValidationError) -> str:
    return validation_line(
        err,
        # pydantic puts the limits' union tag into the path ("limits.polygon.q2"); drop it
        skip=("box", "polygon"),
        unknown_key=lambda loc: (
            "unknown key; check the spelling (`joint-calib rig` prints "
            "every key of the default rig)"
        ),
    )


def rig_from_dict(data: dict[str, Any], *, source: str | Path = "<rig>") -> Rig:
    """Validate a rig given as a dict (e.g. from a log's metadata)."""
    try:
        return Rig.model_validate(data)
    except ValidationError as err:
        raise RigError(_one_line(err), path=source) from None


def default_rig_path() -> Path:
    return Path(str(resources.files("joint_calib") / "rigs" / DEFAULT_RIG_NAME))


def preset_path(name: str | Path) -> Path | None:
    """A shipped rig (``joint_calib/rigs/NAME.toml``) named without a folder, or None."""
    name = str(name)
    if "/" in name or "\\" in name:
        return None
    stem = name[: -len(".toml")] if name.endswith(".toml") else name
    p = Path(str(resources.files("joint_calib") / "rigs" / f"{stem}.toml"))
    return p if p.is_file() else None


def preset_names() -> list[str]:
    """The shipped rigs' names (``--rig NAME``)."""
    folder = resources.files("joint_calib") / "rigs"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve_rig_path(path: str | Path | None) -> Path:
    """The rig file ``--rig`` names: a path, or a shipped rig's name; None: the default rig."""
    path = Path(path) if path is not None else default_rig_path()
    if not path.exists() and (preset := preset_path(path)) is not None:
        return preset
    return path


def load_rig(path: str | Path | None = None) -> Rig:
    """Load and validate a rig file; ``None`` gives the default simulated left shoulder.

    A bare name that is no file here names a shipped rig (``sim-roboy-legacy``, see
    :func:`preset_names`).
    """
    path = resolve_rig_path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RigError(
            "no such rig file; pass an existing TOML file or omit --rig for the default", path=path
        ) from None
    except OSError as exc:
        raise RigError(f"cannot read rig file ({exc.strerror})", path=path) from None
    except UnicodeDecodeError:
        raise RigError(
            "not a text file; expected a TOML rig file (start from "
            "`joint-calib rig > my-rig.toml`)",
            path=path,
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"not valid TOML: {exc}", path=path) from None
    return rig_from_dict(data, source=path)


def rig_text(path: str | Path | None = None) -> str:
    """The rig file's text as written (for the log's attachment)."""
    return resolve_rig_path(path).read_text(encoding="utf-8")
