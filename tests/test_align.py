"""calibrate + align on simulated logs: the Must-show figures, faults, splits, CLI, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from joint_calib.calibrate.align import align_log, align_logs
from joint_calib.calibrate.dataset import load_dataset
from joint_calib.calibrate.evaluate import compare_with_sim_truth
from joint_calib.calibrate.logs import load_log_data
from joint_calib.collect.log_format import (
    INJECT_ERROR_VALUE,
    INJECT_FROZEN,
    INJECT_SPIKE,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRACKER_TRUTH,
    TOPIC_SIM_TRUTH,
    JointOrientationBatch,
    LogWriter,
    MagneticBatch,
    read_log,
)
from joint_calib.rig import load_rig
from tests.helpers import RECORDINGS, cli, run_cli


@pytest.fixture(scope="module")
def aligned_sim(sim_log: Path):
    """The session's 60 s simulated log (default rig) aligned once, with its truth comparison."""
    a = align_log(sim_log)
    return a, compare_with_sim_truth(sim_log, a.frames, a.entry)


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory) -> list[Path]:
    """Three 15 s simulated logs of the default rig (different seeds: different mountings)."""
    from joint_calib.collect.recorder import record

    d = tmp_path_factory.mktemp("short")
    paths = []
    for seed in (11, 12, 13):
        p = d / f"s{seed}.mcap"
        record(load_rig(), p, duration_s=15, seed=seed, speed="max")
        paths.append(p)
    return paths


def _print_figures(name: str, a, cmp: dict) -> None:
    tc = a.entry.truth_check
    nn, raw = cmp["nearest_receive_time_with_our_mounting"], cmp["nearest_receive_time_no_mounting"]
    print(
        f"\n[{name}] clock offset error {tc.clock_offset_error_ms:+.3f} ms (± "
        f"{a.entry.clock.uncertainty_ns / 1e6:.3f}); mount X "
        f"{tc.mount_base_error_deg:.4f}°, Y {tc.mount_moving_error_deg:.4f}°\n[{name}] "
        f"ground truth vs /sim/truth: median {cmp['ours']['median_deg']:.4f}° (tracker-noise floor "
        f"{cmp['floor_median_deg']:.4f}°, ratio {cmp['ratio_to_floor']:.2f}), p99 "
        f"{cmp['ours']['p99_deg']:.4f}°\n[{name}] nearest neighbour on receive time (robot's "
        f"method): with our mounting median {nn['median_deg']:.4f}° p99 {nn['p99_deg']:.4f}°; "
        f"without mounting calibration median {raw['median_deg']:.2f}°"
    )


def test_must_show_ground_truth_accuracy(aligned_sim) -> None:
    a, cmp = aligned_sim
    _print_figures("sim 60 s seed 3", a, cmp)
    tc = a.entry.truth_check
    assert abs(tc.clock_offset_error_ms) < 1.0  # magnetic period is ~15 ms
    assert tc.mount_base_error_deg < 0.3 and tc.mount_moving_error_deg < 0.3
    assert cmp["ours"]["median_deg"] <= 1.5 * cmp["floor_median_deg"]
    assert cmp["ours"]["p99_deg"] < 1.0
    assert cmp["gt_valid_percent"] > 99
    # the improvement over the robot's nearest-neighbour synchronisation is large and measured
    assert (
        cmp["ours"]["median_deg"] * 5 < cmp["nearest_receive_time_with_our_mounting"]["median_deg"]
    )
    # the uncertainty the file reports is honest: the true error is within 4 sigma
    assert abs(tc.clock_offset_error_ms) < 4 * a.entry.clock.uncertainty_ns / 1e6 + 0.05
    # the robot response was found too (delay includes the 22 ms tracker latency)
    assert abs(tc.delay_error_s) < 0.005 and abs(tc.tau_error_s) < 0.005


