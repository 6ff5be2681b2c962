"""Valid but useless recordings, and lab files that differ from the robot's usual log: a still
joint whose readings never change with two dead sensors, a dead axis, a line cut short, readings
so few that the inferred rate is below any rig's. Each imports (never a rig-validation error),
``info`` and ``align`` say in one line what makes it unusable, and the flags say which sensor or
axis is missing.

The logs are written with the project's text-log writer (as the robot's rviz plugin wrote them),
and edited the way lab files get edited where the writer has no option for it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from joint_calib.collect.log_format import MagneticBatch, read_log
from joint_calib.collect.text_log import TextLogTruth, relative_poses, write_text_log
from tests.helpers import cli

T0 = 1_700_000_000_000_000_000
LIVE_FIELD = [12.48, -4.68, 31.2]  # whole 1.56 mT steps (the TLV493D-A1B6's 8-bit read)


def still_joint_log(path: Path, seconds: float = 13.0, seed: int = 0) -> TextLogTruth:
    """A joint that never moves: one live sensor whose 8-bit readings never change and two that
    read 0 on every axis (as in one of the robot's files), readings about 33 per second, a
    tracker polled at 90 Hz whose pose only shows its noise (~0.001°)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * 33)
    h = T0 + np.cumsum(rng.integers(8_000_000, 50_000_000, n)).astype(np.int64)
    field = np.zeros((n, 3, 3), np.float32)
    field[:, 0] = LIVE_FIELD
    mag = MagneticBatch(h, h, field, np.zeros((n, 3), np.uint32))
    m = int(seconds * 90)
    poll = T0 + np.arange(m, dtype=np.int64) * 11_111_111
    q = np.tile([0.1, 0.2, 0.3, 0.927], (m, 1)) + rng.normal(0, 2e-5, (m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = np.tile([0.3, 0.1, 1.2], (m, 1))
    return write_text_log(mag, poll, q, pos, np.ones(m, bool), path, style="rviz", seed=seed)


def _flagged_share(ds: Path) -> dict[str, float]:
    import pandas as pd

    frames = pd.read_parquet(ds / "data")
    return {c: float(1 - frames[c].mean()) for c in frames.columns if c.endswith("_ok")}


def test_still_joint_with_two_dead_sensors_imports_and_says_why_it_is_unusable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth = still_joint_log(tmp_path / "still.log")
    log, ds = tmp_path / "still.mcap", tmp_path / "ds"
    r = cli(capsys, "import", truth.path, "-o", log)
    assert r.code == 0, r.err
    assert "rig" not in r.err.split("error:")[-1] or "error:" not in r.err
    mag = read_log(log).stream("/magnetic")
    # the rows alternate: every magnetic row is a reading, none of the tracker rows is
    assert len(mag) == int(truth.magnetic_row.sum())
    assert "sensor(s) [1, 2] read 0 on every axis" in r.err
    assert "check the sensors' unit" not in r.err  # the live sensor's 33.9 mT is plausible

    r = cli(capsys, "info", log, "--json")
    assert r.code == 0, r.err
    u = json.loads(r.out)["usability"]
    assert not u["usable"] and u["joint_motion_deg"] < 0.1
    assert "the joint moved" in u["line"] and "2 of 3 sensors read 0 on every axis" in u["line"]
    assert "sensors 1, 2" in u["line"]
    r = cli(capsys, "info", log)
    assert sum("cannot train a model" in ln for ln in r.out.splitlines()) == 1

    r = cli(capsys, "align", log, "-o", ds)
    assert r.code == 0, r.err
    warn = [ln for ln in r.err.splitlines() if "cannot train a model" in ln]
    assert len(warn) == 1 and warn[0].startswith("warning: ") and "the joint moved" in warn[0]
    share = _flagged_share(ds)
    assert share["mag_s1_ok"] >= 0.99 and share["mag_s2_ok"] >= 0.99
    assert share["mag_s0_ok"] <= 0.10
    print(f"\nstill joint: flagged share per sensor {share}; {warn[0]}")


def test_still_joint_whose_every_row_is_a_reading_and_last_line_is_cut(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every row a reading with its own (noisy) pose, readings that never change, the last line
    cut off: the rows are not taken for tracker updates (which left 2 readings and a 0.08 Hz rig
    that failed its own validation), and the cut line is dropped and counted."""
    rng = np.random.default_rng(1)
    n = 400
    t = np.cumsum(rng.integers(25_000_000, 40_000_000, n)) % 10**9
    lines = ["time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * 3)]
    for i in range(n):
        q = np.array([0.1, 0.2, 0.3, 0.927]) + rng.normal(0, 2e-5, 4)
        q /= np.linalg.norm(q)
        lines.append(
            f"{t[i]} "
            + " ".join(f"{v:.6g}" for v in q)
            + " 0.3 0.1 1.2 "
            + " ".join(f"{v:g}" for v in LIVE_FIELD)
            + " 0 0 0 0 0 0 "
        )
    src = tmp_path / "still.log"
    src.write_text("\n".join(lines) + "\n" + lines[-1][:30])
    out = tmp_path / "still.mcap"
    r = cli(capsys, "import", src, "-o", out)
    assert r.code == 0, r.err
    assert "1 of 401 data rows hold fewer columns" in r.err and "truncated, dropped" in r.err
    assert "every row is read as a reading" in r.err
    mag = read_log(out).stream("/magnetic")
    assert len(mag) == n and np.isfinite(mag["field_mT"]).all()
    assert "sensor(s) [1, 2] read 0 on every axis" in r.err  # both, the cut line no matter

    # forced to read them as tracker rows: one reading is left; imported, never a rig error
    mapping = tmp_path / "map.toml"
    mapping.write_text("[text]\ntracker_rows = true\n")
    r = cli(capsys, "import", src, "-o", tmp_path / "forced.mcap", "--map", mapping)
    assert r.code == 0 and "error" not in r.err, r.err


def test_an_inferred_rate_no_rig_takes_keeps_the_default_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Six readings 4 s apart: 0.25 Hz, below the 1 Hz a rig's magnetic.rate_hz allows. The
    import used to stop with the rig's own validation error; the rig now keeps its rate."""
    src = tmp_path / "slow.csv"
    src.write_text("t_ms,m0x,m0y,m0z\n" + "".join(f"{4000 * i},{i}.5,2,3\n" for i in range(6)))
    r = cli(capsys, "import", src, "-o", tmp_path / "slow.mcap")
    assert r.code == 0, r.err
    assert "gives 0.25 Hz, outside the 1-" in r.err and "magnetic.rate_hz" in r.err
    from joint_calib.rig import load_rig

    assert read_log(tmp_path / "slow.mcap").rig.magnetic.rate_hz == load_rig(None).magnetic.rate_hz


def _moving_legacy(tmp_path: Path, seconds: float = 40.0) -> Path:
    from joint_calib.collect.sim import simulate
    from joint_calib.rig import load_rig, rig_from_dict

    d = load_rig("sim-roboy-legacy").to_dict()
    d["sim"]["magnetic"]["faults"]["dead_sensors"] = []
    run = simulate(rig_from_dict(d), 5, seconds)
    q, p, v = relative_poses(run.trackers)
    path = tmp_path / "moving.log"
    write_text_log(run.magnetic, run.trackers.log_time_ns, q, p, v, path, style="rviz", seed=1)
    return path


def _zero_column(src: Path, dst: Path, column: int) -> None:
    lines = src.read_text().splitlines()
    out = [lines[0]]
    for ln in lines[1:]:
        tok = ln.split()
        tok[column] = "0"
        out.append(" ".join(tok) + " ")
    dst.write_text("\n".join(out) + "\n")


def test_a_dead_axis_is_flagged_on_that_axis_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    moving = _moving_legacy(tmp_path)
    dead = tmp_path / "dead-axis.log"
    _zero_column(moving, dead, 8 + 3 + 1)  # sensor 1's y (time, q 4, position 3, then x/y/z)
    infos = {}
    for name, src in (("untouched", moving), ("dead axis", dead)):
        log, ds = tmp_path / f"{src.stem}.mcap", tmp_path / f"{src.stem}-ds"
        r = cli(capsys, "import", src, "-o", log)
        assert r.code == 0, r.err
        if name == "dead axis":
            assert "sensor 1's y axis (0 mT)" in r.err and "dead axis" in r.err
        r = cli(capsys, "align", log, "-o", ds)
        assert r.code == 0, r.err
        assert "cannot train" not in r.err  # two good sensors and a moving joint remain
        infos[name] = json.loads((ds / "meta" / "info.json").read_text())
    cl = infos["dead axis"]["source_logs"][0]["cleaning"]
    assert cl["figures"]["missing_axes"][1] == [False, True, False]
    assert not any(
        any(a)
        for a in infos["untouched"]["source_logs"][0]["cleaning"]["figures"].get(
            "missing_axes", [[False] * 3] * 3
        )
    )
    s1 = cl["flags"]["s1"]
    rows = infos["dead axis"]["row_counts"]["total"]
    axes = s1["axes"]
    assert axes["y"]["missing"] / rows >= 0.99
    assert axes["x"]["missing"] == axes["z"]["missing"] == 0
    # the other axes keep the sensor's own flags, no more than the untouched file gives it
    before = infos["untouched"]["source_logs"][0]["cleaning"]["flags"]["s1"]["any"]
    for a in "xz":
        assert axes[a]["any"] <= before + 0.01 * rows, (a, axes[a], before)
    print(
        f"\ndead axis: y missing on {100 * axes['y']['missing'] / rows:.2f} % of {rows} rows, "
        f"x {100 * axes['x']['missing'] / rows:.2f} % / z {100 * axes['z']['missing'] / rows:.2f}"
        f" % (any flag x {100 * axes['x']['any'] / rows:.2f} %, z "
        f"{100 * axes['z']['any'] / rows:.2f} %, untouched sensor {100 * before / rows:.2f} %)"
    )


def test_the_unit_hint_judges_the_live_sensors_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Dead sensors' zeros do not make the field look implausible; live sensors in tesla do."""
    still_joint_log(tmp_path / "mT.log")
    text = (tmp_path / "mT.log").read_text()
    tesla = text.replace(" ".join(f"{v:g}" for v in LIVE_FIELD), "0.01248 -0.00468 0.0312")
    (tmp_path / "T.log").write_text(tesla)
    r = cli(capsys, "import", tmp_path / "mT.log", "-o", tmp_path / "mT.mcap")
    assert r.code == 0 and "check the sensors' unit" not in r.err
    r = cli(capsys, "import", tmp_path / "T.log", "-o", tmp_path / "T.mcap")
    assert r.code == 0 and "median field magnitude of the live sensors is 0.0" in r.err
