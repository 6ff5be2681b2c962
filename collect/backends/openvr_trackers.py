"""HTC Vive trackers through SteamVR's OpenVR API (``trackers.source = "openvr"``).

The base tracker (torso) and the moving tracker (upper arm) are found by their serial numbers
(``Prop_SerialNumber_String``) among the devices of class ``TrackedDeviceClass_GenericTracker``.
Each poll is ONE ``IVRSystem.getDeviceToAbsoluteTrackingPose`` call, so both poses describe the
same instant; with each pose the driver records ``bPoseIsValid``, ``bDeviceIsConnected`` and
``eTrackingResult``. A poll is stamped with the host time of the call (log and publish time);
the poses themselves are about 22 ms old (Niehorster et al., 2017, "The Accuracy and Precision
of Position and Orientation Tracking in the HTC Vive Virtual Reality System"), which calibrate's
time alignment absorbs. Polls run at ``trackers.rate_hz`` on the recorder's clock.

Rotation: OpenVR hands out a float32 3×4 ``[R|t]``. Its 3×3 block is orthonormalised (nearest
rotation by SVD) and converted by scipy's ``Rotation.from_matrix``, which picks the largest of
the four quaternion components and so stays accurate near 180° where the trace formula breaks.

Seam: :data:`vr_init` returns the IVRSystem object (``openvr.init`` by default) and
:data:`vr_shutdown` releases it; tests replace both with a fake system object that has the same
methods and fills the real ``openvr.TrackedDevicePose_t`` structs.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.errors import DeviceError, require_extra

from ..devices import Clock, DeviceStatus, ProbeReport, TrackerSource
from ..log_format import TRACKING_RUNNING_OK, TrackerBatch
from .configuration_openvr import OpenVRConfig
from .ticker import Ticker

CLASS_NAMES = {
    0: "Invalid",
    1: "HMD",
    2: "Controller",
    3: "GenericTracker",
    4: "TrackingReference",
    5: "DisplayRedirect",
}
CLASS_GENERIC_TRACKER = 3
RESULT_NAMES = {
    1: "Uninitialized",
    100: "Calibrating_InProgress",
    101: "Calibrating_OutOfRange",
    200: "Running_OK",
    201: "Running_OutOfRange",
    300: "Fallback_RotationOnly",
}
MAX_DEVICES = 64  # openvr.k_unMaxTrackedDeviceCount


@contextlib.contextmanager
def _quiet_c_stderr() -> Iterator[list[str]]:
    """Capture what the OpenVR C library prints to fd 2 (e.g. "Unable to read VR Path Registry")
    so a user sees our one line, not its noise; the captured text is returned in the list."""
    captured: list[str] = []
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        yield captured
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        try:
            yield captured
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            captured.append(tmp.read().decode("utf-8", "replace"))


def _real_vr_init() -> Any:
    import openvr

    with _quiet_c_stderr():
        # Background: never start SteamVR ourselves, and do not keep it running when we quit.
        return openvr.init(openvr.VRApplication_Background)


def _real_vr_shutdown() -> None:
    import openvr

    openvr.shutdown()


# The seam the tests replace. Everything above the IVRSystem object is the code on the robot.
vr_init: Callable[[], Any] = _real_vr_init
vr_shutdown: Callable[[], None] = _real_vr_shutdown


def _openvr() -> Any:
    try:
        return require_extra("openvr", extra="robot", purpose='trackers.source = "openvr"')
    except OSError as exc:  # the bundled libopenvr_api could not be loaded
        raise DeviceError(
            f'trackers.source = "openvr": cannot load the OpenVR library ({exc}); '
            'set trackers.source = "sim"'
        ) from None


def init_error_message(exc: Exception) -> str:
    """One line for an ``openvr.init`` failure: what is missing and how to go on."""
    name = type(exc).__name__.removeprefix("InitError_")
    if name in (
        "Init_PathRegistryNotFound",
        "Init_InstallationNotFound",
        "Init_VRClientDLLNotFound",
        "Init_FileNotFound",
    ):
        what = "SteamVR is not installed or not set up for this user"
    elif name in (
        "Init_NoServerForBackgroundApp",
        "IPC_ServerInitFailed",
        "IPC_ConnectFailed",
        "Init_HmdNotFound",
        "Init_HmdNotFoundPresenceFailed",
    ):
        what = "SteamVR is not running"
    else:
        what = "SteamVR did not accept the connection"
    return (
        f'trackers.source = "openvr": {what} (OpenVR {name}); start SteamVR with both trackers '
        'switched on and try again, or set trackers.source = "sim" to record without trackers'
    )


# ---- pure helpers ---------------------------------------------------------------------------


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation matrices nearest (Frobenius) to ``m`` ``(..., 3, 3)``:
    ``U·diag(1,1,det)·Vᵀ``."""
    m = np.asarray(m, float)
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def pose_matrices_to_pose(m34: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3, 4)`` ``[R|t]`` → positions ``(N, 3)`` m and quaternions ``(N, 4)`` (x, y, z, w).

    Robust near 180°: orthonormalise, then scipy's ``from_matrix`` (Shepperd's method)."""
    m34 = np.asarray(m34, float).reshape(-1, 3, 4)
    r = nearest_rotation(m34[:, :, :3])
    quat = Rotation.from_matrix(r).as_quat()
    quat = np.where(quat[:, 3:4] < 0, -quat, quat)  # one hemisphere, for readable logs
    return m34[:, :, 3].copy(), quat


@dataclass
class TrackedDevice:
    index: int
    device_class: int
    serial: str
    connected: bool
    pose_valid: bool
    tracking_result: int

    @property
    def class_name(self) -> str:
        return CLASS_NAMES.get(self.device_class, str(self.device_class))

    @property
    def result_name(self) -> str:
        return RESULT_NAMES.get(self.tracking_result, str(self.tracking_result))


def list_devices(system: Any) -> list[TrackedDevice]:
    """Every device slot SteamVR knows, with its class, serial and current pose state."""
    openvr = _openvr()
    poses = (openvr.TrackedDevicePose_t * MAX_DEVICES)()
    system.getDeviceToAbsoluteTrackingPose(openvr.TrackingUniverseStanding, 0.0, poses)
    out = []
    for i in range(MAX_DEVICES):
        cls = int(system.getTrackedDeviceClass(i))
        if cls == 0:
            continue
        try:
            serial = system.getStringTrackedDeviceProperty(i, openvr.Prop_SerialNumber_String)
        except openvr.error_code.TrackedPropertyError:
            serial = ""
        out.append(
            TrackedDevice(
                i,
                cls,
                serial,
                bool(system.isTrackedDeviceConnected(i)),
                bool(poses[i].bPoseIsValid),
                int(poses[i].eTrackingResult),
            )
        )
    return out


def connect_system() -> Any:
    """``vr_init()`` with its failures turned into one-line :class:`DeviceError` s."""
    openvr = _openvr()
    try:
        return vr_init()
    except openvr.error_code.OpenVRError as exc:
        raise DeviceError(init_error_message(exc)) from None


# ---- the source -------------------------------------------------------------------------------


class OpenVRTrackerSource(TrackerSource):
    """The base and moving trackers of the rig, polled together at ``trackers.rate_hz``."""

    def __init__(self, cfg: OpenVRConfig, clock: Clock):
        super().__init__()
        self.cfg, self.clock = cfg, clock
        self.rate_hz = cfg.rate_hz
        self.serials = cfg.serials
        self.system: Any = None
        self.indices: tuple[int, int] | None = None
        self._poses: Any = None
        self._universe = 0
        self._ticker = Ticker(clock, self.rate_hz)
        self._events: list[tuple[int, str, str]] = []
        self._last_ok: np.ndarray | None = None

    @classmethod
    def probe(cls, config: OpenVRConfig | None) -> ProbeReport:
        """Every device SteamVR knows (index, class, serial, tracking), marked with its role in the
        rig when one is given; a rig's tracker that is not connected is a problem."""
        try:
            system = connect_system()
        except DeviceError as exc:
            return ProbeReport(
                report={"trackers": {"error": str(exc)}},
                lines=[f"Tracked devices: {exc}"],
                problems=[str(exc)],
            )
        try:
            devices = list_devices(system)
        finally:
            vr_shutdown()
        roles = {}
        if config is not None:
            roles = {config.base_serial: "base", config.moving_serial: "moving"}
        trackers = [
            {
                "index": d.index,
                "class": d.class_name,
                "serial": d.serial,
                "connected": d.connected,
                "pose_valid": d.pose_valid,
                "tracking_result": d.result_name,
                "rig_role": roles.get(d.serial, ""),
            }
            for d in devices
        ]
        lines = [
            "Tracked devices (SteamVR):",
            f"  {'index':>5}  {'class':<18} {'serial':<20} {'connected':<9}  {'tracking':<24} rig",
        ]
        lines += [
            f"  {t['index']:>5}  {t['class']:<18} {t['serial']:<20} "
            f"{'yes' if t['connected'] else 'no':<9}  {t['tracking_result']:<24} {t['rig_role']}"
            for t in trackers
        ]
        if not trackers:
            lines.append("  (none: switch the trackers on and pair them in SteamVR)")
        problems = []
        if config is not None:
            for role, serial in zip(("base", "moving"), config.serials, strict=True):
                if not any(t["serial"] == serial and t["connected"] for t in trackers):
                    problems.append(f"trackers.{role}_serial: tracker {serial} is not connected")
        return ProbeReport(report={"trackers": trackers}, lines=lines, problems=problems)

    def connect(self) -> None:
        openvr = _openvr()
        self.system = connect_system()
        try:
            devices = list_devices(self.system)
            trackers = [
                d for d in devices if d.device_class == CLASS_GENERIC_TRACKER and d.connected
            ]
            indices = []
            for role, serial in zip(("base", "moving"), self.serials, strict=True):
                match = [d for d in devices if d.serial == serial]
                if match and match[0].device_class != CLASS_GENERIC_TRACKER:
                    raise DeviceError(
                        f"trackers.{role}_serial: {serial} is a {match[0].class_name}, not a "
                        "GenericTracker; use a Vive tracker's serial "
                        "(joint-calib devices lists them)"
                    )
                if not match or not match[0].connected:
                    seen = ", ".join(f"{d.serial} (index {d.index})" for d in trackers) or "none"
                    raise DeviceError(
                        f"trackers.{role}_serial: tracker {serial} is not connected; connected "
                        f"trackers: {seen}; switch it on or correct the serial (joint-calib "
                        "devices lists them)"
                    )
                indices.append(match[0].index)
        except BaseException:
            self._shutdown()
            raise
        self.indices = (indices[0], indices[1])
        self._poses = (openvr.TrackedDevicePose_t * MAX_DEVICES)()
        self._universe = openvr.TrackingUniverseStanding
        self._connected = True

    def _shutdown(self) -> None:
        if self.system is not None:
            self.system = None
            with contextlib.suppress(Exception):
                vr_shutdown()

    def disconnect(self) -> None:
        self._shutdown()
        self._connected = False

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "openvr",
            "serials": list(self.serials),
            "indices": list(self.indices or ()),
            "universe": "standing",
            "rate_hz": self.rate_hz,
        }

    def status(self) -> DeviceStatus:
        ok = self._last_ok
        state = "ok" if ok is None or ok.all() else "lost"
        return DeviceStatus(self.name, state)

    def drain_events(self) -> list[tuple[int, str, str]]:
        events, self._events = self._events, []
        return events

    def poll(self) -> TrackerBatch:
        """One ``getDeviceToAbsoluteTrackingPose`` call: both trackers at the same instant."""
        assert self.indices is not None, "connect() first"
        t = self.clock.now_ns()
        self.system.getDeviceToAbsoluteTrackingPose(self._universe, 0.0, self._poses)
        p = [self._poses[i] for i in self.indices]
        m34 = np.stack([np.ctypeslib.as_array(x.mDeviceToAbsoluteTracking.m) for x in p]).astype(
            float
        )
        pos, quat = pose_matrices_to_pose(m34)
        valid = np.array([[bool(x.bPoseIsValid) for x in p]])
        connected = np.array([[bool(x.bDeviceIsConnected) for x in p]])
        result = np.array([[int(x.eTrackingResult) for x in p]], np.int32)
        # A pose that is not valid has no meaningful matrix (often all zeros): keep it finite.
        bad = ~valid[0]
        if bad.any():
            quat[bad] = [0.0, 0.0, 0.0, 1.0]
        self._note(t, valid[0] & (result[0] == TRACKING_RUNNING_OK), result[0], connected[0])
        times = np.array([t], np.int64)
        return TrackerBatch(times, times.copy(), pos[None], quat[None], valid, connected, result)

    def _note(self, t: int, ok: np.ndarray, result: np.ndarray, connected: np.ndarray) -> None:
        if self._last_ok is not None:
            for k, role in enumerate(("base", "moving")):
                if self._last_ok[k] and not ok[k]:
                    why = (
                        "disconnected"
                        if not connected[k]
                        else RESULT_NAMES.get(int(result[k]), str(result[k]))
                    )
                    self._events.append(
                        (t, "WARNING", f"{role} tracker {self.serials[k]}: tracking lost ({why})")
                    )
                elif not self._last_ok[k] and ok[k]:
                    self._events.append(
                        (t, "INFO", f"{role} tracker {self.serials[k]}: tracking regained")
                    )
        self._last_ok = ok

    def read(self) -> TrackerBatch:
        self._ticker.wait()
        return self.poll()
