"""Import of ROS 1 and ROS 2 bags built with rosbags' own writers (sqlite3 and MCAP storage).

The robot's message types are registered from their definitions (MagneticSensor from Roboy's
roboy_middleware_msgs: ``Header header; uint8 id; uint8[] sensor_id; float32[] x, y, z`` in mT),
so the bags carry those definitions exactly as a robot's recorder would.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from joint_calib.collect.importers import import_source
from joint_calib.collect.importers.rosbag import (
    MAGNETIC_SENSOR_MSG,
    MAGNETIC_SENSOR_TYPE,
    TF_MESSAGE_MSG,
    TF_MESSAGE_TYPE,
    _sample_poses,
)
from joint_calib.collect.log_format import read_log
from joint_calib.rotations import euler_to_quat, relative_rotation
from tests.helpers import CliResult, cli, run_cli

T0_NS = 1_700_000_000_000_000_000  # an epoch time, so times are absolute like a robot's
MAG_TOPIC = "/roboy/middleware/MagneticSensor"
TARGET_TOPIC = "/roboy/middleware/JointTarget"
GT_TOPIC = "/joint_states_training"
JOINT_NAMES = [f"shoulder_left_axis{k}" for k in range(3)]
OTHER_NAMES = [f"shoulder_right_axis{k}" for k in range(3)]


def typestore(ros: int):
    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    types = get_types_from_msg(MAGNETIC_SENSOR_MSG, MAGNETIC_SENSOR_TYPE)
    if TF_MESSAGE_TYPE not in store.fielddefs:
        types.update(get_types_from_msg(TF_MESSAGE_MSG, TF_MESSAGE_TYPE))
    store.register(types)
    return store


@dataclass
class BagTruth:
    """Everything written into a bag, to check the import against."""

    mag_log: np.ndarray  # (N,) bag receive times of joint 0's readings
    mag_stamp: np.ndarray  # (N,) header stamps
    field: np.ndarray  # (N, S, 3) float32 mT, columns in sensor-id order
    sensor_ids: list[int]
    other_joint_count: int
    target_log: np.ndarray
    target_stamp: np.ndarray
    target_q: np.ndarray
    gt_log: np.ndarray
    gt_stamp: np.ndarray
    gt_q: np.ndarray
    pose_log: np.ndarray
    pose_stamp: np.ndarray
    base_pos: np.ndarray
    base_quat: np.ndarray
    moving_pos: np.ndarray
    moving_quat: np.ndarray


def _unit(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def make_truth(
    n: int = 120, sensors: int = 4, seed: int = 0, sensor_order: list[int] | None = None
) -> BagTruth:
    rng = np.random.default_rng(seed)
    period = 10_000_000  # 100 Hz, as the robot's firmware publishes
    t_phys = T0_NS + np.arange(n, dtype=np.int64) * period
    ids = sensor_order or list(range(sensors))
    m = n // 2
    q = rng.uniform(-1.0, 0.5, size=(m, 3))
    return BagTruth(
        mag_log=t_phys + 3_000_000 + rng.integers(0, 500_000, n),  # transport delay + jitter
        mag_stamp=t_phys + 37_000_000,  # the magnetic clock runs 37 ms ahead
        field=rng.normal(0, 15, size=(n, len(ids), 3)).astype(np.float32),
        sensor_ids=sorted(ids),
        other_joint_count=n // 3,
        target_log=T0_NS + np.arange(m, dtype=np.int64) * 20_000_000 + 1_000,
        target_stamp=T0_NS + np.arange(m, dtype=np.int64) * 20_000_000,
        target_q=rng.uniform(-1.0, 0.5, size=(m, 3)),
        gt_log=T0_NS + np.arange(m, dtype=np.int64) * 20_000_000 + 5_000_000,
        gt_stamp=T0_NS + np.arange(m, dtype=np.int64) * 20_000_000 + 2_000_000,
        gt_q=q,
        pose_log=T0_NS + np.arange(m, dtype=np.int64) * 11_111_111 + 700_000,
        pose_stamp=T0_NS + np.arange(m, dtype=np.int64) * 11_111_111,
        base_pos=rng.normal(size=(m, 3)),
        base_quat=_unit(rng.normal(size=(m, 4))),
        moving_pos=rng.normal(size=(m, 3)),
        moving_quat=euler_to_quat(q),
    )


def write_bag(
    path: Path,
    truth: BagTruth,
    *,
    ros: int,
    storage: str = "sqlite3",
    poses: str = "tf",
    sensor_order: list[int] | None = None,
    extra_topics: bool = True,
    joint_state_gt: bool = True,
    trackers: bool = True,
    frame_names: tuple[str, str] = ("tracker_base", "tracker_arm"),
    one_topic: bool = False,
) -> Path:
    """Write ``truth`` as a bag: joint 0 plus another joint's readings, targets,
    ground truth, poses."""
    store = typestore(ros)
    T = store.types
    Mag = T[MAGNETIC_SENSOR_TYPE]
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    JointState = T["sensor_msgs/msg/JointState"]
    Pose, Point, Quat = (
        T["geometry_msgs/msg/Pose"],
        T["geometry_msgs/msg/Point"],
        T["geometry_msgs/msg/Quaternion"],
    )
    PoseStamped, TransformStamped = (
        T["geometry_msgs/msg/PoseStamped"],
        T["geometry_msgs/msg/TransformStamped"],
    )
    Transform, Vector3 = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/Vector3"]
    TFMessage = T[TF_MESSAGE_TYPE]
    ser = store.serialize_ros1 if ros == 1 else store.serialize_cdr

    def header(t_ns: int, frame: str = "") -> object:
        stamp = Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
        return (
            Header(seq=0, stamp=stamp, frame_id=frame)
            if ros == 1
            else Header(stamp=stamp, frame_id=frame)
        )

    if ros == 1:
        writer = Writer1(path)
    else:
        writer = Writer2(
            path,
            version=9,
            storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3,
        )
    order = sensor_order or truth.sensor_ids
    col = [truth.sensor_ids.index(s) for s in order]  # the message lists sensors in this order
    with writer:
        c_mag = writer.add_connection(MAG_TOPIC, Mag.__msgtype__, typestore=store)
        c_tgt = writer.add_connection(TARGET_TOPIC, JointState.__msgtype__, typestore=store)
        c_gt = (
            writer.add_connection(GT_TOPIC, JointState.__msgtype__, typestore=store)
            if joint_state_gt
            else None
        )
        if extra_topics:
            c_str = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
            writer.write(
                c_str,
                int(truth.mag_log[0]),
                ser(T["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String"),
            )
        msgs: list[tuple[int, object, bytes]] = []
        sid = np.asarray(order, np.uint8)
        for i in range(len(truth.mag_log)):
            f = truth.field[i][col]
            m = Mag(
                header=header(int(truth.mag_stamp[i])),
                id=0,
                sensor_id=sid,
                x=f[:, 0].copy(),
                y=f[:, 1].copy(),
                z=f[:, 2].copy(),
            )
            msgs.append((int(truth.mag_log[i]), c_mag, ser(m, Mag.__msgtype__)))
        for i in range(truth.other_joint_count):  # joint 1 on the same topic: must be filtered out
            f = np.full((len(sid), 3), 99.0, np.float32)
            m = Mag(
                header=header(int(truth.mag_stamp[i]) + 1),
                id=1,
                sensor_id=sid,
                x=f[:, 0].copy(),
                y=f[:, 1].copy(),
                z=f[:, 2].copy(),
            )
            msgs.append((int(truth.mag_log[i]) + 1, c_mag, ser(m, Mag.__msgtype__)))
        zeros = np.zeros(6)
        for i in range(len(truth.target_log)):
            pos = np.concatenate([np.full(3, 7.0), truth.target_q[i]])  # another joint first
            m = JointState(
                header=header(int(truth.target_stamp[i])),
                name=OTHER_NAMES + JOINT_NAMES,
                position=pos,
                velocity=zeros,
                effort=zeros,
            )
            msgs.append((int(truth.target_log[i]), c_tgt, ser(m, JointState.__msgtype__)))
            if c_gt is not None:
                m = JointState(
                    header=header(int(truth.gt_stamp[i])),
                    name=JOINT_NAMES,
                    position=truth.gt_q[i].copy(),
                    velocity=np.zeros(3),
                    effort=np.zeros(3),
                )
                msgs.append((int(truth.gt_log[i]), c_gt, ser(m, JointState.__msgtype__)))
        if trackers:
            frames = [
                (frame_names[0], truth.base_pos, truth.base_quat),
                (frame_names[1], truth.moving_pos, truth.moving_quat),
            ]
            if poses == "tf":
                c_tf = writer.add_connection("/tf", TFMessage.__msgtype__, typestore=store)
            else:
                typ = PoseStamped if poses == "pose" else TransformStamped
                if one_topic:  # every tracker on one topic, told apart by child_frame_id only
                    c_one = writer.add_connection("/vive/poses", typ.__msgtype__, typestore=store)
                    conns = [c_one for _ in frames]
                else:
                    conns = [
                        writer.add_connection(
                            f"/vive/{name}/pose", typ.__msgtype__, typestore=store
                        )
                        for name, _, _ in frames
                    ]
            for i in range(len(truth.pose_log)):
                stamped = []
                for name, p, q in frames:
                    h = header(int(truth.pose_stamp[i]), "world")
                    if poses == "pose":
                        stamped.append(
                            PoseStamped(
                                header=h,
                                pose=Pose(
                                    position=Point(x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                                    orientation=Quat(x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3]),
                                ),
                            )
                        )
                    else:
                        tr = Transform(
                            translation=Vector3(x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                            rotation=Quat(x=q[i, 0], y=q[i, 1], z=q[i, 2], w=q[i, 3]),
                        )
                        stamped.append(
                            TransformStamped(header=h, child_frame_id=name, transform=tr)
                        )
                if poses == "tf":
                    msgs.append(
                        (
                            int(truth.pose_log[i]),
                            c_tf,
                            ser(TFMessage(transforms=stamped), TFMessage.__msgtype__),
                        )
                    )
                else:
                    for c, m in zip(conns, stamped, strict=True):
                        msgs.append((int(truth.pose_log[i]), c, ser(m, m.__msgtype__)))
        msgs.sort(key=lambda x: x[0])
        for t, c, data in msgs:
            writer.write(c, t, data)
    return path


# ---- tests ------------------------------------------------------------------------------------


def _errors_in_one_line(r: CliResult, *needles: str) -> None:
    assert r.code == 2, r.err
    lines = [ln for ln in r.err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    # one error line, last; anything before it is the importer's "note:" lines
    assert len(errors) == 1 and lines[-1] == errors[0], r.err
    assert all(ln.startswith("note: ") for ln in lines[:-1]), r.err
    for needle in needles:
        assert needle in errors[0], (needle, errors[0])


def _bag_path(tmp_path: Path, ros: int, storage: str) -> Path:
    return tmp_path / ("in.bag" if ros == 1 else f"rosbag2_{storage}")


CASES = [(1, "", "tf"), (2, "sqlite3", "pose"), (2, "mcap", "transform"), (2, "sqlite3", "tf")]


@pytest.mark.parametrize(
    ("ros", "storage", "poses"),
    CASES,
    ids=["ros1-tf", "ros2-sqlite3-pose", "ros2-mcap-transform", "ros2-sqlite3-tf"],
)
def test_bag_import_keeps_every_value_and_time(
    tmp_path: Path, ros: int, storage: str, poses: str
) -> None:
    truth = make_truth(seed=ros + len(storage))
    bag = write_bag(_bag_path(tmp_path, ros, storage), truth, ros=ros, storage=storage, poses=poses)
    said: list[str] = []
    result = import_source(bag, tmp_path / "out.mcap", joint_id=0, say=said.append)
    log = read_log(result.path)

    # /magnetic: joint 0 only, header stamp -> publish_time, bag time -> log_time, values untouched
    mag = log.stream("/magnetic")
    np.testing.assert_array_equal(mag.log_time_ns, truth.mag_log)
    np.testing.assert_array_equal(mag.publish_time_ns, truth.mag_stamp)
    np.testing.assert_array_equal(mag["field_mT"], truth.field)
    np.testing.assert_array_equal(mag["sensor_id"], truth.sensor_ids)
    assert set(mag["joint_id"].tolist()) == {0}
    assert not mag["status"].any()

    # /target: this joint's three names picked out of a six-joint JointState
    tgt = log.stream("/target")
    np.testing.assert_array_equal(tgt.log_time_ns, truth.target_log)
    np.testing.assert_array_equal(tgt.publish_time_ns, truth.target_stamp)
    np.testing.assert_array_equal(tgt["q"], truth.target_q)

    # the tracker-derived joint state is ground truth in the joint frame
    jo = log.stream("/joint/orientation")
    np.testing.assert_array_equal(jo.log_time_ns, truth.gt_log)
    np.testing.assert_array_equal(jo.publish_time_ns, truth.gt_stamp)
    np.testing.assert_array_equal(jo["q"], truth.gt_q)
    np.testing.assert_allclose(jo["quat"], euler_to_quat(truth.gt_q), atol=1e-12)
    assert jo["valid"].all()

    # trackers: both poses of each poll, in the world frame, and their relative orientation
    for topic, pos, quat in (
        ("/tracker/base", truth.base_pos, truth.base_quat),
        ("/tracker/moving", truth.moving_pos, truth.moving_quat),
    ):
        s = log.stream(topic)
        np.testing.assert_array_equal(s.log_time_ns, truth.pose_log)
        np.testing.assert_array_equal(s.publish_time_ns, truth.pose_stamp)
        np.testing.assert_allclose(s["position_m"], pos, atol=1e-12)
        np.testing.assert_allclose(s["quat"], quat, atol=1e-12)
    rel = log.stream("/tracker/relative")["quat"]
    angle = (
        Rotation.from_quat(rel).inv()
        * Rotation.from_quat(relative_rotation(truth.base_quat, truth.moving_quat))
    ).magnitude()
    assert angle.max() < 1e-9
    assert log.stream("/tracker/state")["relative_valid"].all()

    # where it came from
    meta = log.metadata["import"]
    record = json.loads(meta["json"])
    digest = hashlib.sha256(bag.read_bytes()).hexdigest() if bag.is_file() else None
    if digest:
        assert meta["sha256"] == digest
    else:  # a ROS 2 directory: every file's own hash is listed
        files = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in bag.iterdir()}
        assert record["files_sha256"] == files
    assert meta["source_kind"] == ("ros1-bag" if ros == 1 else "ros2-bag")
    assert meta["ground_truth"] == "joint_orientation+trackers"
    mapping = tomllib.loads(meta["mapping_toml"])
    assert (
        mapping["bag"]["magnetic_topic"] == MAG_TOPIC
        and mapping["bag"]["ground_truth_topic"] == GT_TOPIC
    )
    assert log.meta_json("rig")["magnetic"]["sensor_ids"] == truth.sensor_ids
    assert log.metadata["session"]["source"] == "import"
    assert log.metadata["format"]["name"] == "joint-calib-log"
    assert not log.is_simulated
    assert any("skips the mounting calibration" in s for s in said)


def test_recorded_mapping_reimports_the_same(tmp_path: Path) -> None:
    truth = make_truth(seed=5)
    bag = write_bag(tmp_path / "in.bag", truth, ros=1, poses="tf")
    first = import_source(bag, tmp_path / "a.mcap", joint_id=0)
    mapping = tmp_path / "map.toml"
    mapping.write_text(read_log(first.path).metadata["import"]["mapping_toml"])
    second = import_source(bag, tmp_path / "b.mcap", map_path=mapping)  # joint id from the mapping
    a, b = read_log(first.path), read_log(second.path)
    assert set(a.streams) == set(b.streams)
    for topic, s in a.streams.items():
        if topic == "/events":
            continue
        np.testing.assert_array_equal(s.log_time_ns, b.streams[topic].log_time_ns)
        for key, col in s.columns.items():
            np.testing.assert_array_equal(col, b.streams[topic].columns[key])


def test_older_three_sensor_joint_with_shuffled_sensor_ids(tmp_path: Path) -> None:
    """Older rigs had 3 sensors; messages may list sensor ids in any order."""
    truth = make_truth(sensors=3, seed=7)
    bag = write_bag(tmp_path / "old.bag", truth, ros=1, poses="tf", sensor_order=[2, 0, 1])
    proc = run_cli("import", bag, "-o", tmp_path / "old.mcap", "--joint-id", "0")
    assert proc.returncode == 0, proc.stderr
    log = read_log(tmp_path / "old.mcap")
    mag = log.stream("/magnetic")
    np.testing.assert_array_equal(mag["sensor_id"], [0, 1, 2])
    np.testing.assert_array_equal(mag["field_mT"], truth.field)  # columns back in id order
    rig = log.meta_json("rig")
    assert rig["magnetic"]["sensor_ids"] == [0, 1, 2] and rig["magnetic"]["source"] == "import"
    assert "sim" not in rig
    assert rig["magnetic"]["rate_hz"] == pytest.approx(100.0, rel=1e-3)  # the robot's 100 Hz stamps
    assert "wrote" in proc.stderr and "3 sensors" in proc.stderr


def test_ros2_storage_file_opens_its_bag_directory(tmp_path: Path) -> None:
    truth = make_truth(seed=2)
    bag = write_bag(tmp_path / "r2", truth, ros=2, storage="mcap", poses="pose")
    storage_file = next(bag.glob("*.mcap"))
    log = read_log(import_source(storage_file, tmp_path / "o.mcap", joint_id=0).path)
    np.testing.assert_array_equal(log.stream("/magnetic")["field_mT"], truth.field)


def test_ros1_bag_without_suffix_and_ground_truth_in_another_convention(tmp_path: Path) -> None:
    """A bag named like a crashed recorder's ``.bag.active``; joint angles given in ZYX."""
    truth = make_truth(seed=8)
    bag = write_bag(tmp_path / "in.bag", truth, ros=1, poses="tf")
    renamed = bag.rename(tmp_path / "session.bag.active")
    mapping = tmp_path / "m.toml"
    mapping.write_text('[bag]\njoint_id = 0\nground_truth_convention = "ZYX"\n')
    log = read_log(import_source(renamed, tmp_path / "o.mcap", map_path=mapping).path)
    jo = log.stream("/joint/orientation")
    np.testing.assert_allclose(jo["quat"], euler_to_quat(truth.gt_q, "ZYX"), atol=1e-12)
    np.testing.assert_allclose(
        euler_to_quat(jo["q"], "xyz"), jo["quat"], atol=1e-12
    )  # stored in the rig's convention
    assert log.metadata["import"]["source_kind"] == "ros1-bag"


