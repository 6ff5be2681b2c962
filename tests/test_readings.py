"""The readings path (a log's magnetic readings as arrays) and the dataset's arrays ⇄ frames map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib import sensors
from joint_calib.calibrate.align import align_log
from joint_calib.calibrate.dataset import (
    DatasetArrays,
    arrays_from_frames,
    column_schema,
    frames_from_arrays,
    load_dataset,
    write_dataset,
)
from joint_calib.calibrate.health import FLAG_SPIKE
from joint_calib.calibrate.readings import (
    LiveReadingCheck,
    read_readings,
    readings_from_log,
)
from joint_calib.calibrate.settings import SensorFacts
from joint_calib.collect.log_format import TOPIC_MAGNETIC, TOPIC_TARGET, read_log
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_quat
from tests.helpers import RECORDINGS


def test_readings_are_one_row_per_reading_with_held_targets_and_episodes() -> None:
    path = RECORDINGS / "faulty.mcap"
    r = read_readings(path)
    log = read_log(path, topics=[TOPIC_MAGNETIC, TOPIC_TARGET])
    mag, tg = log.stream(TOPIC_MAGNETIC), log.stream(TOPIC_TARGET)
    assert len(r) == len(np.unique(mag.publish_time_ns)) and np.all(np.diff(r.t_ns) > 0)
    # each row is the reading of that sample time, field and receive time together
    k = np.searchsorted(mag.publish_time_ns, r.t_ns)
    np.testing.assert_array_equal(mag["field_mT"][k], r.field_mT)
    np.testing.assert_array_equal(mag.log_time_ns[k], r.receive_ns)
    # held target: the newest one published at or before the reading arrived (brute force)
    for i in np.linspace(0, len(r) - 1, 50).astype(int):
        sent = np.flatnonzero(tg.publish_time_ns <= r.receive_ns[i])
        if len(sent):
            np.testing.assert_array_equal(r.target[i], tg["q"][sent[-1]])
        else:
            assert np.isnan(r.target[i]).all()
    # episodes break at gaps longer than the episode gap, frames count rows within them
    gaps = np.diff(r.t_ns) > 0.5e9
    np.testing.assert_array_equal(np.diff(r.episode) == 1, gaps)
    assert np.all(r.frame[np.r_[True, gaps]] == 0)
    assert r.ok.shape == (len(r), 4) and (~r.ok).sum() > 50


def test_readings_are_the_dataset_rows(sim_log: Path) -> None:
    """align's rows are exactly the readings: same fields, flags, targets and episodes."""
    a = align_log(sim_log)
    r = read_readings(sim_log)
    rows = arrays_from_frames(a.frames)
    np.testing.assert_array_equal(rows.field_mT, r.field_mT)
    np.testing.assert_array_equal(rows.ok, r.ok)
    np.testing.assert_array_equal(rows.target, r.target)
    np.testing.assert_array_equal(rows.episode, r.episode)
    offset = int(round(a.entry.clock.offset_ns))
    np.testing.assert_array_equal(rows.time_ns + offset, r.t_ns)


@pytest.mark.parametrize("name", ["faulty.mcap", "clean.mcap"])
def test_live_check_gives_the_offline_flags_where_they_are_causal(name: str) -> None:
    r = read_readings(RECORDINGS / name)
    live = LiveReadingCheck.from_figures(r.figures, SensorFacts.of_log(read_log(RECORDINGS / name)))
    got = np.zeros_like(r.flags.flags)
    ok = np.zeros_like(r.ok)
    for i in range(len(r)):  # the live loop: one reading at a time
        ok[i] = live.update(r.field_mT[i], r.status[i], r.frame_counter[i])
        got[i] = live.flags
    causal = r.flags.flags & ~np.uint8(FLAG_SPIKE)
    np.testing.assert_array_equal(got, causal)
    np.testing.assert_array_equal(ok, causal == 0)
    if name == "faulty.mcap":
        assert (causal != 0).sum() > 50  # the log really has causal faults to find


def test_live_check_flags_a_frozen_sensor_without_counters() -> None:
    facts = SensorFacts()
    live = LiveReadingCheck(2, facts=facts, frozen_run=np.array([4, 4]))
    rng = np.random.default_rng(0)
    flags = []
    for i in range(12):
        b = np.round(rng.normal(0, 5, (2, 3)) / 0.13) * 0.13
        if i >= 3:
            b[1] = 1.3  # sensor 1 stuck from reading 3 on
        live.update(b)
        flags.append(live.flags.copy())
    frozen = np.array([f[1] for f in flags]) != 0
    # the run starts at reading 3; the 4th identical reading (index 6) is the first flagged
    np.testing.assert_array_equal(frozen, np.arange(12) >= 6)
    assert not any(f[0] for f in flags)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    counters=st.booleans(),
    mode=st.sampled_from(["12bit", "8bit"]),
)
def test_live_check_quick_path_flags_as_the_full_test(seed: int, counters: bool, mode: str) -> None:
    """Readings near and beyond the error value and the range, NaN, status bits, repeats and
    repeated counters: the quick path for quiet readings flags exactly as the full test."""
    facts = SensorFacts(mode=mode, lsb_mT=0.13 if mode == "12bit" else 2.08)
    quick = LiveReadingCheck(3, facts=facts, frozen_run=np.array([3, 4, 5]))
    full = LiveReadingCheck(3, facts=facts, frozen_run=np.array([3, 4, 5]))
    full.quiet_below_mT = 0.0  # every reading through the full test
    assert 0 < quick.quiet_below_mT < facts.range_mT
    rng = np.random.default_rng(seed)
    err = sensors.error_value_mT(facts.lsb_mT, mode)  # type: ignore[arg-type]
    edges = [quick.quiet_below_mT, facts.range_mT, abs(err)]
    prev = rng.normal(0, 20, (3, 3))
    counter = np.arange(3, dtype=np.uint32)
    used = 0
    for _ in range(80):
        kind = rng.integers(8)
        b = np.round(rng.normal(0, 30, (3, 3)) / facts.lsb_mT) * facts.lsb_mT
        if kind == 1:
            b = prev.copy()  # a repeat (frozen, if it lasts)
        elif kind == 2:  # at an edge, within a step either side
            b[rng.integers(3), rng.integers(3)] = rng.choice(edges) * rng.choice([-1, 1]) + (
                rng.uniform(-1, 1) * facts.lsb_mT
            )
        elif kind == 3:
            b[rng.integers(3)] = (err, err, -err)  # the error value (z negated by the driver)
        elif kind == 4:
            b[rng.integers(3), rng.integers(3)] = np.nan
        status = None
        if kind == 5:
            status = rng.choice([0, 1, 2, 4, 8, 64], 3).astype(np.uint32)
        if counters and kind != 6:
            counter = counter + (rng.random(3) > 0.1)
        fc = counter.copy() if counters else None
        used += bool(np.all(np.abs(b) < quick.quiet_below_mT) and status is None)
        np.testing.assert_array_equal(quick.update(b, status, fc), full.update(b, status, fc))
        np.testing.assert_array_equal(quick.flags, full.flags)
        prev = b
    assert used > 0  # the quick path was taken


