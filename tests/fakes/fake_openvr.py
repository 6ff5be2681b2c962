"""A fake of the OpenVR ``IVRSystem`` object, at the bindings' seam.

Same method names and arguments as ``openvr.IVRSystem`` (``getDeviceToAbsoluteTrackingPose``,
``getTrackedDeviceClass``, ``isTrackedDeviceConnected``, ``getStringTrackedDeviceProperty``),
filling the real ``openvr.TrackedDevicePose_t`` ctypes structs (``HmdMatrix34_t`` rows, float32)
and raising the real ``openvr.error_code`` exceptions. Tracker motion comes from ``pose_fn(t_ns)`` —
in the end-to-end tests the simulator's :class:`joint_calib.collect.sim.SimWorld`, so the ground
truth of a "hardware" log is known.
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import openvr
from scipy.spatial.transform import Rotation

PoseFn = Callable[
    [int], tuple[np.ndarray, np.ndarray]
]  # t_ns -> (positions (K,3), rotations (K,3,3))


@dataclass
class FakeDevice:
    serial: str
    device_class: int = openvr.TrackedDeviceClass_GenericTracker
    connected: bool = True
    tracking_result: int = openvr.TrackingResult_Running_OK
    pose_valid: bool = True
    slot: int = 0  # which row of pose_fn's output moves this device


@dataclass
class FakeVRSystem:
    """Stands in for what ``openvr.init()`` returns."""

    devices: dict[int, FakeDevice] = field(default_factory=dict)  # device index -> device
    pose_fn: PoseFn | None = None
    clock: Callable[[], int] = time.time_ns
    latency_ns: int = 22_000_000  # poses describe the instant ~22 ms before the call
    calls: int = 0
    last_call_ns: int = 0
    call_times_ns: list[int] = field(default_factory=list)  # when each pose query came
    shutdowns: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    # -- IVRSystem methods the driver uses
    def getTrackedDeviceClass(self, deviceIndex: int) -> int:  # noqa: N802 - OpenVR's names
        dev = self.devices.get(int(deviceIndex))
        return dev.device_class if dev else openvr.TrackedDeviceClass_Invalid

    def isTrackedDeviceConnected(self, deviceIndex: int) -> bool:  # noqa: N802
        dev = self.devices.get(int(deviceIndex))
        return bool(dev and dev.connected)

    def getStringTrackedDeviceProperty(self, deviceIndex: int, prop: int) -> str:  # noqa: N802
        dev = self.devices.get(int(deviceIndex))
        if dev is None:
            raise openvr.error_code.TrackedProp_InvalidDevice(5)
        if prop != openvr.Prop_SerialNumber_String:
            raise openvr.error_code.TrackedProp_UnknownProperty(4)
        return dev.serial

    def getDeviceToAbsoluteTrackingPose(
        self,
        origin: int,
        predictedSecondsToPhotonsFromNow: float,  # noqa: N802
        trackedDevicePoseArray: object,
    ) -> object:
        with self.lock:
            self.calls += 1
            t = self.clock()
            self.last_call_ns = t
            self.call_times_ns.append(t)
        poses = trackedDevicePoseArray
        if not isinstance(poses, ctypes.Array):
            poses = (openvr.TrackedDevicePose_t * openvr.k_unMaxTrackedDeviceCount)()
        pos, rot = (
            self.pose_fn(t - self.latency_ns)
            if self.pose_fn
            else (np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)))
        )
        for i in range(len(poses)):
            p = poses[i]
            dev = self.devices.get(i)
            if dev is None:
                p.bDeviceIsConnected = False
                p.bPoseIsValid = False
                p.eTrackingResult = openvr.TrackingResult_Uninitialized
                continue
            p.bDeviceIsConnected = dev.connected
            p.eTrackingResult = dev.tracking_result
            p.bPoseIsValid = dev.connected and dev.pose_valid
            m = np.zeros((3, 4))
            if p.bPoseIsValid:
                m[:, :3], m[:, 3] = rot[dev.slot], pos[dev.slot]
            for r in range(3):
                for c in range(4):
                    p.mDeviceToAbsoluteTracking.m[r][c] = float(m[r, c])
        return poses

    # -- the seam
    def init(self) -> FakeVRSystem:
        return self

    def shutdown(self) -> None:
        self.shutdowns += 1


def make_system(
    base_serial: str = "LHR-FAKE0BASE",
    moving_serial: str = "LHR-FAKE0MOVE",
    pose_fn: PoseFn | None = None,
    extra: dict[int, FakeDevice] | None = None,
) -> FakeVRSystem:
    """Two trackers (indices 3 and 4), a headset at 0 and two base stations, like a real room."""
    devices = {
        0: FakeDevice("LHR-HMD00000", openvr.TrackedDeviceClass_HMD, slot=0),
        1: FakeDevice("LHB-STATION1", openvr.TrackedDeviceClass_TrackingReference, slot=0),
        2: FakeDevice("LHB-STATION2", openvr.TrackedDeviceClass_TrackingReference, slot=1),
        3: FakeDevice(base_serial, slot=0),
        4: FakeDevice(moving_serial, slot=1),
    }
    devices.update(extra or {})
    return FakeVRSystem(devices=devices, pose_fn=pose_fn)


def world_pose_fn(world: object) -> PoseFn:
    """Tracker motion from a :class:`joint_calib.collect.sim.SimWorld`
    (base = row 0, moving = row 1)."""

    def pose(t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        poses = world.tracker_poses(np.array([t_ns], np.int64))  # type: ignore[attr-defined]
        rot = np.stack([poses["base"].as_matrix()[0], poses["moving"].as_matrix()[0]])
        return poses["position_m"][0], rot

    return pose


def constant_pose_fn(base: Rotation, moving: Rotation) -> PoseFn:
    rot = np.stack([base.as_matrix(), moving.as_matrix()])
    pos = np.array([[0.0, 1.2, 0.0], [0.2, 1.0, 0.1]])
    return lambda t: (pos, rot)


def install(monkeypatch: object, system: FakeVRSystem) -> FakeVRSystem:
    """Replace the driver's seam (``vr_init`` / ``vr_shutdown``) with ``system``."""
    from joint_calib.collect.backends import openvr_trackers

    monkeypatch.setattr(openvr_trackers, "vr_init", system.init)  # type: ignore[attr-defined]
    monkeypatch.setattr(openvr_trackers, "vr_shutdown", system.shutdown)  # type: ignore[attr-defined]
    return system
