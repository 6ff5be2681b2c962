"""OpenVR tracker source: the real bindings without SteamVR, and a fake IVRSystem at the seam."""

from __future__ import annotations

import numpy as np
import openvr
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib.collect.backends import openvr_trackers as ovr
from joint_calib.collect.backends.configs import device_configs
from joint_calib.collect.devices import SimClock
from joint_calib.collect.log_format import TRACKING_RUNNING_OK, TRACKING_RUNNING_OUT_OF_RANGE
from joint_calib.errors import DeviceError
from joint_calib.rig import load_rig, rig_from_dict
from tests.fakes.fake_openvr import FakeDevice, constant_pose_fn, install, make_system
from tests.helpers import cli, run_cli

RIG = "joint_calib/rigs/robot-shoulder-left.toml"


def _angle(qa: np.ndarray, qb: np.ndarray) -> float:
    return float((Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude())


def _rig(base="LHR-FAKE0BASE", moving="LHR-FAKE0MOVE"):
    """The tracker source's config of the example robot rig, with these serials."""
    d = load_rig(RIG).to_dict()
    d["trackers"].update(base_serial=base, moving_serial=moving)
    return device_configs(rig_from_dict(d)).trackers


# ---- without SteamVR: the real openvr module --------------------------------------------------


def test_real_openvr_without_steamvr_is_one_line_naming_the_fix():
    # The real bindings on this machine: openvr.init raises an OpenVRError subclass at once.
    with pytest.raises(openvr.error_code.OpenVRError):
        openvr.init(openvr.VRApplication_Background)
    src = ovr.OpenVRTrackerSource(_rig(), SimClock())
    with pytest.raises(DeviceError) as err:
        src.connect()
    text = str(err.value)
    assert "\n" not in text
    assert "SteamVR" in text and 'trackers.source = "sim"' in text
    assert "Init_PathRegistryNotFound" in text or "Init_" in text


def test_collect_without_steamvr_exits_2_with_one_line_and_no_log(tmp_path):
    import tomli_w

    # simulated magnets, real OpenVR trackers: SteamVR is the only thing missing
    d = load_rig().to_dict()
    d["trackers"]["source"] = "openvr"
    d["robot"]["sink"] = "none"
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text(tomli_w.dumps(d))
    out = tmp_path / "s.mcap"
    proc = run_cli(
        "collect", "--rig", rig_path, "--duration", "2", "-o", out, "--quiet", timeout=120
    )
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "SteamVR" in lines[0], proc.stderr
    assert (
        "Unable to read VR Path Registry" not in proc.stderr + proc.stdout
    )  # the C library's noise
    assert not out.exists()


# ---- rotation conversion -------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.floats(np.pi - 1e-3, np.pi),
    st.floats(-1e-6, 1e-6),
)
def test_matrix_to_quaternion_is_exact_near_180_degrees(axis, angle, perturb):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    true = Rotation.from_rotvec(axis * angle)
    m = np.zeros((1, 3, 4))
    # what OpenVR hands out: float32, slightly off orthonormal
    m[0, :, :3] = (true.as_matrix() + perturb).astype(np.float32)
    m[0, :, 3] = [0.1, 1.2, -0.3]
    pos, quat = ovr.pose_matrices_to_pose(m)
    assert np.allclose(np.linalg.norm(quat, axis=1), 1.0)
    assert _angle(quat[0], true.as_quat()) < 2e-5  # rad
    np.testing.assert_allclose(pos[0], [0.1, 1.2, -0.3], atol=1e-6)