def test_dataset_rows_are_every_magnetic_reading(aligned_sim, sim_log: Path) -> None:
    a, _ = aligned_sim
    log = read_log(sim_log, topics=[TOPIC_MAGNETIC, TOPIC_SIM_TRUTH])
    f = a.frames
    assert len(f) == len(log.stream(TOPIC_MAGNETIC))
    assert np.all(np.diff(f["time_ns"].to_numpy()) > 0)
    offset = a.entry.clock.offset_ns
    np.testing.assert_array_equal(
        f["time_ns"].to_numpy() + int(round(offset)),
        np.sort(log.stream(TOPIC_MAGNETIC).publish_time_ns),
    )
    # q and quat describe the same rotation
    r_q = Rotation.from_euler("xyz", f[["q0", "q1", "q2"]].to_numpy())
    r_quat = Rotation.from_quat(f[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy())
    assert np.degrees((r_q.inv() * r_quat).magnitude()).max() < 1e-6
    # targets lead the true angles by the robot's lag: close but not equal
    err = np.abs(
        f[["target_q0", "target_q1", "target_q2"]].to_numpy() - f[["q0", "q1", "q2"]].to_numpy()
    )
    assert np.nanmedian(err) < 0.15 and np.nanmedian(err) > 1e-3


def test_faulty_log_faults_flagged_clean_log_not() -> None:
    faulty, clean = RECORDINGS / "faulty.mcap", RECORDINGS / "clean.mcap"
    for path, is_faulty in ((faulty, True), (clean, False)):
        data = load_log_data(path)
        sim = read_log(path, topics=[TOPIC_SIM_TRUTH]).stream(TOPIC_SIM_TRUTH)
        i = np.searchsorted(sim.publish_time_ns, data.mag_t_ns)
        assert np.all(sim.publish_time_ns[i] == data.mag_t_ns)
        inj = sim["injected"][i]
        flagged = ~data.flags.ok
        if is_faulty:
            rates = {}
            for bit, name in (
                (INJECT_ERROR_VALUE, "error_value"),
                (INJECT_SPIKE, "spike"),
                (INJECT_FROZEN, "frozen"),
            ):
                m = (inj & bit) != 0
                assert m.sum() > 5, name  # the sample log really has them
                rates[name] = float(flagged[m].mean())
            print(
                f"\nfaulty.mcap: flagged share of injected faults {rates}; "
                f"false flags on untouched readings {100 * flagged[inj == 0].mean():.3f} %"
            )
            assert rates["error_value"] == 1.0
            assert rates["spike"] >= 0.95 and rates["frozen"] >= 0.95
        else:
            print(f"\nclean.mcap: {100 * flagged.mean():.4f} % of readings flagged")
            assert flagged.mean() < 0.005


def test_faulty_log_ground_truth_avoids_tracker_losses() -> None:
    a = align_log(RECORDINGS / "faulty.mcap")
    cmp = compare_with_sim_truth(RECORDINGS / "faulty.mcap", a.frames, a.entry)
    tt = read_log(RECORDINGS / "faulty.mcap", topics=[TOPIC_SIM_TRACKER_TRUTH]).stream(
        TOPIC_SIM_TRACKER_TRUTH
    )
    lost = (tt["injected"] & 1).any(axis=1)
    assert lost.any()
    print(
        f"\nfaulty.mcap ground truth: median {cmp['ours']['median_deg']:.4f}°, p99 "
        f"{cmp['ours']['p99_deg']:.4f}°, valid {cmp['gt_valid_percent']:.1f} % of rows; clock "
        f"error {a.entry.truth_check.clock_offset_error_ms:+.3f} ms"
    )
    # rows whose instant falls inside a tracking loss never claim valid ground truth
    t = a.frames["time_ns"].to_numpy()
    k = np.clip(np.searchsorted(tt.publish_time_ns, t), 1, len(tt) - 1)
    inside_loss = lost[k] & lost[k - 1]
    assert inside_loss.any() and not a.frames["gt_valid"].to_numpy()[inside_loss].any()
    assert cmp["ours"]["p99_deg"] < 1.0
    assert abs(a.entry.truth_check.clock_offset_error_ms) < 1.0
    # flagged readings are kept, not removed
    assert len(a.frames) == len(
        read_log(RECORDINGS / "faulty.mcap", topics=[TOPIC_MAGNETIC]).stream(TOPIC_MAGNETIC)
    )
    assert (~a.frames[[f"mag_s{k}_ok" for k in range(4)]].to_numpy()).sum() > 50


def test_joint_orientation_log_skips_mounting(sim_log: Path, tmp_path: Path) -> None:
    """A log whose ground truth is already the joint orientation (as an importer writes it)."""
    src = read_log(sim_log, topics=[TOPIC_MAGNETIC, TOPIC_SIM_TRACKER_TRUTH])
    mag, tt = src.stream(TOPIC_MAGNETIC), src.stream(TOPIC_SIM_TRACKER_TRUTH)
    out = tmp_path / "imported.mcap"
    with LogWriter(out) as w:
        w.add_metadata("sim_truth", {"json": json.dumps(src.meta_json("sim_truth"))})
        w.write_magnetic(
            MagneticBatch(
                mag.log_time_ns,
                mag.publish_time_ns,
                mag["field_mT"],
                mag["status"],
                mag["temperature_c"],
                mag["frame_counter"],
            )
        )
        # stamped on the poll clock, like the trackers it came from
        w.write_joint_orientation(
            JointOrientationBatch(
                tt.publish_time_ns,
                tt.publish_time_ns,
                tt["q"],
                Rotation.from_euler("xyz", tt["q"]).as_quat(),
                np.ones(len(tt), bool),
            )
        )
    a = align_log(out)
    assert a.entry.ground_truth_source == "joint_orientation"
    assert a.entry.mounting.skipped is not None
    assert any("mounting calibration skipped" in w for w in a.warnings)
    assert abs(a.entry.truth_check.clock_offset_error_ms) < 1.0
    cmp_sim = read_log(sim_log, topics=[TOPIC_SIM_TRUTH]).stream(TOPIC_SIM_TRUTH)
    i = np.searchsorted(
        cmp_sim.publish_time_ns,
        a.frames["time_ns"].to_numpy() + int(round(a.entry.clock.offset_ns)),
    )
    err = np.degrees(
        (
            Rotation.from_quat(cmp_sim["quat"][i]).inv()
            * Rotation.from_quat(a.frames[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy())
        ).magnitude()
    )
    assert np.median(err[a.frames["gt_valid"].to_numpy()]) < 0.05
    assert a.frames["target_q0"].isna().all()  # no targets in this log


def test_by_log_split_in_parallel_and_deterministic(short_logs: list[Path], tmp_path: Path) -> None:
    ds, cal = align_logs(short_logs, tmp_path / "a", split="by-log", workers=2)
    assert set(ds.frames["split"]) == {"train", "val", "test"}
    per_log = ds.frames.groupby("log_index")["split"].nunique()
    assert (per_log == 1).all()  # whole logs
    assert len(cal.logs) == 3 and not cal.combined.consistent  # three seeds, three mountings
    # source logs keep the command-line order
    assert [s.path for s in ds.info.source_logs] == [str(p) for p in short_logs]
    # same logs in another order, one worker, reusing the calibration: each log's rows and split
    # are the same (only their position in the dataset follows the new order)
    ds2, cal2 = align_logs(
        list(reversed(short_logs)), tmp_path / "b", split="by-log", workers=1, calibration=cal
    )
    assert [s.path for s in ds2.info.source_logs] == [str(p) for p in reversed(short_logs)]
    for i in range(len(short_logs)):
        j = len(short_logs) - 1 - i
        a = ds.frames[ds.frames["log_index"] == i].drop(columns=["log_index", "episode_index"])
        b = ds2.frames[ds2.frames["log_index"] == j].drop(columns=["log_index", "episode_index"])
        pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True))
    assert [e.clock for e in cal2.logs] == [e.clock for e in reversed(cal.logs)]
    assert ds.stats == ds2.stats
    # stats come from the train split only
    train = ds.split("train")
    assert ds.stats["q0"]["count"] == int(train["gt_valid"].sum())


