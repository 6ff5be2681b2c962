"""The rig description: one TOML file per joint setup, read by every stage through :class:`Rig`.

A rig says which joint this is, how its angles are defined, where it may move, how to drive it,
where the magnetic readings and the tracker poses come from, and (for the simulated rig) the
physics of the digital twin in SI units. :func:`load_rig` validates a file and turns any mistake
into one :class:`~joint_calib.errors.RigError` line naming the file, the key and what is expected.
"""

from __future__ import annotations

import math
import re
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainValidator,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .errors import RigError, validation_line
from .files import load_toml, read_text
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
# Below one sample a second a stream shows no motion of the joint at all.
MIN_RATE_HZ = 1.0

# Bounds on what a rig may ask for. They are plausibility bounds, far outside any real joint,
# so that a typo or a unit slip (deg for rad, ms for s) is an error naming the key instead of a
# recorder that overflows its nanosecond clock, runs out of memory, or commands a runaway joint.
MAX_ANGLE_RAD = 2 * math.pi
"""A joint limit beyond a full turn either way is no ball-and-socket joint."""
MIN_JOINT_SPEED = 1e-3
"""rad/s: slower, a 1 rad move takes more than a quarter of an hour."""
MAX_JOINT_SPEED = 4 * math.pi
"""rad/s, two turns a second: beyond any tendon- or motor-driven joint (Roboy's: about 1.2)."""
MAX_DURATION_S = 3600.0
"""A pause, a fault or a dropout lasting longer than an hour is a unit slip."""
MAX_DELAY_S = 10.0
"""Response lags and dead times of a joint, s."""
MAX_LINK_DELAY_S = 1.0
"""Latency, jitter and transport delay of a stream, s: beyond it the link is broken, not late."""
MAX_CLOCK_OFFSET_S = 86_400.0
"""A simulated clock offset, s (a day)."""
MIN_PERIOD_S = 0.1
"""The slow errors and sways of the twin: faster than 10 Hz they are noise, not drift."""
MAX_EVENT_RATE_HZ = 100.0
"""Fault and dropout rates, per second: more is no stream at all."""
MAX_SENSORS = 64
"""Hall sensors per joint: a TCA9548A switch carries 8 channels × 4 TLE493D-W2B6 addresses = 32."""
MAX_MAGNETS = 64
MAX_POLYGON_POINTS = 1000
POLYGON_GRID = 64
MIN_POLYGON_COVER = 0.01
"""A polygon limit must cover this share of its bounding box (the default shoulder: 82 %)."""
MAX_COVERAGE_CANDIDATES = 10_000
"""Candidates drawn per coverage target; memory grows with it (the default is 64)."""
MAX_TWIN_SIZE_M = 1.0
"""Positions and sizes in the twin, m: a joint's ball is centimetres across."""
MAX_POLARIZATION_T = 5.0
"""Per axis, T: the strongest permanent magnets (NdFeB N52) reach about 1.5 T."""
MAX_FIELD_MT = 10_000.0
"""Fields, ranges, noise and spikes, mT: ten tesla is beyond any Hall sensor's range."""
MAX_LSB_MT = 10.0
"""One step of a sensor's reading, mT (the TLE493D's 8-bit short read steps 2.08 mT)."""
MAX_TEMPERATURE_C = 500.0

Angle = Annotated[float, Field(ge=-MAX_ANGLE_RAD, le=MAX_ANGLE_RAD)]
JointSpeed = Annotated[float, Field(ge=MIN_JOINT_SPEED, le=MAX_JOINT_SPEED)]
Delay = Annotated[float, Field(ge=0, le=MAX_DELAY_S)]
LinkDelay = Annotated[float, Field(ge=0, le=MAX_LINK_DELAY_S)]
Period = Annotated[float, Field(ge=MIN_PERIOD_S, le=MAX_DURATION_S * 24)]
EventRate = Annotated[float, Field(ge=0, le=MAX_EVENT_RATE_HZ)]
TwinLength = Annotated[float, Field(ge=-MAX_TWIN_SIZE_M, le=MAX_TWIN_SIZE_M)]
TwinSize = Annotated[float, Field(gt=0, le=MAX_TWIN_SIZE_M)]
Polarization = Annotated[float, Field(ge=-MAX_POLARIZATION_T, le=MAX_POLARIZATION_T)]
Degrees = Annotated[float, Field(ge=-360.0, le=360.0)]


