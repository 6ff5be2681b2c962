"""The device layer: one small abstract class per kind of device, one config per backend.

The recorder only talks to these classes, so the code above this seam is the code that runs on
the robot. Backends:

======================= ============================================= ==============================
kind                    simulated (default)                           hardware
======================= ============================================= ==============================
:class:`MagneticSource` ``joint_calib.collect.sim.SimMagneticSource`` ``tle493d-i2c``, ``rosbridge``
:class:`TrackerSource`  ``joint_calib.collect.sim.SimTrackerSource``  ``openvr``
:class:`RobotSink`      ``joint_calib.collect.sim.SimRobotSink``      ``rosbridge``; ``none``
======================= ============================================= ==============================

Every device is a context manager: ``with source: batch = source.read()``. ``read()`` blocks
until the next readings are available on the device's :class:`Clock` and returns them as one
batch (arrays over time); a hardware source typically returns one sample, a simulated source
running on a :class:`SimClock` returns a whole block at once.

A hardware device is built from its own config (``joint_calib.collect.backends``: one config class
beside each backend's code, never the whole rig), by :mod:`joint_calib.collect.factory`. Its
class method :meth:`Device.probe` says what of it this computer sees (``joint-calib devices``),
as LeRobot's ``Camera.find_cameras`` does.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

from .log_format import MagneticBatch, TargetBatch, TrackerBatch


class Clock(ABC):
    """The host clock the recorder stamps ``log_time`` with (ns since the Unix epoch)."""

    realtime: bool

    @abstractmethod
    def now_ns(self) -> int: ...

    @abstractmethod
    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        """Wait until ``t_ns``; return ``False`` if ``stop`` was set first."""


class WallClock(Clock):
    realtime = True

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        delay = (t_ns - self.now_ns()) / 1e9  # on this clock's own time (a subclass may move it)
        if delay <= 0:
            return not (stop and stop.is_set())
        if stop is None:
            time.sleep(delay)
            return True
        return not stop.wait(delay)


class SimClock(Clock):
    """A simulated clock for ``--speed max``: sleeping advances time instead of waiting."""

    realtime = False

    def __init__(self, start_ns: int | None = None):
        self._t = int(start_ns if start_ns is not None else time.time_ns())
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        return self._t

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        with self._lock:
            self._t = max(self._t, int(t_ns))
        return not (stop and stop.is_set())


@dataclass
class ProbeReport:
    """What :meth:`Device.probe` found.

    ``report`` holds JSON-ready entries for ``joint-calib devices --json`` (merged one level deep
    with the other devices' entries), ``lines`` the same for a person, and ``problems`` one line
    for each thing a rig needs that is missing (``joint-calib devices`` then exits 2).
    """

    report: dict[str, Any] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


@dataclass
class DeviceStatus:
    """A one-line health summary for the live display."""

    name: str
    state: str = "ok"  # "ok", "degraded", "lost", …
    detail: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


class Device(ABC):  # noqa: B024 - abstract by intent; subclasses add read()/send()
    """Connect/disconnect lifecycle shared by every device."""

    name: str = "device"

    def __init__(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    @classmethod
    def probe(cls, config: Any | None) -> ProbeReport:
        """What of this kind of device this computer sees, without configuring anything.

        ``config`` is the device's config from a rig (check that device), or ``None`` (list what
        can be found without one). A simulated device has nothing to find.
        """
        return ProbeReport()

    def connect(self) -> None:
        """Open the device. Raise :class:`joint_calib.errors.DeviceError` (one line) if absent."""
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def describe(self) -> dict[str, Any]:
        """What goes into the log's ``devices`` metadata (ids, serials, backend)."""
        return {"backend": type(self).__name__}

    def status(self) -> DeviceStatus:
        return DeviceStatus(self.name)

    def drain_events(self) -> list[tuple[int, str, str]]:
        """Events since the last call, as ``(t_ns, level, text)``; the recorder logs them on
        /events (level: "DEBUG", "INFO", "WARNING", "ERROR")."""
        return []

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()


class MagneticSource(Device):
    """All Hall sensors of one joint, read together."""

    name = "magnetic"
    rate_hz: float
    sensor_ids: list[int]

    @abstractmethod
    def read(self) -> MagneticBatch:
        """Block until the next reading(s); faults are flagged in ``status``, never raised."""


class TrackerSource(Device):
    """The base and moving trackers, sampled at the same instant (index 0 = base, 1 = moving)."""

    name = "trackers"
    rate_hz: float
    serials: tuple[str, str]

    @abstractmethod
    def read(self) -> TrackerBatch:
        """Block until the next poll(s); loss of tracking is data (validity flags), not an error."""


class RobotSink(Device):
    """Where commanded joint targets go."""

    name = "robot"

    @abstractmethod
    def send(self, targets: TargetBatch) -> TargetBatch | None:
        """Command targets (sorted in time); must not block the recorder for long.

        Returns what was actually commanded (after the sink's own safety clamp), which is what
        the recorder logs on /target, or ``None`` when nothing was commanded (disconnected, or a
        sink that commands nothing).
        """


class NullRobotSink(RobotSink):
    """``robot.sink = "none"`` or ``--dry-run``: nothing is commanded, so nothing is logged."""

    def send(self, targets: TargetBatch) -> None:
        return None