def test_single_tracker_is_the_moving_one_with_a_fixed_base(tmp_path: Path) -> None:
    truth = make_truth(seed=3)
    bag = write_bag(tmp_path / "r2", truth, ros=2, poses="pose", joint_state_gt=False)
    # drop the base tracker: re-write with a mapping that names only the moving one
    mapping = tmp_path / "m.toml"
    mapping.write_text('[bag]\nmoving = "/vive/tracker_arm/pose"\n')
    said: list[str] = []
    log = read_log(
        import_source(bag, tmp_path / "o.mcap", joint_id=0, map_path=mapping, say=said.append).path
    )
    np.testing.assert_allclose(
        log.stream("/tracker/base")["quat"], np.tile([0, 0, 0, 1.0], (len(truth.pose_log), 1))
    )
    np.testing.assert_allclose(
        log.stream("/tracker/relative")["quat"], truth.moving_quat, atol=1e-12
    )
    assert "/joint/orientation" not in log.streams
    assert any("fixed frame" in s for s in said)


def test_trackers_that_cannot_be_told_apart_need_a_mapping(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth = make_truth(seed=4)
    names = ("tracker_1", "tracker_2")  # what the robot's tf tree called them: no base/moving hint
    bag = write_bag(
        tmp_path / "r2", truth, ros=2, poses="tf", joint_state_gt=False, frame_names=names
    )
    r = cli(capsys, "import", bag, "-o", tmp_path / "x.mcap", "--joint-id", "0")
    _errors_in_one_line(
        r,
        "cannot tell which poses are the base and the moving tracker",
        "tracker_1, tracker_2",
        "[bag] base",
    )
    assert not (tmp_path / "x.mcap").exists()

    mapping = tmp_path / "m.toml"
    mapping.write_text('[bag]\nbase = "tracker_torso"\nmoving = "tracker_2"\n')
    r = cli(capsys, "import", bag, "-o", tmp_path / "x.mcap", "--joint-id", "0", "--map", mapping)
    _errors_in_one_line(r, "bag.base", "tracker_torso", "tracker_1, tracker_2")

    mapping.write_text('[bag]\nbase = "/tracker_1"\nmoving = "tracker_2"\n')
    log = read_log(import_source(bag, tmp_path / "ok.mcap", joint_id=0, map_path=mapping).path)
    assert log.stream("/tracker/state")["serial"].tolist() == ["tracker_1", "tracker_2"]
    np.testing.assert_allclose(log.stream("/tracker/moving")["quat"], truth.moving_quat, atol=1e-12)

    # with a joint-state ground truth the ambiguous poses are skipped, and the user is told
    bag2 = write_bag(tmp_path / "r2gt", truth, ros=2, poses="tf", frame_names=names)
    said: list[str] = []
    log = read_log(import_source(bag2, tmp_path / "gt.mcap", joint_id=0, say=said.append).path)
    assert "/tracker/base" not in log.streams and "/joint/orientation" in log.streams
    assert any("cannot tell base from moving" in line for line in said)


def test_one_transform_topic_carrying_two_trackers_is_split_and_the_still_one_is_the_base(
    tmp_path: Path,
) -> None:
    """One TransformStamped topic for every tracked device, told apart by child_frame_id only
    (names without a base/moving hint): one tracker per child frame, the one standing still is
    the base, and the ground truth is the moving tracker relative to it."""
    truth = make_truth(seed=6)
    m = len(truth.pose_log)
    rng = np.random.default_rng(6)
    truth.base_pos = np.array([2.0, 0.9, -1.5]) + rng.normal(0, 2e-4, (m, 3))  # Vive jitter
    still = Rotation.from_euler("xyz", [20, -35, 60], degrees=True)
    jitter = Rotation.from_rotvec(rng.normal(0, 2e-4, (m, 3)))
    truth.base_quat = (still * jitter).as_quat()
    names = ("LHR-0A1B2C3D", "LHR-9F8E7D6C")
    bag = write_bag(
        tmp_path / "r2",
        truth,
        ros=2,
        poses="transform",
        joint_state_gt=False,
        frame_names=names,
        one_topic=True,
    )
    said: list[str] = []
    log = read_log(import_source(bag, tmp_path / "x.mcap", joint_id=0, say=said.append).path)
    assert any("carries 2 child frames" in line for line in said), said
    assert any(f"{names[0]} stands still" in line for line in said), said
    assert log.stream("/tracker/state")["serial"].tolist() == list(names)
    rel = log.stream("/tracker/relative")["quat"]
    want = relative_rotation(truth.base_quat, truth.moving_quat)
    assert (Rotation.from_quat(rel).inv() * Rotation.from_quat(want)).magnitude().max() < 1e-9
    assert log.metadata["import"]["ground_truth_frame"] == "tracker-relative"


def test_bag_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = make_truth(n=30, seed=1)
    bag = write_bag(tmp_path / "in.bag", truth, ros=1, poses="tf")
    out = tmp_path / "o.mcap"

    r = cli(capsys, "import", bag, "-o", out)
    _errors_in_one_line(r, "several joints", "[0, 1]", "--joint-id")
    r = cli(capsys, "import", bag, "-o", out, "--joint-id", "3")
    _errors_in_one_line(r, "joint id 3", "ids present: [0, 1]")

    mapping = tmp_path / "m.toml"
    mapping.write_text('[bag]\nmagnetic_topic = "/chatter"\n')
    r = cli(capsys, "import", bag, "-o", out, "--map", mapping)
    _errors_in_one_line(r, "bag.magnetic_topic", "std_msgs/msg/String", "cannot read")
    mapping.write_text('[bag]\nmagnetic_topc = "/roboy/middleware/MagneticSensor"\n')
    r = cli(capsys, "import", bag, "-o", out, "--map", mapping)
    _errors_in_one_line(r, "m.toml", "bag.magnetic_topc", "unknown key", "magnetic_topic")

    rig = tmp_path / "rig.toml"
    rig.write_text(
        (Path(__file__).resolve().parents[1] / "joint_calib/rigs/sim-shoulder-left.toml")
        .read_text()
        .replace("sensor_ids = [0, 1, 2, 3]", "sensor_ids = [0, 1, 2]")
        .replace(
            "[[sim.sensors]]\nposition_m = [0.022325, 0.006675, 0.0]\n"
            "orientation_deg = [0.0, 0.0, 90.0]\n",
            "",
        )
    )
    r = cli(capsys, "import", bag, "-o", out, "--rig", rig)
    _errors_in_one_line(r, "3 sensors", "the source has 4")
    assert not out.exists()

    # a bag whose only topic is a type import cannot read
    only = tmp_path / "only.bag"
    store = typestore(1)
    with Writer1(only) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(
            c,
            T0_NS,
            store.serialize_ros1(
                store.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"
            ),
        )
    r = cli(capsys, "import", only, "-o", out)
    _errors_in_one_line(r, "no MagneticSensor topic", "/chatter (std_msgs/msg/String)")

    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)) * 8)
    r = cli(capsys, "import", junk, "-o", out)
    _errors_in_one_line(r, "junk.bin", "neither a ROS bag")
    r = cli(capsys, "import", tmp_path / "missing.bag", "-o", out)
    _errors_in_one_line(r, "missing.bag", "no such file")

    good = import_source(bag, tmp_path / "good.mcap", joint_id=0)
    r = cli(capsys, "import", good.path, "-o", out)
    _errors_in_one_line(r, "already a joint-calib log")
    r = cli(capsys, "import", bag, "-o", good.path, "--joint-id", "0")
    _errors_in_one_line(r, "already exists", "--force")
    r = cli(capsys, "import", bag, "-o", good.path, "--joint-id", "0", "--force")
    assert r.code == 0