class _Model(BaseModel):
    # Unknown keys are typos until proven otherwise; TOML's nan/inf are never a valid setting.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


TableModel = _Model
"""The base of every rig table, also of the tables a hardware backend validates itself."""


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
    """A range of durations (s): both ends in [0, MAX_DURATION_S]."""
    if v.min < 0:
        raise ValueError(f"min {v.min} < 0; expected durations >= 0 s")
    if v.max > MAX_DURATION_S:
        raise ValueError(f"max {v.max} s; expected durations up to {MAX_DURATION_S:g} s")
    return v


def _angles(v: Range) -> Range:
    """A range of joint angles (rad): within a full turn either way."""
    if v.min < -MAX_ANGLE_RAD or v.max > MAX_ANGLE_RAD:
        raise ValueError(
            f"[{v.min:g}, {v.max:g}] rad; expected angles within ±{MAX_ANGLE_RAD:.4f} rad (a full "
            "turn); limits are in rad, not deg"
        )
    return v


class JointConfig(_Model):
    name: str = Field(min_length=1)
    id: int = Field(default=0, ge=0, le=255, description="joint id in the robot's messages (0..4)")
    euler: str = Field(
        default=ROBOT_EULER, description="scipy Euler sequence applied to (q0, q1, q2)"
    )

    @field_validator("euler")
    @classmethod
    def _seq(cls, v: str) -> str:
        return check_euler_sequence(v)


class BoxLimits(_Model):
    kind: Literal["box"] = "box"
    q0: Range
    q1: Range
    q2: Range

    _q_ranges = field_validator("q0", "q1", "q2")(_angles)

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
    q0q1: list[tuple[Angle, Angle]] = Field(
        max_length=MAX_POLYGON_POINTS, description="polygon vertices (q0, q1) in rad"
    )
    q2: Range

    _q2_range = field_validator("q2")(_angles)

    @field_validator("q0q1")
    @classmethod
    def _enough_points(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(v) < 3:
            raise ValueError(f"a polygon needs at least 3 points, got {len(v)}")
        pts = np.asarray(v)
        x, y = pts[:, 0], pts[:, 1]
        if abs(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)) < 1e-12:
            raise ValueError("polygon has zero area; expected at least 3 non-collinear points")
        # Targets are drawn uniformly in the bounding box and kept when inside (even-odd rule):
        # a sliver or a self-intersecting outline that covers almost none of its box has no
        # inside to draw from.
        g = (np.arange(POLYGON_GRID) + 0.5) / POLYGON_GRID
        gx, gy = np.meshgrid(x.min() + g * np.ptp(x), y.min() + g * np.ptp(y))
        inside = points_in_polygon(np.c_[gx.ravel(), gy.ravel()], pts).mean()
        if inside < MIN_POLYGON_COVER:
            raise ValueError(
                f"the polygon covers {100 * inside:.2g} % of its bounding box; expected a simple "
                f"outline of the joint's range covering at least {100 * MIN_POLYGON_COVER:g} % "
                "(is it self-intersecting, or a sliver?)"
            )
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
    max_speed: JointSpeed = Field(default=0.6, description="bound on each joint's speed, rad/s")
    dwell: Range = Field(
        default_factory=lambda: Range(min=0.0, max=0.5), description="pause at each target, s"
    )
    target_rate_hz: float = Field(
        default=50.0, ge=MIN_RATE_HZ, le=MAX_TARGET_RATE_HZ, description="targets sent per second"
    )
    coverage_candidates: int = Field(
        default=64,
        ge=1,
        le=MAX_COVERAGE_CANDIDATES,
        description="coverage: candidates drawn per target",
    )
    coverage_grid: int = Field(
        default=8, ge=2, le=64, description="coverage: visit-grid cells per angle"
    )

    _dwell = field_validator("dwell")(_durations)


