"""A simulated session written out in the robot's text style, imported back, and used like a
recording.

The simulator's readings (/magnetic) and truth (/sim/truth) become a text log in the rviz
plugin's header style (``time q.x q.y q.z q.w x y z magnet.x …``), so the data is learnable and
every imported value can be checked against the simulator's own.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from joint_calib.cli import COMMANDS
from joint_calib.collect.importers import import_source
from joint_calib.collect.importers.text import STYLE_TIME_Q_MAGNET
from joint_calib.collect.log_format import read_log
from tests.helpers import run_cli


@pytest.fixture(scope="module")
def robot_text_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(simulated log, the same session as the robot's text log)."""
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    d = tmp_path_factory.mktemp("e2e")
    sim = d / "sim.mcap"
    record(load_rig(), sim, duration_s=20, seed=11, speed="max")
    log = read_log(sim, topics=["/magnetic", "/sim/truth"])
    mag, truth = log.stream("/magnetic"), log.stream("/sim/truth")
    # one truth row per delivered reading (the default rig drops none)
    idx = np.searchsorted(truth.publish_time_ns, mag.publish_time_ns)
    assert np.array_equal(truth.publish_time_ns[idx], mag.publish_time_ns)
    pub = mag.publish_time_ns
    n, s = mag["field_mT"].shape[:2]
    header = "time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * s)
    quat = truth["quat"][idx]
    field = mag["field_mT"].reshape(n, s * 3)
    lines = [header]
    for i in range(
        n
    ):  # how the robot's plugin wrote it: seconds since the start, one row per reading
        lines.append(
            " ".join(
                [
                    f"{(pub[i] - pub[0]) / 1e9:.9f}",
                    *map(repr, quat[i].tolist()),
                    "0",
                    "0",
                    "0",
                    *map(repr, field[i].tolist()),
                ]
            )
            + " "
        )
    text = d / "data.log"
    text.write_text("\n".join(lines) + "\n")
    os.utime(
        text, ns=(int(pub[-1]), int(pub[-1]))
    )  # the plugin closed the file at the last reading
    return sim, text


def test_simulated_session_round_trips_through_the_robot_text_style(
    robot_text_log: tuple[Path, Path], tmp_path: Path
) -> None:
    sim_path, text = robot_text_log
    imported = read_log(import_source(text, tmp_path / "imported.mcap").path)
    sim = read_log(sim_path, topics=["/magnetic", "/sim/truth"])
    mag, truth = sim.stream("/magnetic"), sim.stream("/sim/truth")
    idx = np.searchsorted(truth.publish_time_ns, mag.publish_time_ns)

    got = imported.stream("/magnetic")
    np.testing.assert_array_equal(got["field_mT"], mag["field_mT"])
    np.testing.assert_array_equal(got.log_time_ns, mag.publish_time_ns)  # the text's only clock
    jo = imported.stream("/joint/orientation")
    err = (
        Rotation.from_quat(jo["quat"]).inv() * Rotation.from_quat(truth["quat"][idx])
    ).magnitude()
    assert err.max() < 1e-9
    np.testing.assert_allclose(jo["q"], truth["q"][idx], atol=1e-9)
    assert imported.metadata["import"]["header_style"] == STYLE_TIME_Q_MAGNET
    assert imported.metadata["import"]["ground_truth"] == "joint_orientation"


def _need_command(name: str) -> None:
    """The stage that provides ``name`` must be there: an imported log must go through it."""
    assert name in COMMANDS, (
        f"`joint-calib {name}` is not registered in joint_calib/cli.py COMMANDS"
    )


def test_imported_log_goes_through_align_and_train(
    robot_text_log: tuple[Path, Path], tmp_path: Path
) -> None:
    _need_command("align")
    _need_command("train")
    _, text = robot_text_log
    log = import_source(text, tmp_path / "imported.mcap").path  # the CLI itself: test_import_text
    ds = tmp_path / "ds"
    proc = run_cli("align", log, "-o", ds)
    assert proc.returncode == 0, proc.stderr
    assert "mounting calibration skipped" in proc.stderr  # align says it used the joint orientation
    from joint_calib.calibrate.dataset import load_dataset

    dataset = load_dataset(ds)
    frames = dataset.frames
    assert dataset.sensor_count == 4
    valid = frames[frames["gt_valid"]]
    assert len(valid) > 0.8 * len(frames)
    # ground truth came in as the joint's orientation: the dataset holds it unchanged
    truth = read_log(log, topics=["/joint/orientation"]).stream("/joint/orientation")
    at = np.clip(
        np.searchsorted(truth.publish_time_ns, valid["time_ns"].to_numpy()), 0, len(truth) - 1
    )
    err = (
        Rotation.from_quat(valid[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy()).inv()
        * Rotation.from_quat(truth["quat"][at])
    ).magnitude()
    assert np.degrees(np.median(err)) < 0.5
    model = tmp_path / "model"
    proc = run_cli("train", ds, "--model", "mlp", "-o", model, "--epochs", "1")
    assert proc.returncode == 0, proc.stderr