def test_readings_need_a_magnetic_channel(tmp_path: Path) -> None:
    from joint_calib.collect.log_format import LogWriter
    from joint_calib.errors import LogError

    out = tmp_path / "empty.mcap"
    with LogWriter(out) as w:
        w.add_metadata("note", {"a": "b"})
    with pytest.raises(LogError, match="no /magnetic channel"):
        readings_from_log(read_log(out))


# ---- arrays <-> frames ----------------------------------------------------------------------


def _arrays(n: int, s: int, seed: int) -> DatasetArrays:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (n, 3))
    episode = np.sort(rng.integers(0, 3, n))
    return DatasetArrays(
        episode=episode,
        time_ns=1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 15_000_000,
        split=rng.choice(["train", "val", "test", "guard"], n).astype(object),
        field_mT=rng.normal(0, 10, (n, s, 3)).astype(np.float32),
        ok=rng.random((n, s)) > 0.1,
        target=np.where(rng.random((n, 1)) > 0.2, q + 0.01, np.nan),
        q=q,
        quat=euler_to_quat(q),
        gt_valid=rng.random(n) > 0.1,
        extra={"log_index": np.zeros(n, np.int16)},
    )


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 80), s=st.integers(1, 5), seed=st.integers(0, 10_000))
def test_arrays_and_frames_round_trip(n: int, s: int, seed: int) -> None:
    a = _arrays(n, s, seed)
    frames = frames_from_arrays(a)
    names = [c for c, _, _ in column_schema(s)]
    assert list(frames.columns) == [*names, "log_index"]
    b = arrays_from_frames(frames)
    for key in ("episode", "time_ns", "field_mT", "ok", "target", "q", "quat", "gt_valid"):
        np.testing.assert_array_equal(getattr(b, key), getattr(a, key), err_msg=key)
    np.testing.assert_array_equal(b.split.astype(str), a.split.astype(str))
    np.testing.assert_array_equal(b.extra["log_index"], a.extra["log_index"])
    # frame numbers and timestamps derived per episode
    first = np.r_[True, a.episode[1:] != a.episode[:-1]]
    assert np.all(b.frame[first] == 0) and np.all(b.timestamp[first] == 0)
    np.testing.assert_array_equal(np.diff(b.frame)[~first[1:]], 1)


def test_sensor_figures_fall_back_to_the_rig(tmp_path: Path) -> None:
    rig = load_rig().to_dict()
    rig["magnetic"]["lsb_mT"] = 1.56
    ds = write_dataset(tmp_path / "ds", _arrays(100, 4, 1), {"rig": rig})
    fig = load_dataset(ds.path).sensor_figures()
    assert fig.step_mT.shape == (4, 3)
    np.testing.assert_allclose(fig.step_mT, 1.56)
    np.testing.assert_allclose(fig.noise_mT, 1.56 / np.sqrt(12))
    np.testing.assert_allclose(fig.rate_hz, rig["magnetic"]["rate_hz"])
    assert "nothing learned" in fig.source


def test_a_dataset_is_written_whole_and_files_are_checked(tmp_path: Path) -> None:
    ds = write_dataset(tmp_path / "ds", [_arrays(50, 2, 1), _arrays(30, 2, 2)], {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temp folder, no lock left
    assert set(ds.info.files) == {
        "data/part-00000.parquet",
        "data/part-00001.parquet",
        "meta/stats.json",
    }
    from joint_calib.errors import DatasetError

    # a part file from elsewhere (another write, a copy) is refused in one line
    pd.read_parquet(ds.path / "data" / "part-00001.parquet").to_parquet(
        ds.path / "data" / "part-00002.parquet"
    )
    with pytest.raises(DatasetError, match="part-00002.parquet is not listed in meta/info.json"):
        load_dataset(ds.path)
    (ds.path / "data" / "part-00002.parquet").unlink()
    (ds.path / "data" / "part-00001.parquet").unlink()
    with pytest.raises(DatasetError, match="incomplete dataset: data/part-00001.parquet"):
        load_dataset(ds.path)