# --- hardware backends (collect on the robot) ----------------------------------------------

BACKEND_NAME = r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$"
"""What a hardware backend's name looks like (``tle493d-i2c``): the value of ``magnetic.source``,
``trackers.source`` or ``robot.sink`` that selects it."""


def _table(value: Any) -> dict[str, Any]:
    # a section's extra key is a backend's table or a typo: a scalar is refused as unknown
    if isinstance(value, list):  # [[kind.name]], an array of tables
        raise PydanticCustomError("dict_type", "Input should be a valid dictionary")
    if not isinstance(value, dict):
        raise PydanticCustomError("extra_forbidden", "Extra inputs are not permitted")
    return value


BackendTable = Annotated[dict[str, Any], PlainValidator(_table)]
"""A hardware backend's own table (``[magnetic.i2c]``, ``[magnetic.rosbridge]``,
``[robot.rosbridge]``, or a new backend's), kept as written. The backend's config class, beside
its code in ``joint_calib.collect.backends``, validates it and fills in its defaults
(``joint-calib rig``, ``collect`` and ``devices`` do so before anything else); every other stage
only carries it along, so loading a rig never imports the hardware layer."""


class DeviceSection(_Model):
    """A rig section one device serves (``[magnetic]``, ``[trackers]``, ``[robot]``).

    Its :attr:`selector` key (``source`` or ``sink``) names one of :attr:`own` (the rig's own
    choices, the simulator and friends) or a hardware backend (a :data:`BACKEND_NAME`); which
    backends exist, and which tables they read, only the hardware layer knows. Every other table
    in the section is kept as written (:meth:`tables`) for the backend that reads it; a scalar
    key the section does not have is refused as unknown.
    """

    model_config = ConfigDict(extra="allow", frozen=True, allow_inf_nan=False)
    if not TYPE_CHECKING:  # pydantic validates each extra key's value as a table (>= 2.7)
        __pydantic_extra__: dict[str, BackendTable]

    selector: ClassVar[str] = "source"
    own: ClassVar[tuple[str, ...]] = ("sim", "import")

    @property
    def selected(self) -> str:
        """The value of :attr:`selector`: one of :attr:`own` or a backend's name."""
        return str(getattr(self, self.selector))

    def tables(self) -> dict[str, dict[str, Any]]:
        """The section's hardware tables as written, by name (``{"i2c": {...}}``)."""
        return dict(self.model_extra or {})

    def table(self, name: str) -> dict[str, Any] | None:
        return self.tables().get(name)

    @field_validator("source", "sink", check_fields=False)
    @classmethod
    def _choice(cls, value: str) -> str:
        if value in cls.own or re.fullmatch(BACKEND_NAME, value):
            return value
        quoted = ", ".join(repr(c) for c in cls.own)
        raise ValueError(
            f"expected {quoted} or a hardware backend's name (lowercase letters, digits and "
            f"'-'), got {value!r}"
        )