def test_nearest_rotation_fixes_a_reflection_and_scale():
    r = Rotation.from_euler("xyz", [20, -50, 170], degrees=True).as_matrix()
    bad = 1.01 * r + 1e-3
    out = ovr.nearest_rotation(bad[None])[0]
    np.testing.assert_allclose(out @ out.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(out) == pytest.approx(1.0)
    assert np.linalg.norm(out - r) < 5e-3


# ---- the fake IVRSystem ---------------------------------------------------------------------


def test_trackers_are_found_by_serial_and_read_in_one_call_per_poll(monkeypatch):
    base, moving = (
        Rotation.from_euler("xyz", [10, 20, 30], degrees=True),
        Rotation.from_euler("xyz", [-170, 5, 95], degrees=True),
    )
    system = install(monkeypatch, make_system(pose_fn=constant_pose_fn(base, moving)))
    clock = SimClock(1_000_000_000_000)
    src = ovr.OpenVRTrackerSource(_rig(), clock)
    src.connect()
    assert src.indices == (3, 4)
    before = system.calls
    batches = [src.read() for _ in range(9)]
    assert system.calls - before == 9  # one getDeviceToAbsoluteTrackingPose per poll
    b = batches[-1]
    assert _angle(b.quat[0, 0], base.as_quat()) < 1e-6
    assert _angle(b.quat[0, 1], moving.as_quat()) < 1e-6
    assert b.pose_valid.tolist() == [[True, True]] and b.connected.tolist() == [[True, True]]
    assert b.tracking_result.tolist() == [[TRACKING_RUNNING_OK] * 2]
    # polled on the recorder's clock at trackers.rate_hz, log time = publish time = the poll
    t = np.concatenate([x.log_time_ns for x in batches])
    assert np.all(np.diff(t) == round(1e9 / 90.0))
    np.testing.assert_array_equal(t, np.concatenate([x.publish_time_ns for x in batches]))
    src.disconnect()
    assert system.shutdowns == 1


def test_lost_tracking_is_data_and_an_event(monkeypatch):
    system = install(monkeypatch, make_system())
    src = ovr.OpenVRTrackerSource(_rig(), SimClock())
    src.connect()
    src.read()
    system.devices[4].pose_valid = False
    system.devices[4].tracking_result = TRACKING_RUNNING_OUT_OF_RANGE
    b = src.read()
    assert b.pose_valid.tolist() == [[True, False]]
    assert b.tracking_result.tolist() == [[TRACKING_RUNNING_OK, TRACKING_RUNNING_OUT_OF_RANGE]]
    assert np.isfinite(b.quat).all()
    system.devices[4].pose_valid = True
    system.devices[4].tracking_result = TRACKING_RUNNING_OK
    src.read()
    events = [text for _, _, text in src.drain_events()]
    assert events == [
        "moving tracker LHR-FAKE0MOVE: tracking lost (Running_OutOfRange)",
        "moving tracker LHR-FAKE0MOVE: tracking regained",
    ]


def test_a_serial_that_is_not_connected_names_it_and_lists_the_connected_ones(monkeypatch):
    system = install(
        monkeypatch, make_system(extra={7: FakeDevice("LHR-SPARE777", connected=False)})
    )
    with pytest.raises(DeviceError) as err:
        ovr.OpenVRTrackerSource(_rig(moving="LHR-SPARE777"), SimClock()).connect()
    text = str(err.value)
    assert "trackers.moving_serial: tracker LHR-SPARE777 is not connected" in text
    assert "LHR-FAKE0BASE (index 3), LHR-FAKE0MOVE (index 4)" in text and "\n" not in text
    with pytest.raises(DeviceError, match="LHR-NOSUCH01 is not connected"):
        ovr.OpenVRTrackerSource(_rig(base="LHR-NOSUCH01"), SimClock()).connect()
    with pytest.raises(DeviceError, match="LHR-HMD00000 is a HMD, not a GenericTracker"):
        ovr.OpenVRTrackerSource(_rig(base="LHR-HMD00000"), SimClock()).connect()
    assert system.shutdowns == 3  # released every time


def test_devices_command_lists_trackers(monkeypatch, capsys):
    install(monkeypatch, make_system())
    r = cli(capsys, "devices")
    assert r.code == 0
    rows = {line.split()[0]: line.split() for line in r.out.splitlines()[2:]}
    assert rows["3"][1:5] == ["GenericTracker", "LHR-FAKE0BASE", "yes", "Running_OK"]
    assert rows["0"][1] == "HMD" and rows["1"][1] == "TrackingReference"
