"""Build the devices a rig names: the one place that maps rig keys to backends."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from joint_calib.errors import RigError
from joint_calib.rig import Rig

from .devices import Clock, MagneticSource, NullRobotSink, RobotSink, TrackerSource


@dataclass
class Devices:
    magnetic: MagneticSource
    trackers: TrackerSource
    robot: RobotSink
    world: Any | None = None  # the simulator's world when any device is simulated

    def all(self) -> list[Any]:
        return [self.magnetic, self.trackers, self.robot]


def make_devices(
    rig: Rig, clock: Clock, *, seed: int, block_s: float, dry_run: bool = False
) -> Devices:
    """Instantiate (not connect) the magnetic source, tracker source and robot sink of ``rig``."""
    sim = None
    if "sim" in (rig.magnetic.source, rig.trackers.source, rig.robot.sink):
        from .sim import make_sim_devices

        sim = make_sim_devices(rig, seed, clock, block_s)
    world = sim[0].world if sim else None

    if rig.magnetic.source == "sim":
        magnetic: MagneticSource = sim[0]
    elif rig.magnetic.source == "tle493d-i2c":
        from .backends.tle493d import TLE493DMagneticSource

        magnetic = TLE493DMagneticSource(rig, clock)
    elif rig.magnetic.source == "rosbridge":
        from .backends.rosbridge import RosbridgeMagneticSource

        magnetic = RosbridgeMagneticSource(rig, clock)
    else:
        raise RigError(
            f'magnetic.source = {rig.magnetic.source!r} is not available in this build; use "sim"'
        )

    if rig.trackers.source == "sim":
        trackers: TrackerSource = sim[1]
    elif rig.trackers.source == "openvr":
        from .backends.openvr_trackers import OpenVRTrackerSource

        trackers = OpenVRTrackerSource(rig, clock)
    else:
        raise RigError(
            f'trackers.source = {rig.trackers.source!r} is not available in this build; use "sim"'
        )

    if rig.robot.sink == "rosbridge":
        # Also under --dry-run: it connects (so the check covers the link) but publishes nothing.
        from .backends.rosbridge import RosbridgeRobotSink

        robot: RobotSink = RosbridgeRobotSink(rig, clock, dry_run=dry_run)
    elif dry_run or rig.robot.sink == "none":
        robot = NullRobotSink()
    elif rig.robot.sink == "sim":
        robot = sim[2]
    else:
        raise RigError(
            f'robot.sink = {rig.robot.sink!r} is not available in this build; use "sim" or "none"'
        )
    return Devices(magnetic, trackers, robot, world)