class MagneticConfig(DeviceSection):
    # "import": joint-calib import; else a magnetic backend ("tle493d-i2c", "rosbridge", ...)
    source: str = "sim"
    rate_hz: float = Field(
        default=65.0, ge=MIN_RATE_HZ, le=MAX_MAGNETIC_RATE_HZ, description="readings per second"
    )
    # uint32 in the log's MagneticReading
    sensor_ids: list[Annotated[int, Field(ge=0, le=2**32 - 1)]] = Field(
        default_factory=lambda: [0, 1, 2, 3],
        min_length=1,
        max_length=MAX_SENSORS,
        description="the sensors' ids, in the order of their columns",
    )
    negate_z: bool = Field(
        default=True, description="negate z to make the sensor frame right-handed (robot firmware)"
    )
    sensor: Literal["TLE493D-W2B6", "TLV493D-A1B6"] = Field(
        default="TLE493D-W2B6",
        description="the Hall sensor part (its steps, range and error value)",
    )
    readout_mode: Literal["12bit", "8bit"] = Field(
        default="12bit", description="12bit: the full read; 8bit: the fast read of the top 8 bits"
    )
    lsb_mT: float = Field(
        default=DEFAULT_LSB_MT,
        gt=0,
        le=MAX_LSB_MT,
        description="mT per step; default: the sensor's step in readout_mode",
    )
    range_mT: float = Field(
        default=DEFAULT_RANGE_MT,
        gt=0,
        le=MAX_FIELD_MT,
        description="saturation, ±mT; default: the sensor's range",
    )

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


class TrackerConfig(DeviceSection):
    # "import": joint-calib import; else a tracker backend ("openvr", ...)
    source: str = "sim"
    rate_hz: float = Field(
        default=90.0,
        ge=MIN_RATE_HZ,
        le=MAX_TRACKER_RATE_HZ,
        description="polls of both trackers per second",
    )
    base_serial: str = Field(
        default="LHR-SIM0BASE", min_length=1, description="tracker on the base link (torso)"
    )
    moving_serial: str = Field(
        default="LHR-SIM0MOVE", min_length=1, description="tracker on the moving link (arm)"
    )

    @model_validator(mode="after")
    def _distinct(self) -> TrackerConfig:
        if self.base_serial == self.moving_serial:
            raise ValueError("base_serial and moving_serial must differ")
        return self


class RobotConfig(DeviceSection):
    selector = "sink"
    own = ("sim", "none")

    # else a robot backend ("rosbridge", ...)
    sink: str = "sim"
    joint_names: list[str] = Field(
        default_factory=lambda: ["axis0", "axis1", "axis2"], min_length=3, max_length=3
    )
    max_speed: JointSpeed | None = Field(
        default=None,
        description=(
            "speed bound a hardware sink enforces, rad/s per joint; "
            "default 1.1 × trajectory.max_speed"
        ),
    )


# --- simulator -----------------------------------------------------------------------------

TwinVec3 = tuple[TwinLength, TwinLength, TwinLength]
SizeVec3 = tuple[TwinSize, TwinSize, TwinSize]
DegVec3 = tuple[Degrees, Degrees, Degrees]


class MagnetConfig(_Model):
    position_m: TwinVec3 = Field(description="centre in the ball frame, m")
    orientation_deg: DegVec3 = Field(
        description="Euler angles 'xyz' (deg), as in the robot's config"
    )
    dimension_m: SizeVec3 = Field(default=(0.01, 0.01, 0.01), description="cuboid edges, m")
    polarization_T: tuple[Polarization, Polarization, Polarization] = Field(
        default=(0.0, 0.0, 1.3), description="magnetic polarization in the magnet's frame, T"
    )


class SensorConfig(_Model):
    position_m: TwinVec3 = Field(description="in the socket frame, m")
    orientation_deg: DegVec3 = Field(
        default=(0.0, 0.0, 90.0), description="Euler angles 'xyz' (deg) of the sensor frame"
    )


class SimRobotConfig(_Model):
    lag_s: Delay = Field(
        default=0.08, description="first-order response time constant of the joint"
    )
    rate_limit: JointSpeed = Field(
        default=1.2, description="max joint speed the robot reaches, rad/s"
    )
    error_amplitude_rad: float = Field(
        default=0.03, ge=0, le=math.pi, description="slowly varying tracking error amplitude"
    )
    error_period_s: Period = Field(default=7.0, description="typical period of that error")
    delay_s: Delay = Field(default=0.02, description="dead time between command and motion")


