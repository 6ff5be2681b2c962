"""Import of text and CSV logs: the robot's two header styles, mappings, wrapping time counters."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from joint_calib.collect.importers import import_source
from joint_calib.collect.importers.text import (
    STYLE_MAPPING,
    STYLE_Q_MXYZ,
    STYLE_ROSTOPIC,
    STYLE_TIME_Q_MAGNET,
    detect_layout,
    read_table,
    unwrap_counter,
)
from joint_calib.collect.log_format import SENSOR_ERROR_VALUE, SENSOR_MISSING, read_log
from joint_calib.rotations import canonical_quat, euler_to_quat, quat_to_euler
from tests.helpers import CliResult, cli, run_cli

MTIME_NS = 1_712_000_000_000_000_000  # the file's modification time: where a relative log ends


def _one_error(r: CliResult, *needles: str) -> None:
    assert r.code == 2, r.err
    lines = [ln for ln in r.err.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and all(ln.startswith("note: ") for ln in lines[:-1]), (
        r.err
    )
    for needle in needles:
        assert needle in lines[-1], (needle, lines[-1])


def _write(
    path: Path, header: str | None, rows: np.ndarray, sep: str = " ", trailing: str = ""
) -> Path:
    """Rows as the robot's tools wrote them (repr of each float: the parse is exact)."""
    lines = [] if header is None else [header]
    lines += [sep.join(repr(float(v)) for v in row) + trailing for row in rows]
    path.write_text("\n".join(lines) + "\n")
    os.utime(path, ns=(MTIME_NS, MTIME_NS))
    return path


