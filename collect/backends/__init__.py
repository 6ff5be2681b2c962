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

:data:`BACKENDS` is the registry, discovered, not listed: importing this package imports each
``configuration_*`` module in it and registers every concrete :class:`~.configs.BackendConfig`
subclass defined there (one that declares its ``kind``, ``name`` and ``device``). A backend
describes itself: ``name`` is its value of ``magnetic.source`` / ``trackers.source`` /
``robot.sink``, ``table`` its own table in that section (``[magnetic.i2c]``), ``device`` its
device class as ``"module:Class"``. So a new backend is one module, ``configuration_<backend>.py``
(its config class, and its device class too or a ``device`` naming it elsewhere), and its test:
the rig accepts any backend name and keeps any table of a device section as written, and
:func:`~.configs.device_configs` checks both against this registry. A backend defined outside
this package (a test's) is added with :func:`~.configs.register`.
``joint_calib.collect.factory`` builds devices from it, and ``joint-calib devices`` calls each
device class's ``probe()``.

Each backend talks to its hardware through one narrow seam that tests replace with an honest
fake: ``openvr_trackers.vr_init`` (returns the IVRSystem object), ``tle493d.open_bus`` (the
``smbus2.SMBus`` constructor) and, for rosbridge, simply the websocket URL in the rig. The config
modules import nothing heavy (they are all imported to build the registry) and the device modules
import their hardware libraries lazily, so a simulated rig never loads openvr, smbus2 or roslibpy.
"""

from __future__ import annotations

import importlib
import pkgutil

from .configs import BACKENDS, Backend, BackendConfig, register

__all__ = ["BACKENDS", "Backend", "backend", "register"]


def _discover() -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("configuration_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        for value in vars(module).values():
            if (
                isinstance(value, type)
                and issubclass(value, BackendConfig)
                and value.__module__ == module.__name__
                and all(hasattr(value, key) for key in ("kind", "name", "device"))
            ):
                register(value)


_discover()


def backend(kind: str, name: str) -> Backend | None:
    """The registry line for ``kind`` (rig section) and ``name`` (its source/sink), if any."""
    return next((b for b in BACKENDS if (b.kind, b.name) == (kind, name)), None)