def test_align_cli_truncated_and_reuse_of_calibration(tmp_path: Path) -> None:
    trunc = RECORDINGS / "truncated.mcap"
    cal_path = tmp_path / "cal.json"
    res = run_cli("calibrate", trunc, "-o", cal_path, "--json")
    assert res.returncode == 0, res.stderr
    cal = json.loads(res.stdout)
    assert cal == json.loads(cal_path.read_text())
    assert cal["format"] == "joint-calib-calibration" and cal["software_version"]
    entry = cal["logs"][0]
    for key in ("offset_ns", "uncertainty_ns", "method"):
        assert key in entry["clock"]
    assert "truncated" in res.stderr and "last complete chunk" in res.stderr
    for key in ("mount_base_std_deg", "residual_median_deg", "method"):
        assert key in entry["mounting"]

    out = tmp_path / "ds"
    res = run_cli(
        "align", trunc, "--calibration", cal_path, "-o", out, "--guard-s", "0.5",
        "--split", "contiguous",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    ds = load_dataset(out)
    recovered = read_log(trunc, topics=[TOPIC_MAGNETIC]).stream(TOPIC_MAGNETIC)
    assert not read_log(trunc, topics=[]).recovery.complete
    assert len(ds.frames) == len(recovered) > 100  # every reading up to the last complete chunk
    assert ds.info.calibration.logs[0].clock.offset_ns == entry["clock"]["offset_ns"]
    assert ds.info.split.guard_s == 0.5 and ds.info.source_logs[0].sha256 == entry["log"]["sha256"]
    # two boundaries (train|val, val|test), each with one run of guard rows spanning ~0.5 s
    labels = ds.frames["split"].to_numpy()
    t = ds.frames["time_ns"].to_numpy() / 1e9
    is_guard = labels == "guard"
    runs = np.split(
        np.flatnonzero(is_guard), np.flatnonzero(np.diff(np.flatnonzero(is_guard)) > 1) + 1
    )
    assert len(runs) == 2
    for run in runs:
        assert 0.45 <= t[run[-1]] - t[run[0]] <= 0.5
        assert labels[run[0] - 1] != labels[run[-1] + 1]  # it separates two different splits
    res = run_cli("align", trunc, "-o", out)
    assert res.returncode == 2 and "already exists" in res.stderr

    res = run_cli("info", out, "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["rows"] == len(ds.frames) and set(summary["splits"]) == {
        "train",
        "val",
        "test",
        "guard",
    }
    assert sum(v["rows"] for v in summary["splits"].values()) == summary["rows"]
    # the guard split is two separate runs: its duration is what they span, not first-to-last row
    guard_span = sum(t[run[-1]] - t[run[0]] for run in runs)
    assert summary["splits"]["guard"]["duration_s"] == pytest.approx(guard_span, abs=0.01)
    assert sum(v["duration_s"] for v in summary["splits"].values()) <= t[-1] - t[0] + 0.01
    res = run_cli("info", out)
    assert res.returncode == 0 and "gt valid" in res.stdout


def test_info_log_has_health_section() -> None:
    res = run_cli("info", RECORDINGS / "faulty.mcap", "--json")
    assert res.returncode == 0, res.stderr
    h = json.loads(res.stdout)["health"]
    flags = h["magnetic"]["flags"]
    assert (
        sum(f["spike"] for f in flags.values()) > 0 and sum(f["frozen"] for f in flags.values()) > 0
    )
    assert h["magnetic"]["dropped"] > 0
    assert h["trackers"]["not_ok"] > 0 and h["trackers"]["settling"] > 0
    res = run_cli("info", RECORDINGS / "faulty.mcap")
    assert res.returncode == 0 and "flagged" in res.stdout and "quaternion sign flips" in res.stdout
    # two different counts, two different names: the driver's status bits and calibrate's flags;
    # the summary's tracker "valid" and the health's (stricter, settling excluded)
    # ground-truth share
    assert (
        "driver status flags per sensor" in res.stdout
        and "flagged readings per sensor" not in res.stdout
    )
    assert f"usable as ground truth {h['trackers']['valid_percent']:.2f} %" in res.stdout


@pytest.mark.parametrize("command", ["calibrate", "align"])
def test_bad_logs_exit_2_with_one_line(command: str, tmp_path: Path) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    only_mag = tmp_path / "only-magnetic.mcap"
    with LogWriter(only_mag) as w:
        n = 100
        w.write_magnetic(
            MagneticBatch(
                np.arange(n, dtype=np.int64) * 15_000_000,
                np.arange(n, dtype=np.int64) * 15_000_000,
                np.ones((n, 4, 3), np.float32),
                np.zeros((n, 4), np.uint32),
            )
        )
    cases = {
        not_mcap: "not an MCAP file",
        empty: "file is empty",
        only_mag: "no /tracker/relative",
        tmp_path / "missing.mcap": "no such log file",
    }
    for path, needle in cases.items():
        res = run_cli(command, path, "-o", tmp_path / "out")
        assert res.returncode == 2, (path, res.stderr)
        lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and needle in lines[0] and str(path) in lines[0], res.stderr
        assert "Traceback" not in res.stderr


def test_log_without_targets_names_the_channel(short_logs: list[Path], tmp_path: Path) -> None:
    src = read_log(short_logs[0])
    out = tmp_path / "no-targets.mcap"
    rel, st, mag = (
        src.stream("/tracker/relative"),
        src.stream("/tracker/state"),
        src.stream(TOPIC_MAGNETIC),
    )
    base, moving = src.stream("/tracker/base"), src.stream("/tracker/moving")
    from joint_calib.collect.log_format import TrackerBatch

    with LogWriter(out) as w:
        w.add_metadata("rig", src.meta_json("rig"))
        w.add_metadata("sim_truth", {"json": json.dumps(src.meta_json("sim_truth"))})
        w.write_magnetic(
            MagneticBatch(mag.log_time_ns, mag.publish_time_ns, mag["field_mT"], mag["status"])
        )
        w.write_trackers(
            TrackerBatch(
                rel.log_time_ns,
                rel.publish_time_ns,
                np.stack([base["position_m"], moving["position_m"]], 1),
                np.stack([base["quat"], moving["quat"]], 1),
                st["pose_valid"],
                st["connected"],
                st["tracking_result"],
            )
        )
    # no targets and no readable rig (no nominal layout): the mounting cannot be identified, so
    # the ground truth stays in the tracker's frame, said (test_frames: from the field)
    res = run_cli("calibrate", out, "-o", tmp_path / "c.json")
    assert res.returncode == 0, res.stderr
    own = json.loads((tmp_path / "c.json").read_text())["logs"][0]
    assert own["frame"] == "tracker-relative" and "no commanded targets" in own["frame_note"]
    assert "cannot be identified" in res.stderr and "--rig" in res.stderr
    # with a calibration of the same session it aligns, reusing the mounting, estimating the clock
    from joint_calib.calibrate.align import calibrate_paths
    from joint_calib.calibrate.calibration import read_calibration, write_calibration

    cal_path = tmp_path / "cal.json"
    write_calibration(
        cal_path, calibrate_paths([short_logs[0]], settle_s=3.0, knot=1.0, workers=1, command=None)
    )
    ds, _ = align_logs([out], tmp_path / "ds", calibration=read_calibration(cal_path))
    entry = ds.info.calibration.logs[0]
    assert "given calibration" in entry.mounting.source
    assert abs(entry.truth_check.clock_offset_error_ms) < 1.0
    assert ds.frames["gt_valid"].mean() > 0.95


def test_bad_options_and_foreign_output_dirs_exit_2_before_any_work(tmp_path: Path, capsys) -> None:
    trunc = RECORDINGS / "truncated.mcap"
    cases = {
        ("align", "--guard-s", "-1"): "--guard-s -1.0: expected >= 0",
        ("align", "--episode-gap-s", "0"): "--episode-gap-s 0.0: expected > 0",
        ("align", "--settle-s", "-1"): "--settle-s -1.0: expected >= 0",
        ("align", "--error-knots-s", "-0.5"): "--error-knots-s -0.5: expected >= 0",
        ("align", "--workers", "0"): "--workers 0: expected at least 1",
        ("calibrate", "--settle-s", "-2"): "--settle-s -2.0: expected >= 0",
        ("calibrate", "--workers", "-1"): "--workers -1: expected at least 1",
        (
            "align",
            "--split",
            "random",
        ): "Invalid value for '--split': 'random' is not one of 'auto', 'contiguous', "
        "'interleaved', 'by-log'",
    }
    for (command, *opts), needle in cases.items():
        r = cli(capsys, command, trunc, *opts, "-o", tmp_path / f"out-{command}")
        lines = r.err.strip().splitlines()
        assert r.code == 2 and lines[-1].startswith(f"error: {needle}"), (opts, r.err)
        assert (
            len([ln for ln in lines if ln.startswith("error:")]) == 1 and "Traceback" not in r.err
        )
        assert not (tmp_path / f"out-{command}").exists()
    # a directory holding something else (a model directory, notes) is never mixed with a dataset,
    # not even with --force; an empty directory is fine
    model_like = tmp_path / "model"
    model_like.mkdir()
    (model_like / "config.json").write_text("{}")
    for force in ((), ("--force",)):
        r = cli(capsys, "align", trunc, "-o", model_like, *force)
        assert (
            r.code == 2
            and "not a dataset (holds config.json)" in r.err
            and str(model_like) in r.err
        ), r.err
        assert sorted(p.name for p in model_like.iterdir()) == ["config.json"]
    # calibrate's -o: a directory or a path below a file is refused up front; a new folder is made
    r = cli(capsys, "calibrate", trunc, "-o", model_like)
    assert (
        r.code == 2
        and r.err.strip() == f"error: {model_like}: is a directory; -o names the file to write"
    ), r.err
    r = cli(capsys, "calibrate", trunc, "-o", model_like / "config.json" / "c.json")
    assert (
        r.code == 2 and "is a file, not a folder" in r.err and len(r.err.strip().splitlines()) == 1
    ), r.err
    r = cli(capsys, "calibrate", trunc, "-o", tmp_path / "new" / "c.json")
    assert r.code == 0, r.err
    written = (tmp_path / "new" / "c.json").read_text()
    assert json.loads(written)["format"] == "joint-calib-calibration"
    # an existing calibration is kept unless --force; with --force it is replaced whole
    r = cli(capsys, "calibrate", trunc, "-o", tmp_path / "new" / "c.json")
    assert r.code == 2 and "already exists; pass --force" in r.error_line
    assert (tmp_path / "new" / "c.json").read_text() == written
    r = cli(capsys, "calibrate", trunc, "-o", tmp_path / "new" / "c.json", "--force")
    assert r.code == 0, r.err
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["c.json"]  # no temp files
    empty = tmp_path / "empty"
    empty.mkdir()
    r = cli(capsys, "align", trunc, "-o", empty)
    assert r.code == 0, r.err
    assert len(load_dataset(empty).frames) > 100


# ---- the clock search's Gram matrix from moments: the same numbers as the plain one -----------


@pytest.mark.parametrize("degree", [2, 7, 17])
def test_clock_gram_from_moments_is_the_feature_gram(degree: int) -> None:
    from joint_calib.calibrate.clock import ChebyshevGram, chebyshev_features

    rng = np.random.default_rng(degree)
    u = np.clip(rng.normal(0, 0.45, (3000, 3)), -1, 1)
    gram = ChebyshevGram(degree)
    for a in range(0, len(u), 1000):  # added in blocks, as the search adds them
        gram.add(
            [np.polynomial.chebyshev.chebvander(u[a : a + 1000, d], 2 * degree) for d in (0, 1, 2)]
        )
    phi = chebyshev_features(u, degree)
    want = phi.T @ phi
    got = gram.matrix()
    assert got.shape == want.shape
    assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()
    gram.reset()
    assert not gram.matrix().any()


def test_clock_offset_as_with_the_plain_normal_equations(sim_log: Path, monkeypatch) -> None:
    """The fast Gram matrix changes the clock search's cost, not its answer: the offset and its
    uncertainty agree with those of ``Φᵀ·Φ`` to float noise."""
    from joint_calib.calibrate import clock

    class PlainGram:
        def __init__(self, degree: int) -> None:
            self.degree = degree
            self.g = np.zeros((clock.n_terms(degree),) * 2)

        def reset(self) -> None:
            self.g[:] = 0.0

        def add(self, t: list[np.ndarray]) -> None:
            phi = clock.chebyshev_features(
                np.stack([v[:, 1] for v in t], axis=1), self.degree
            )  # T_1(u) = u
            self.g += phi.T @ phi

        def matrix(self) -> np.ndarray:
            return self.g.copy()

    data = load_log_data(sim_log)
    truth = data.truth
    args = (truth.t_ns[truth.valid], truth.quat[truth.valid], data.mag_t_ns, data.field_mT)
    fast = clock.estimate_clock_offset(*args, data.flags.ok)
    monkeypatch.setattr(clock, "ChebyshevGram", PlainGram)
    plain = clock.estimate_clock_offset(*args, data.flags.ok)
    assert "field regression" in fast.method and fast.method == plain.method
    assert len(fast.iterations) == len(plain.iterations)
    # float noise: the Gram matrices agree to ~1e-16, which the degree-17 fit's conditioning
    # amplifies to ~1 ns in the offset on this minute of data (0.06 ns on ten minutes), far
    # below its ~0.16 ms std; the std (a spread of leave-one-block-out roots, differences of
    # near-equal sums) moves by ~1e-6 of itself
    assert abs(fast.offset_ns - plain.offset_ns) < 1e-4 * plain.uncertainty_ns
    assert fast.uncertainty_ns == pytest.approx(plain.uncertainty_ns, rel=1e-4)


@pytest.mark.parametrize("seq", ["xyz", "XYZ", "zyx", "ZXZ", "yxz"])
def test_euler_rotation_is_scipys_to_the_last_bit(seq: str) -> None:
    """The mounting's fast Euler conversion: the same quaternions as scipy's, bit for bit, so
    the calibration is what it was; shapes and sequences it does not handle go to scipy."""
    from joint_calib.calibrate.interp import euler_rotation

    rng = np.random.default_rng(len(seq) + ord(seq[0]))
    angles = rng.uniform(-7, 7, (20_000, 3))
    np.testing.assert_array_equal(
        euler_rotation(seq, angles).as_quat(), Rotation.from_euler(seq, angles).as_quat()
    )
    one = angles[0]
    np.testing.assert_array_equal(
        euler_rotation(seq, one).as_quat(), Rotation.from_euler(seq, one).as_quat()
    )
    with pytest.raises(ValueError):
        euler_rotation("xxz", angles)  # scipy's own refusal


def test_block_medians_are_numpys_nan_aware_ones() -> None:
    """The spike test's fast block medians: ``np.nanmedian``'s values exactly, blocks with and
    without NaN (flagged readings, an all-NaN block, odd and even block lengths)."""
    from joint_calib.calibrate.health import _nanmedian_blocks

    rng = np.random.default_rng(5)
    for block in (6, 7, 64):
        x = np.abs(rng.standard_normal((400, block, 6)))
        x[rng.random(x.shape) < 2e-4] = np.nan
        x[3] = np.nan
        with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
            want = np.nanmedian(x, axis=1)
        with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
            got = _nanmedian_blocks(x)
        np.testing.assert_array_equal(got, want)
        assert np.isnan(got[3]).all() and np.isfinite(got[0]).all()


def test_align_imports_only_what_it_uses_and_warns_from_the_lean_coverage(tmp_path):
    """A short log's align pays no import it does not use: it writes its rows as arrays, so
    pandas (~0.2 s of a 10-minute log's ~2 s) is never imported, nor scipy.ndimage and
    scipy.interpolate (the running median and the spline basis are numpy's); and the coverage
    it warns about is the train-distance share alone, the same warnings as the full one's."""
    import subprocess
    import sys

    from joint_calib.calibrate.coverage import split_coverage

    out = tmp_path / "ds"
    code = (
        "import sys, joint_calib.cli as c\n"
        "try:\n"
        f"    c.main(['align', {str(RECORDINGS / 'clean.mcap')!r}, '-o', {str(out)!r}])\n"
        "except SystemExit as e:\n"
        "    unused = ('pandas', 'scipy.ndimage', 'scipy.interpolate')\n"
        "    print('exit', e.code, *[m for m in unused if m in sys.modules])\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.stdout.split() == ["exit", "0"], res.stdout + res.stderr
    ds = load_dataset(out)
    full, lean = split_coverage(ds), split_coverage(ds, limits=False)
    assert lean["warnings"] == full["warnings"]
    for name, entry in lean["splits"].items():
        assert (
            "limits_covered_percent" not in entry
            and "limits_covered_percent" in full["splits"][name]
        )
        assert {
            k: v for k, v in full["splits"][name].items() if k != "limits_covered_percent"
        } == entry


@pytest.mark.parametrize("n", [1, 2, 5, 7, 8, 4000])
def test_running_median_is_scipys_median_filter(n: int) -> None:
    """The spike test's running median (numpy, no scipy.ndimage import): exactly the values of
    ``median_filter(mode="nearest")`` for odd windows, at the ends, with NaN (interpolated over,
    NaN again unless ``everywhere``), infinities and a column with no finite value; an even
    window is still scipy's own."""
    from scipy.ndimage import median_filter

    from joint_calib.calibrate.health import _interpolated, running_median

    rng = np.random.default_rng(n)
    x = rng.normal(0, 5, (n, 4)).round(1)  # ties, as quantised readings have
    x[:: max(n // 7, 2), 0] = np.nan
    x[n // 2, 1] = np.inf
    x[0, 2] = -np.inf
    x[:, 3] = np.nan
    for window in (1, 3, 7, 9, 6):
        want = median_filter(_interpolated(x), size=(window, 1), mode="nearest")
        got = running_median(x, window, everywhere=True)
        np.testing.assert_array_equal(got, want, err_msg=f"window {window}")
        masked = running_median(x, window)
        np.testing.assert_array_equal(masked, np.where(np.isfinite(x), want, np.nan))


def test_bspline_design_matrix_is_scipys_bit_for_bit() -> None:
    """The tracking-error spline's basis (no scipy.interpolate import): the same CSR array as
    ``BSpline.design_matrix``, value for value, at the knots, at both ends and between, for the
    clamped knots the spline uses and for repeated inner knots."""
    from scipy.interpolate import BSpline

    from joint_calib.calibrate.mounting import bspline_design_matrix

    rng = np.random.default_rng(5)
    clamped = np.concatenate([[0.0] * 3, np.linspace(0, 60, 61), [60.0] * 3])
    repeated = np.array([0, 0, 0, 0, 1, 2, 2, 3, 5, 5, 5, 6, 6, 6, 6], float)
    for knots in (clamped, repeated):
        lo, hi = knots[3], knots[-4]
        x = np.sort(np.r_[rng.uniform(lo, hi, 3000), knots[3:-3], lo, hi])
        want = BSpline.design_matrix(x, knots, 3)
        got = bspline_design_matrix(x, knots, 3)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got.data, want.data)
        np.testing.assert_array_equal(got.indices, want.indices)
        np.testing.assert_array_equal(got.indptr, want.indptr)
