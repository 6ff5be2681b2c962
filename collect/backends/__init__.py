"""Hardware backends of the device layer: what runs on the robot.

========================== ============================== ================================
rig key                    device (module)                its config (module)
========================== ============================== ================================
trackers.source="openvr"   ``OpenVRTrackerSource``        ``OpenVRConfig``
                           (``openvr_trackers``)          (``configuration_openvr``)
magnetic.source=           ``TLE493DMagneticSource``      ``TLE493DConfig``, [magnetic.i2c]
"tle493d-i2c"              (``tle493d``)                  (``configuration_tle493d``)
magnetic.source=           ``RosbridgeMagneticSource``    ``MagneticRosbridgeConfig``,
"rosbridge"                (``rosbridge``)                [magnetic.rosbridge]
                                                          (``configuration_rosbridge``)
robot.sink="rosbridge"     ``RosbridgeRobotSink``         ``RobotRosbridgeConfig``,
                           (``rosbridge``)                [robot.rosbridge]
========================== ============================== ================================

:data:`BACKENDS` is the registry: one line per backend. A new backend is a device module, a
config module beside it, one line here, and its name among the rig's choices of
``magnetic.source`` / ``trackers.source`` / ``robot.sink``. ``joint_calib.collect.factory`` builds
devices from it, and ``joint-calib devices`` calls each device class's ``probe()``.

Each backend talks to its hardware through one narrow seam that tests replace with an honest
fake: ``openvr_trackers.vr_init`` (returns the IVRSystem object), ``tle493d.open_bus`` (the
``smbus2.SMBus`` constructor) and, for rosbridge, simply the websocket URL in the rig. The config
modules import nothing heavy and the device modules import their hardware libraries lazily, so a
simulated rig never loads openvr, smbus2 or roslibpy.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Backend:
    """One registry line: which rig choice selects which device class and config class."""

    kind: str  # the rig section: "magnetic", "trackers" or "robot"
    name: str  # its value of magnetic.source / trackers.source / robot.sink
    config: str  # "module:Class" of its config, in this package
    device: str  # "module:Class" of its device, in this package

    def config_class(self) -> Any:
        return _load(self.config)

    def device_class(self) -> Any:
        return _load(self.device)


def _load(target: str) -> Any:
    module, attr = target.split(":")
    return getattr(importlib.import_module(f"{__name__}.{module}"), attr)


BACKENDS: tuple[Backend, ...] = (
    Backend(
        "trackers",
        "openvr",
        "configuration_openvr:OpenVRConfig",
        "openvr_trackers:OpenVRTrackerSource",
    ),
    Backend(
        "magnetic",
        "tle493d-i2c",
        "configuration_tle493d:TLE493DConfig",
        "tle493d:TLE493DMagneticSource",
    ),
    Backend(
        "magnetic",
        "rosbridge",
        "configuration_rosbridge:MagneticRosbridgeConfig",
        "rosbridge:RosbridgeMagneticSource",
    ),
    Backend(
        "robot",
        "rosbridge",
        "configuration_rosbridge:RobotRosbridgeConfig",
        "rosbridge:RosbridgeRobotSink",
    ),
)


def backend(kind: str, name: str) -> Backend | None:
    """The registry line for ``kind`` (rig section) and ``name`` (its source/sink), if any."""
    return next((b for b in BACKENDS if (b.kind, b.name) == (kind, name)), None)