class SimFaultsConfig(_Model):
    spike_rate_hz: EventRate = Field(
        default=0.0, description="single-sample spikes per second, per sensor"
    )
    spike_size_mT: float = Field(default=20.0, gt=0, le=MAX_FIELD_MT, description="size of a spike")
    frozen_rate_hz: EventRate = Field(
        default=0.0, description="frozen-reading runs per second, per sensor"
    )
    frozen_duration_s: Range = Field(
        default_factory=lambda: Range(min=0.2, max=2.0), description="length of a frozen run, s"
    )
    error_value_rate_hz: EventRate = Field(
        default=0.0, description="runs of the sensor's error value per second, per sensor"
    )
    error_value_duration_s: Range = Field(
        default_factory=lambda: Range(min=0.0, max=0.0),
        description="length of each error-value run, s (0: one reading)",
    )
    drop_probability: Probability = Field(
        default=0.0, description="probability that a whole reading is lost"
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
    interval_mean_s: PositiveFloat = Field(
        default=0.030, le=10.0, description="mean publish interval"
    )
    interval_std_s: PositiveFloat = Field(
        default=0.017, le=10.0, description="std of publish intervals"
    )
    max_interval_s: PositiveFloat = Field(
        default=0.110, le=60.0, description="longest publish interval"
    )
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
    noise_mT: float = Field(
        default=0.1, ge=0, le=MAX_FIELD_MT, description="white noise std per axis"
    )
    temperature_C: float = Field(
        default=25.0, ge=-273.15, le=MAX_TEMPERATURE_C, description="the sensors' temperature"
    )
    temperature_drift_C: float = Field(
        default=0.0, ge=0, le=MAX_TEMPERATURE_C, description="slow temperature wander amplitude"
    )
    faults: SimFaultsConfig = Field(default_factory=SimFaultsConfig)


class SimTrackerConfig(_Model):
    orientation_noise_deg: float = Field(
        default=0.02, ge=0, le=90, description="orientation noise std of each pose, deg"
    )
    position_noise_m: float = Field(
        default=0.0003, ge=0, le=MAX_TWIN_SIZE_M, description="position noise std of each pose, m"
    )
    latency_s: LinkDelay = Field(
        default=0.022, description="pose age at receive time (literature: ~22 ms)"
    )
    torso_sway_deg: float = Field(
        default=1.0, ge=0, le=90, description="slow sway of the base tracker"
    )
    dropout_rate_hz: EventRate = Field(
        default=0.0, description="tracking losses per second, per tracker"
    )
    dropout_duration_s: Range = Field(
        default_factory=lambda: Range(min=0.1, max=0.6), description="length of a loss, s"
    )
    jump_deg: float = Field(
        default=0.0, ge=0, le=180, description="orientation offset jump after a loss (decays)"
    )
    jump_decay_s: float = Field(
        default=1.5, ge=1e-3, le=MAX_DURATION_S, description="time constant of that jump's decay"
    )
    torso_sway_period_s: Period = Field(default=6.0, description="typical period of the torso sway")
    mount_random: bool = Field(
        default=True, description="random mounting rotations per seed (never identity)"
    )

    _dropout_duration = field_validator("dropout_duration_s")(_durations)


class SimClockConfig(_Model):
    magnetic_offset_s: float = Field(
        default=0.037,
        ge=-MAX_CLOCK_OFFSET_S,
        le=MAX_CLOCK_OFFSET_S,
        description="magnetic clock minus host clock",
    )
    magnetic_jitter_s: LinkDelay = Field(
        default=0.0005, description="receive-time jitter of magnetic readings"
    )
    magnetic_transport_delay_s: LinkDelay = Field(
        default=0.002, description="reading taken -> received by the host"
    )
    tracker_jitter_s: LinkDelay = Field(
        default=0.0003, description="poll-time jitter of tracker samples"
    )
    random_offset: bool = Field(
        default=True, description="draw the offset per seed around magnetic_offset_s"
    )


class SimImperfectionsConfig(_Model):
    """How the simulated joint differs from its drawing (``[[sim.magnets]]``, ``[[sim.sensors]]``
    stay the nominal layout): per seed, each magnet is moved by up to ``magnet_displacement_m``
    and turned by up to ``magnet_turn_deg`` (uniform directions and sizes), and each sensor axis
    reads ``(1 + g)·B + o`` with ``|g| <= sensor_gain`` and ``|o| <= sensor_offset_mT`` (uniform;
    the earth's field and nearby iron, gain errors of a few %). All zero: the drawing exactly."""

    magnet_displacement_m: float = Field(
        default=0.0, ge=0, le=0.01, description="largest shift of a magnet from its nominal centre"
    )
    magnet_turn_deg: float = Field(
        default=0.0, ge=0, le=45, description="largest turn of a magnet from its nominal pose"
    )
    sensor_offset_mT: float = Field(
        default=0.0, ge=0, le=MAX_FIELD_MT, description="largest constant offset per sensor axis"
    )
    sensor_gain: float = Field(
        default=0.0, ge=0, le=0.5, description="largest relative gain error per sensor axis"
    )

    @property
    def any(self) -> bool:
        return any(
            v > 0
            for v in (
                self.magnet_displacement_m,
                self.magnet_turn_deg,
                self.sensor_offset_mT,
                self.sensor_gain,
            )
        )


class SimConfig(_Model):
    magnets: list[MagnetConfig] = Field(min_length=1, max_length=MAX_MAGNETS)
    sensors: list[SensorConfig] = Field(min_length=1, max_length=MAX_SENSORS)
    robot: SimRobotConfig = Field(default_factory=SimRobotConfig)
    magnetic: SimMagneticConfig = Field(default_factory=SimMagneticConfig)
    trackers: SimTrackerConfig = Field(default_factory=SimTrackerConfig)
    clock: SimClockConfig = Field(default_factory=SimClockConfig)
    delivery: SimDeliveryConfig = Field(default_factory=SimDeliveryConfig)
    imperfections: SimImperfectionsConfig = Field(default_factory=SimImperfectionsConfig)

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
        default=None, description="quantisation step per sensor, mT (default: learned from the log)"
    )
    noise_mT: PositiveFloat | list[PositiveFloat] | None = Field(
        default=None, description="noise floor per sensor, mT (default: learned in still stretches)"
    )
    spike_sigmas: float = Field(
        default=8.0,
        ge=3.0,
        le=100.0,
        description="a spike is this many local robust stds off its median",
    )
    spike_min_steps: float = Field(
        default=3.0,
        ge=1.0,
        le=1000.0,
        description="…and never smaller than this many learned steps",
    )
    frozen_false_runs: float = Field(
        default=0.01,
        gt=0.0,
        le=1.0,
        description="expected false frozen runs per sensor and log, without frame counters",
    )
    missing_constant_fraction: float = Field(
        default=0.99,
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
    sim: SimConfig | None = Field(
        default=None,
        description='the digital twin (magnets, sensors, physics), for a "sim" source or sink',
    )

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
    :func:`preset_names`). Only the rig's own tables are validated here; a hardware backend's
    table is validated by its backend (``joint_calib.collect.backends.configs.device_configs``),
    which ``joint-calib rig``, ``collect`` and ``devices`` apply before anything else.
    """
    path = resolve_rig_path(path)
    if not path.exists() and not path.is_symlink():
        raise RigError(
            "no such rig file; pass an existing TOML file, a shipped rig's name ("
            + ", ".join(preset_names())
            + ") or omit --rig for the default",
            path=path,
        )
    data = load_toml(path, what="rig file (TOML)", error=RigError)
    return rig_from_dict(data, source=path)


def rig_text(path: str | Path | None = None) -> str:
    """The rig file's text as written (for the log's attachment)."""
    return read_text(resolve_rig_path(path), what="rig file (TOML)", error=RigError)