def _quats(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_rviz_style_time_q_magnet_without_mapping(tmp_path: Path) -> None:
    """``time q.x q.y q.z q.w x y z magnet.x …``: the header names 3 groups,
    rows carry 4 sensors."""
    rng = np.random.default_rng(1)
    n = 300
    t = np.cumsum(rng.uniform(0.012, 0.018, n))  # s since the start, as ros::Time differences
    q = _quats(n, rng)
    pos = rng.normal(size=(n, 3))
    field = rng.normal(0, 12, size=(n, 4, 3))
    header = "time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * 3)
    src = _write(
        tmp_path / "data.log", header, np.c_[t, q, pos, field.reshape(n, 12)], trailing=" "
    )
    said: list[str] = []
    log = read_log(import_source(src, tmp_path / "out.mcap", say=said.append).path)

    mag = log.stream("/magnetic")
    np.testing.assert_array_equal(mag["field_mT"], field.astype(np.float32))
    np.testing.assert_array_equal(mag["sensor_id"], [0, 1, 2, 3])
    t_ns = np.round(t * 1e9).astype(np.int64)
    np.testing.assert_array_equal(
        mag.log_time_ns, t_ns - t_ns[-1] + MTIME_NS
    )  # ends at the file's mtime
    np.testing.assert_array_equal(mag.publish_time_ns, mag.log_time_ns)
    # a quaternion with a position is a tracker's pose (metres from the origin: the world's),
    # stored as the trackers' poses with a base at the origin, never as the joint's orientation
    assert "/joint/orientation" not in log.streams
    assert log.metadata["import"]["ground_truth_frame"] == "tracker-world"
    assert any(s.startswith("ground truth frame: tracker-world (a quaternion with") for s in said)
    rel = log.stream("/tracker/relative")
    np.testing.assert_array_equal(rel.log_time_ns, mag.log_time_ns)
    np.testing.assert_allclose(rel["quat"], canonical_quat(q), atol=1e-12)
    np.testing.assert_allclose(log.stream("/tracker/moving")["position_m"], pos, atol=1e-12)
    assert log.stream("/tracker/state")["relative_valid"].all()
    meta = log.metadata["import"]
    assert meta["header_style"] == STYLE_TIME_Q_MAGNET
    mapping = tomllib.loads(meta["mapping_toml"])
    assert [s["x"] for s in mapping["sensors"]] == [
        "magnet.x",
        "magnet.x#1",
        "magnet.x#2",
        "magnet.x#3",
    ]
    assert mapping["ground_truth"]["columns"] == ["q.x", "q.y", "q.z", "q.w"]
    # the position is the moving tracker's: imported, so not listed as left out
    assert json.loads(meta["json"])["details"]["ignored_columns"] == []
    assert any("more columns than the header" in s for s in said)
    assert not any("a position, not needed" in s for s in said)


def test_training_style_q_mxyz_without_time(tmp_path: Path) -> None:
    """``qx qy qz qw mx0 my0 mz0 …``: no time column (spaced at the rig's rate), 3 sensors."""
    rng = np.random.default_rng(2)
    n = 200
    q = _quats(n, rng)
    field = rng.normal(0, 12, size=(n, 3, 3))
    extra = rng.normal(size=(n, 7))  # roll pitch yaw qx_top qy_top qz_top qw_top: not imported
    header = (
        "qx qy qz qw mx0 my0 mz0 mx1 my1 mz1 mx2 my2 mz2 roll pitch yaw qx_top qy_top qz_top qw_top"
    )
    src = _write(tmp_path / "data0.log", header, np.c_[q, field.reshape(n, 9), extra])
    proc = run_cli("import", src, "-o", tmp_path / "out.mcap")
    assert proc.returncode == 0, proc.stderr
    assert "no time column" in proc.stderr and "65 Hz" in proc.stderr
    log = read_log(tmp_path / "out.mcap")
    mag = log.stream("/magnetic")
    np.testing.assert_array_equal(mag["field_mT"], field.astype(np.float32))
    period = np.diff(mag.log_time_ns)
    assert np.abs(period - 1e9 / 65).max() <= 1  # ns rounding only
    assert mag.log_time_ns[-1] == MTIME_NS
    # random quaternions without a position lie mostly outside the joint's limits: a tracker's
    np.testing.assert_allclose(
        log.stream("/tracker/relative")["quat"], canonical_quat(q), atol=1e-12
    )
    assert log.metadata["import"]["ground_truth_frame"] == "tracker-world"
    assert "within the joint's limits" in proc.stderr
    assert log.metadata["import"]["header_style"] == STYLE_Q_MXYZ
    rig = log.meta_json("rig")
    assert rig["magnetic"]["sensor_ids"] == [0, 1, 2]
    assert rig["magnetic"]["rate_hz"] == pytest.approx(65.0)


def test_wrapping_tick_counter_imports_with_monotonic_times(tmp_path: Path) -> None:
    """A uint16 microsecond counter at 1 MHz wraps every 65.5 ms; times come out
    monotonic and exact."""
    rng = np.random.default_rng(3)
    n = 1500
    step_us = rng.integers(14000, 16000, n)  # jittery ~65 Hz sampling
    true_us = np.cumsum(step_us)
    ticks = true_us % 65536
    field = rng.normal(0, 10, size=(n, 4, 3))
    header = "ticks,m0x,m0y,m0z,m1x,m1y,m1z,m2x,m2y,m2z,m3x,m3y,m3z"
    src = tmp_path / "ticks.csv"
    rows = [
        ",".join([str(int(k))] + [repr(float(v)) for v in f])
        for k, f in zip(ticks, field.reshape(n, 12), strict=True)
    ]
    src.write_text(header + "\n" + "\n".join(rows) + "\n")
    mapping = tmp_path / "map.toml"
    mapping.write_text(
        '[time]\ncolumn = "ticks"\nunit = "ticks"\nrate_hz = 1e6\nstart = 1700000000000000000\n'
    )
    said: list[str] = []
    log = read_log(
        import_source(src, tmp_path / "out.mcap", map_path=mapping, say=said.append).path
    )
    mag = log.stream("/magnetic")
    assert np.all(np.diff(mag.log_time_ns) > 0)
    np.testing.assert_array_equal(
        mag.log_time_ns, 1_700_000_000_000_000_000 + (true_us - true_us[0]) * 1000
    )
    np.testing.assert_array_equal(mag["field_mT"], field.astype(np.float32))
    wraps = int(np.sum(np.diff(ticks) < 0))
    assert wraps > 250
    assert any(f"wrapped {wraps} time(s) (modulus 2^16 = 65536" in s for s in said), said
    events = log.stream("/events")["message"].tolist()
    assert sum("wrapped" in e for e in events) == wraps
    assert (
        not log.metadata["import"]["header_style"] == STYLE_MAPPING
    )  # sensors were still detected


def test_restarting_time_column_continues_monotonic(tmp_path: Path) -> None:
    """A recording restarted in the same file (time back to 0): the later
    part continues after it."""
    rng = np.random.default_rng(4)
    a, b = 400, 250
    t = np.r_[np.arange(a) * 0.02, 0.5 + np.arange(b) * 0.02]  # second part restarts at 0.5 s
    field = rng.normal(0, 10, size=(a + b, 4, 3))
    src = _write(
        tmp_path / "restart.txt",
        "time " + " ".join(f"mx{k} my{k} mz{k}" for k in range(4)),
        np.c_[t, field.reshape(-1, 12)],
    )
    log = read_log(import_source(src, tmp_path / "out.mcap").path)
    mag = log.stream("/magnetic")
    rel = (mag.log_time_ns - mag.log_time_ns[0]) / 1e9
    assert np.all(np.diff(mag.log_time_ns) > 0)
    np.testing.assert_allclose(
        rel, np.arange(a + b) * 0.02, atol=1e-9
    )  # one period across the restart
    ev = log.stream("/events")
    restart = [i for i, m in enumerate(ev["message"]) if "restarted after row 400" in m]
    assert len(restart) == 1 and ev.log_time_ns[restart[0]] == mag.log_time_ns[a]


def test_mapping_units_orders_and_targets(tmp_path: Path) -> None:
    """A CSV with its own names: µT, raw LSB with z not negated, Euler degrees (ZYX), targets."""
    rng = np.random.default_rng(5)
    n = 120
    t_ms = np.arange(n) * 15.0
    b_uT = rng.normal(0, 10000, size=(n, 3))
    lsb = rng.integers(-1000, 1000, size=(n, 3)).astype(float)  # within ±160 mT
    lsb[7] = -2048  # the firmware's error reading on every axis
    b_uT[9, 1] = np.nan
    angles_deg = rng.uniform(-60, 60, size=(n, 3))
    target_deg = rng.uniform(-60, 60, size=(n, 3))
    header = "stamp_ms,bx,by,bz,r0,r1,r2,yaw,pitch,roll,c0,c1,c2,notes"
    src = tmp_path / "lab.csv"
    body = np.c_[t_ms, b_uT, lsb, angles_deg, target_deg, np.zeros(n)]
    src.write_text(
        header
        + "\n"
        + "\n".join(",".join("nan" if np.isnan(v) else repr(float(v)) for v in r) for r in body)
        + "\n"
    )
    mapping = tmp_path / "lab.toml"
    mapping.write_text(
        '[time]\ncolumn = "stamp_ms"\nunit = "ms"\nstart = "2024-03-01T12:00:00+00:00"\n'
        '[[sensors]]\nid = 4\nx = "bx"\ny = "by"\nz = "bz"\nunit = "uT"\n[[sensors]]\nid = 7\nx = '
        '"r0"\ny = "r1"\nz = "r2"\nunit = "LSB"\nlsb_mT = 0.13\nnegate_z = true\n[ground_truth]\n'
        'kind = "euler"\ncolumns = ["yaw", "pitch", "roll"]\nconvention = "ZYX"\nunit = "deg"\n'
        '[targets]\ncolumns = ["c0", "c1", "c2"]\nunit = "deg"\n'
    )
    log = read_log(import_source(src, tmp_path / "out.mcap", map_path=mapping).path)
    mag = log.stream("/magnetic")
    np.testing.assert_array_equal(mag["sensor_id"], [4, 7])
    expect = np.stack([b_uT * 1e-3, lsb * 0.13 * np.array([1, 1, -1])], axis=1).astype(np.float32)
    np.testing.assert_array_equal(mag["field_mT"], expect)
    assert mag["status"][7, 1] == SENSOR_ERROR_VALUE and mag["status"][9, 0] == SENSOR_MISSING
    assert int(np.count_nonzero(mag["status"])) == 2
    assert mag.log_time_ns[0] == 1_709_294_400_000_000_000  # 2024-03-01T12:00:00Z
    np.testing.assert_array_equal(np.diff(mag.log_time_ns), 15_000_000)
    jo = log.stream("/joint/orientation")
    np.testing.assert_allclose(jo["quat"], euler_to_quat(np.deg2rad(angles_deg), "ZYX"), atol=1e-12)
    np.testing.assert_allclose(
        jo["q"], quat_to_euler(jo["quat"], "xyz"), atol=1e-12
    )  # rig convention
    np.testing.assert_allclose(log.stream("/target")["q"], np.deg2rad(target_deg), atol=1e-15)
    assert log.metadata["import"]["header_style"] == STYLE_MAPPING
    assert log.meta_json("rig")["magnetic"]["sensor_ids"] == [4, 7]


def test_quaternion_order_wxyz_and_no_header_by_position(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    n = 50
    q = _quats(n, rng)
    field = rng.normal(0, 10, size=(n, 3))
    src = _write(tmp_path / "raw.txt", None, np.c_[q[:, [3, 0, 1, 2]], field])
    mapping = tmp_path / "m.toml"
    mapping.write_text(
        '[time]\nrate_hz = 100.0\n[[sensors]]\nx = "4"\ny = "5"\nz = "6"\n[ground_truth]\nkind = '
        '"quaternion"\ncolumns = ["0", "1", "2", "3"]\norder = "wxyz"\n[truth]\nframe = "joint"\n'
    )
    said: list[str] = []
    log = read_log(import_source(src, tmp_path / "o.mcap", map_path=mapping, say=said.append).path)
    # the mapping's [truth] frame wins over the data (these poses are outside the limits)
    assert any("ground truth frame: joint (as the mapping's [truth] frame says" in s for s in said)
    np.testing.assert_allclose(
        log.stream("/joint/orientation")["quat"], canonical_quat(q), atol=1e-12
    )
    np.testing.assert_array_equal(
        log.stream("/magnetic")["field_mT"][:, 0], field.astype(np.float32)
    )
    np.testing.assert_array_equal(np.diff(log.stream("/magnetic").log_time_ns), 10_000_000)


def test_rostopic_csv_of_several_joints(tmp_path: Path) -> None:
    """``rostopic echo -p`` of the MagneticSensor topic: %time = receive time,
    header stamp = publish."""
    rng = np.random.default_rng(7)
    n = 90
    recv = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000 + 123
    stamp = recv - 4_000_000
    joint = np.arange(n) % 3  # three joints interleaved on one topic
    x, y, z = (rng.normal(0, 10, size=(n, 4)) for _ in range(3))
    cols = ["%time", "field.header.seq", "field.header.stamp", "field.header.frame_id", "field.id"]
    cols += [f"field.sensor_id{k}" for k in range(4)] + [
        f"field.{a}{k}" for a in "xyz" for k in range(4)
    ]
    lines = [",".join(cols)]
    for i in range(n):
        vals = [str(recv[i]), str(i), str(stamp[i]), "", str(joint[i]), "0", "1", "2", "3"]
        vals += [repr(float(v)) for v in np.r_[x[i], y[i], z[i]]]
        lines.append(",".join(vals))
    src = tmp_path / "mag.csv"
    src.write_text("\n".join(lines) + "\n")
    log = read_log(import_source(src, tmp_path / "o.mcap", joint_id=2).path)
    mag = log.stream("/magnetic")
    keep = joint == 2
    np.testing.assert_array_equal(mag.log_time_ns, recv[keep])
    np.testing.assert_array_equal(mag.publish_time_ns, stamp[keep])
    np.testing.assert_array_equal(
        mag["field_mT"], np.stack([x, y, z], axis=-1)[keep].astype(np.float32)
    )
    assert log.metadata["import"]["header_style"] == STYLE_ROSTOPIC
    rig = log.meta_json("rig")
    assert rig["joint"]["id"] == 2 and rig["joint"]["name"] == "head"  # the robot's ids: 2 = head


def test_header_styles_are_detected_from_names() -> None:
    """Column grouping on headers alone (no data needed)."""
    cases = {
        "time q.x q.y q.z q.w x y z magnet.x magnet.y magnet.z magnet.x magnet.y magnet.z": (
            2,
            "quaternion",
            "time",
        ),
        "qx qy qz qw mx0 my0 mz0 mx1 my1 mz1 mx2 my2 mz2 qx_top qy_top qz_top qw_top": (
            3,
            "quaternion",
            None,
        ),
        "t_ms mag_s0_x mag_s0_y mag_s0_z mag_s1_x mag_s1_y mag_s1_z q0 q1 q2 "
        "target_q0 target_q1 target_q2": (
            2,
            "euler",
            "t_ms",
        ),
        "timestamp x0 y0 z0 x1 y1 z1 x2 y2 z2 roll pitch yaw": (3, "euler", "timestamp"),
    }
    import pandas as pd

    from joint_calib.collect.importers.text import Table

    for header, (sensors, gt, time) in cases.items():
        names = header.split()
        table = Table(names, names, pd.DataFrame(np.zeros((1, len(names)))), True, header)
        lay = detect_layout(table)
        assert len(lay.sensors) == sensors, header
        assert lay.ground_truth is not None and lay.ground_truth.kind == gt, header
        assert lay.time == time, header
    names = "t_ms mag_s0_x mag_s0_y mag_s0_z q0 q1 q2 target_q0 target_q1 target_q2".split()
    lay = detect_layout(Table(names, names, pd.DataFrame(np.zeros((1, len(names)))), True, None))
    assert (
        lay.time_unit == "ms"
        and lay.targets is not None
        and lay.targets.columns == ["target_q0", "target_q1", "target_q2"]
    )


def test_text_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(8)
    src = _write(
        tmp_path / "d.log",
        "qx qy qz qw mx0 my0 mz0",
        np.c_[_quats(10, rng), rng.normal(size=(10, 3))],
    )
    out = tmp_path / "o.mcap"
    mapping = tmp_path / "m.toml"

    mapping.write_text('[[sensors]]\nx = "mx9"\ny = "my0"\nz = "mz0"\n')
    r = cli(capsys, "import", src, "-o", out, "--map", mapping)
    _one_error(r, "m.toml", "sensors[0].x", "'mx9'", "not in d.log", "qx qy qz qw mx0")

    mapping.write_text('[time]\ncolum = "t"\n')
    r = cli(capsys, "import", src, "-o", out, "--map", mapping)
    _one_error(r, "m.toml", "time.colum", "unknown key", "column, unit, rate_hz, wrap, start")

    mapping.write_text('[[sensors]]\nx = "mx0"\ny = "my0"\nz = "mz0"\nunit = "mt"\n')
    r = cli(capsys, "import", src, "-o", out, "--map", mapping)
    _one_error(r, "sensors[0].unit", "'mt'")

    mapping.write_text('[ground_truth]\nkind = "quaternion"\ncolumns = ["qx", "qy", "qz"]\n')
    r = cli(capsys, "import", src, "-o", out, "--map", mapping)
    _one_error(r, "ground_truth", "needs 4 columns")

    nosensor = _write(tmp_path / "n.log", "time a b c", rng.normal(size=(5, 4)))
    r = cli(capsys, "import", nosensor, "-o", out)
    _one_error(r, "n.log", "cannot tell which columns are sensor axes", "[[sensors]]")

    words = tmp_path / "w.log"
    words.write_text(
        "time mx0 my0 mz0\n1 a b c\n2 d e f\n"
    )  # sensor columns without a single number
    r = cli(capsys, "import", words, "-o", out)
    _one_error(r, "w.log", "(mx0, my0, mz0)", "holds a number")

    fast = _write(
        tmp_path / "us.log", "time mx0 my0 mz0", np.c_[np.arange(10), rng.normal(size=(10, 3))]
    )
    mapping.write_text(
        '[time]\ncolumn = "time"\nunit = "us"\n'
    )  # 1 µs apart: a wrong unit, not a 1 MHz sensor
    r = cli(capsys, "import", fast, "-o", out, "--map", mapping)
    _one_error(r, "us.log", "magnetic readings arrive at 1e+06 Hz", "[time] unit")

    noheader = _write(tmp_path / "h.log", None, rng.normal(size=(5, 4)))
    r = cli(capsys, "import", noheader, "-o", out)
    _one_error(r, "h.log", "no header line", "--map")

    r = cli(capsys, "import", src, "-o", out, "--map", tmp_path / "nope.toml")
    _one_error(r, "nope.toml", "no such mapping file")
    assert not out.exists()

    # where the log goes: a name that is not .mcap, a folder, a file standing where a folder
    # should be (a folder that is not there is made, as by every other command: below)
    (tmp_path / "logs.mcap").mkdir()
    for bad, message in (
        (tmp_path / "o.txt", "expected a .mcap file name"),
        (tmp_path / "logs.mcap", "is a folder"),
        (src / "o.mcap", "is a file, not a folder"),
    ):
        r = cli(capsys, "import", src, "-o", bad)
        _one_error(r, str(bad), message)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "d.log",
        "h.log",
        "logs.mcap",
        "m.toml",
        "n.log",
        "us.log",
        "w.log",
    ]
    made = tmp_path / "new" / "deeper" / "o.mcap"
    r = cli(capsys, "import", src, "-o", made)
    assert r.code == 0, r.err
    assert read_log(made).recovery.complete


# ---- the unwrapping itself -----------------------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(
    bits=st.integers(8, 32),
    steps=st.lists(st.integers(1, 40), min_size=2, max_size=400),
    start=st.integers(0, 2**32),
)
def test_unwrap_with_a_known_modulus_recovers_any_wrapped_counter(
    bits: int, steps: list[int], start: int
) -> None:
    modulus = 1 << bits
    true = (start % modulus) + np.cumsum(np.r_[0, steps]).astype(np.int64)
    raw = true % modulus
    out = unwrap_counter(raw, modulus)
    np.testing.assert_array_equal(out.values, true)
    assert len(out.wraps) == int(np.sum(np.diff(raw) < 0)) and len(out.restarts) == 0


