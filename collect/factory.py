"""Build the devices a rig names: from each backend's own config, through the backends' registry.

:func:`make_device` is the analogue of LeRobot's ``make_cameras_from_configs``: a config in, its
backend's device out (the device module is imported only then). :func:`make_devices` builds all
three devices of a rig; the simulated ones come from the digital twin, which needs the whole rig.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from joint_calib.errors import RigError
from joint_calib.rig import Rig

from .backends.configs import BackendConfig, DeviceConfigs, backend_of, device_configs
from .devices import Clock, Device, MagneticSource, NullRobotSink, RobotSink, TrackerSource


@dataclass
class Devices:
    magnetic: MagneticSource
    trackers: TrackerSource
    robot: RobotSink
    world: Any | None = None  # the simulator's world when any device is simulated

    def all(self) -> list[Any]:
        return [self.magnetic, self.trackers, self.robot]


def make_device(config: BackendConfig, clock: Clock, **options: Any) -> Device:
    """The device of ``config``'s backend (not connected); ``options`` go to its constructor."""
    return backend_of(config).device_class()(config, clock, **options)


def _unavailable(key: str, value: str, choices: str) -> RigError:
    return RigError(f"{key} = {value!r} is not available in this build; use {choices}")


def make_devices(
    rig: Rig,
    clock: Clock,
    *,
    seed: int,
    block_s: float,
    dry_run: bool = False,
    configs: DeviceConfigs | None = None,
) -> Devices:
    """Instantiate (not connect) the magnetic source, tracker source and robot sink of ``rig``."""
    configs = configs or device_configs(rig)
    sim = None
    if "sim" in (rig.magnetic.source, rig.trackers.source, rig.robot.sink):
        from .sim import make_sim_devices

        sim = make_sim_devices(rig, seed, clock, block_s)
    world = sim[0].world if sim else None

    if configs.magnetic is not None:
        magnetic: MagneticSource = make_device(configs.magnetic, clock)  # type: ignore[assignment]
    elif sim is not None and rig.magnetic.source == "sim":
        magnetic = sim[0]
    else:
        raise _unavailable("magnetic.source", rig.magnetic.source, '"sim"')

    if configs.trackers is not None:
        trackers: TrackerSource = make_device(configs.trackers, clock)  # type: ignore[assignment]
    elif sim is not None and rig.trackers.source == "sim":
        trackers = sim[1]
    else:
        raise _unavailable("trackers.source", rig.trackers.source, '"sim"')

    if configs.robot is not None:
        # Also under --dry-run: it connects (so the check covers the link) but commands nothing.
        robot: RobotSink = make_device(configs.robot, clock, dry_run=dry_run)  # type: ignore[assignment]
    elif dry_run or rig.robot.sink == "none":
        robot = NullRobotSink()
    elif sim is not None and rig.robot.sink == "sim":
        robot = sim[2]
    else:
        raise _unavailable("robot.sink", rig.robot.sink, '"sim" or "none"')
    return Devices(magnetic, trackers, robot, world)