@settings(max_examples=40, deadline=None)
@given(
    angles=st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=8),
    axis=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.1, 1)),
    frac=st.floats(0.0, 1.0),
)
def test_pose_pairing_interpolates_on_the_geodesic(
    angles: list[float], axis: tuple[float, float, float], frac: float
) -> None:
    """Base poses sampled at other times than the moving ones: exact at samples, slerp between."""
    ax = np.asarray(axis) / np.linalg.norm(axis)
    rot = np.cumsum(np.abs(angles)) * 0.3  # increasing rotation about one axis (< π per step)
    t = np.arange(len(rot), dtype=np.int64) * 10_000_000
    quat = Rotation.from_rotvec(rot[:, None] * ax).as_quat()
    pos = np.c_[rot, -rot, 2 * rot]
    at = np.concatenate([t, t[:-1] + np.int64(frac * 10_000_000)])
    p, q, valid = _sample_poses(t, pos, quat, at, max_gap_ns=20_000_000)
    assert valid.all()
    n = len(t)
    assert (Rotation.from_quat(q[:n]).inv() * Rotation.from_quat(quat)).magnitude().max() < 1e-9
    expect = rot[:-1] + (at[n:] - t[:-1]) / 1e7 * np.diff(rot)
    got = Rotation.from_quat(q[n:])
    assert (got.inv() * Rotation.from_rotvec(expect[:, None] * ax)).magnitude().max() < 1e-7
    np.testing.assert_allclose(p[n:, 0], expect, atol=1e-9)
    _, _, gap_valid = _sample_poses(t, pos, quat, at, max_gap_ns=1)
    assert not gap_valid[n:][(at[n:] - t[:-1] > 1) & (t[1:] - at[n:] > 1)].any()