@settings(max_examples=80, deadline=None)
@given(
    modulus=st.sampled_from([2**8, 1000, 2**10, 10**4, 2**16, 10**5, 10**6, 2**20, 10**9, 2**30]),
    step=st.integers(5, 40),
    jitter=st.lists(st.floats(-0.05, 0.05), min_size=40, max_size=400),
    start=st.integers(0, 2**32),
)
def test_unwrap_finds_binary_and_decimal_moduli_from_regular_steps(
    modulus: int, step: int, jitter: list[float], start: int
) -> None:
    """Auto: the modulus, binary or decimal, whose steps across the wraps look like the rest."""
    steps = np.maximum(np.round(step * (1 + np.asarray(jitter))), 1).astype(np.int64)
    # span at least 1.5 moduli: the counter wraps and shows its upper half
    steps = steps * max(1, -(-3 * modulus // (2 * int(steps.sum()))))
    true = (start % modulus) + np.cumsum(np.r_[0, steps])
    raw = true % modulus
    assume(np.sum(np.diff(raw) < 0) >= 1 and raw.max() >= modulus // 2)  # always, by the span
    out = unwrap_counter(raw, "auto")
    np.testing.assert_array_equal(out.values, true)
    assert out.modulus == modulus and len(out.restarts) == 0
    assert "would make them" in out.why  # the reason names the candidates it ruled out


@settings(max_examples=60, deadline=None)
@given(
    segments=st.lists(st.tuples(st.floats(0.0, 50.0), st.integers(2, 60)), min_size=1, max_size=6),
    step=st.floats(0.001, 0.1),
)
def test_restarts_give_monotonic_times_one_step_apart(
    segments: list[tuple[float, int]], step: float
) -> None:
    """Segments that each restart lower: the result increases by exactly one
    step across restarts."""
    parts, lo = [], None
    for begin, count in segments:
        if lo is not None:
            begin = min(begin, lo - step * 3)  # really a backward jump
        seg = begin + np.arange(count) * step
        parts.append(seg)
        lo = seg[0]
    raw = np.concatenate(parts)
    out = unwrap_counter(raw, "none")
    d = np.diff(out.values)
    assert np.all(d > 0)
    np.testing.assert_allclose(d, step, rtol=1e-6, atol=1e-9)
    assert len(out.restarts) == len(segments) - 1


def test_read_table_of_ragged_rows(tmp_path: Path) -> None:
    p = tmp_path / "r.txt"
    p.write_text("time mx0 my0 mz0\n0.0 1 2 3\n0.1 4 5 6 7 8 9\n0.2 1 2\n")
    table = read_table(p)
    assert table.values.shape == (3, 7)
    assert np.isnan(table.values.iloc[2, 3])
