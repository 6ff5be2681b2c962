"""The dataset format: round trip, validation and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.calibrate.dataset import (
    FORMAT_VERSION,
    column_schema,
    load_dataset,
    mag_columns,
    write_dataset,
)
from joint_calib.errors import DatasetError
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_quat


def make_frames(n: int = 200, sensors: int = 4, seed: int = 0, episode: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (n, 3))
    quat = euler_to_quat(q)
    df = pd.DataFrame(
        {
            "episode_index": np.full(n, episode),
            "frame_index": np.arange(n),
            "time_ns": 1_700_000_000_000_000_000 + np.arange(n) * 15_384_615,
            "timestamp": np.arange(n) / 65.0,
            "split": np.array(
                ["train"] * (n // 2) + ["guard"] * (n // 10) + ["val"] * (n - n // 2 - n // 10)
            ),
        }
    )
    for k in range(sensors):
        for a in "xyz":
            df[f"mag_s{k}_{a}"] = rng.normal(0, 10, n)
        df[f"mag_s{k}_ok"] = rng.random(n) > 0.05
    for i in range(3):
        df[f"target_q{i}"] = q[:, i] + 0.01
        df[f"q{i}"] = q[:, i]
    for i, c in enumerate("xyzw"):
        df[f"quat_{c}"] = quat[:, i]
    df["gt_valid"] = rng.random(n) > 0.1
    return df


def test_round_trip_preserves_rows_dtypes_and_info(tmp_path):
    frames = [make_frames(300, seed=1, episode=0), make_frames(150, seed=2, episode=1)]
    frames[0].loc[5, "mag_s2_y"] = np.nan  # a missing reading (flagged not ok) survives as NaN
    frames[0].loc[5, "mag_s2_ok"] = False
    rig = load_rig()
    ds = write_dataset(
        tmp_path / "ds",
        frames,
        {"rig": rig.to_dict(), "joint": {"name": "shoulder_left", "euler": "xyz"}},
    )
    back = load_dataset(tmp_path / "ds")
    expected = pd.concat(frames, ignore_index=True)
    assert len(back.frames) == 450 == ds.info.row_counts.total
    for name, dtype, _ in column_schema(4):
        col = back.frames[name]
        if dtype == "string":
            assert list(col) == list(expected[name])
        else:
            assert col.dtype == np.dtype(dtype), name
            np.testing.assert_allclose(
                col.to_numpy(float),
                expected[name].to_numpy(float).astype(dtype).astype(float),
                equal_nan=True,
            )
    assert np.isnan(back.frames.loc[5, "mag_s2_y"])
    assert back.sensor_count == 4
    assert back.euler == "xyz"
    assert back.rig.joint.name == rig.joint.name
    assert back.info.format_version == FORMAT_VERSION
    assert back.info.row_counts.train == len(back.split("train"))
    assert [f.name for f in back.info.features][:5] == [
        "episode_index",
        "frame_index",
        "time_ns",
        "timestamp",
        "split",
    ]
    assert back.fingerprint == ds.fingerprint and len(back.fingerprint) == 16
    assert mag_columns(2) == [
        "mag_s0_x",
        "mag_s0_y",
        "mag_s0_z",
        "mag_s1_x",
        "mag_s1_y",
        "mag_s1_z",
    ]
    # plain pandas reads it too
    plain = pd.read_parquet(tmp_path / "ds" / "data")
    assert len(plain) == 450


def test_stats_use_train_split_ok_samples_only(tmp_path):
    df = make_frames(400, seed=3)
    # values outside train, and flagged values inside train, must not move the stats
    df.loc[df["split"] != "train", "mag_s0_x"] = 1e4  # far off, yet a reading a rig may state
    df.loc[0, "mag_s0_x"], df.loc[0, "mag_s0_ok"] = -266.24, False
    ds = write_dataset(tmp_path / "ds", df, {})
    train = df[(df["split"] == "train") & df["mag_s0_ok"]]
    s = ds.stats["mag_s0_x"]
    assert s["count"] == len(train)
    assert s["max"] < 1e5 and s["min"] > -266
    assert s["mean"] == pytest.approx(train["mag_s0_x"].astype(np.float32).mean(), rel=1e-5)
    on_disk = json.loads((tmp_path / "ds" / "meta" / "stats.json").read_text())
    assert on_disk["q0"]["count"] == int(((df["split"] == "train") & df["gt_valid"]).sum())


def test_fingerprint_changes_with_content(tmp_path):
    a = write_dataset(tmp_path / "a", make_frames(100, seed=4), {})
    b = write_dataset(tmp_path / "b", make_frames(100, seed=5), {})
    assert a.fingerprint != b.fingerprint


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda p: None, "no such dataset directory"),
        (lambda p: (p / "meta").mkdir(parents=True), "missing meta/info.json"),
        (
            lambda p: (
                (p / "meta").mkdir(parents=True),
                (p / "meta" / "info.json").write_text('{"format_version": "99"}'),
            ),
            "written by dataset format version 99; this joint-calib reads versions 1, 2",
        ),
        (
            lambda p: (
                (p / "meta").mkdir(parents=True),
                (p / "meta" / "info.json").write_text("{oops"),
            ),
            "not valid JSON",
        ),
    ],
)
def test_load_errors_are_one_line(tmp_path, damage, needle):
    path = tmp_path / "ds"
    damage(path)
    with pytest.raises(DatasetError) as err:
        load_dataset(path)
    assert needle in str(err.value) and "\n" not in str(err.value) and str(path) in str(err.value)


def test_missing_column_is_named(tmp_path):
    df = make_frames(50).drop(columns=["q1", "mag_s3_ok"])
    with pytest.raises(DatasetError, match=r"missing column\(s\) mag_s3_ok, q1"):
        write_dataset(tmp_path / "ds", df, {})
    # and on read: a dataset whose part file lost a column
    write_dataset(tmp_path / "ok", make_frames(50), {})
    part = next((tmp_path / "ok" / "data").glob("*.parquet"))
    pd.read_parquet(part).drop(columns=["gt_valid"]).to_parquet(part)
    # the manifest in info.json no longer matches: refused before any column is read
    with pytest.raises(DatasetError, match="part-00000.parquet has .* bytes but meta/info.json"):
        load_dataset(tmp_path / "ok")
    # a version-1 dataset (no manifest) with that file: the column is named
    info_path = tmp_path / "ok" / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["format_version"] = "1"
    del info["files"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="missing column.*gt_valid"):
        load_dataset(tmp_path / "ok")


def test_bad_split_value_rejected(tmp_path):
    df = make_frames(50)
    df.loc[3, "split"] = "validation"
    with pytest.raises(DatasetError, match="'validation'"):
        write_dataset(tmp_path / "ds", df, {})


@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 60), sensors=st.integers(1, 5), seed=st.integers(0, 1000))
def test_round_trip_property(tmp_path_factory, n, sensors, seed):
    path = tmp_path_factory.mktemp("ds")
    df = make_frames(n, sensors=sensors, seed=seed)
    ds = load_dataset(write_dataset(path, df, {}).path)
    assert ds.sensor_count == sensors
    np.testing.assert_array_equal(ds.frames["time_ns"].to_numpy(), df["time_ns"].to_numpy())
    np.testing.assert_array_equal(
        ds.frames[mag_columns(sensors)].to_numpy(), df[mag_columns(sensors)].to_numpy(np.float32)
    )
    assert ds.info.row_counts.total == n


# ---- rows checked on load; large datasets summarised from a sample -------------------------------


def _edited(tmp_path, edit) -> str:  # type: ignore[no-untyped-def]
    """A dataset whose rows were edited after align wrote it (info.json's hashes updated too, as
    an editing user would), loaded: the one error line."""
    import pyarrow.parquet as pq

    from joint_calib.calibrate.dataset import _fingerprint, load_dataset

    ds = write_dataset(tmp_path / "ds", make_frames(300), {})
    f = sorted((ds.path / "data").glob("*.parquet"))[0]
    df = pq.read_table(f).to_pandas()
    edit(df)
    df.to_parquet(f)
    info = json.loads((ds.path / "meta" / "info.json").read_text())
    _, shas = _fingerprint(ds.path, [f])
    info["files"][f"data/{f.name}"].update(bytes=f.stat().st_size, sha256=shas[f"data/{f.name}"])
    (ds.path / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError) as err:
        load_dataset(ds.path)
    assert "\n" not in str(err.value) and len(str(err.value)) < 600
    return str(err.value)


def test_nan_ground_truth_marked_valid_is_refused(tmp_path):
    def edit(df):  # type: ignore[no-untyped-def]
        df.loc[df.index[df["gt_valid"]][:7], "q1"] = np.nan

    assert "column q1: 7 rows with gt_valid true hold NaN" in _edited(tmp_path, edit)


def test_readings_beyond_the_sensor_range_flagged_ok_are_refused(tmp_path):
    def edit(df):  # type: ignore[no-untyped-def]
        ok = df.index[df["mag_s1_ok"]][:3]
        df["mag_s1_z"] = df["mag_s1_z"].astype(np.float32)
        df.loc[ok, "mag_s1_z"] = np.float32(3e38)

    line = _edited(tmp_path, edit)
    assert "column mag_s1_z: 3 readings flagged ok" in line and "3e+38" in line


def test_time_running_backwards_in_an_episode_is_refused(tmp_path):
    def edit(df):  # type: ignore[no-untyped-def]
        df.loc[100, "time_ns"] = df.loc[10, "time_ns"]

    assert "column time_ns: runs backwards 1 times" in _edited(tmp_path, edit)


def test_a_large_dataset_is_summarised_from_metadata_and_a_sample(tmp_path):
    from joint_calib.calibrate.dataset import load_dataset_sample

    frames = make_frames(3000)
    write_dataset(tmp_path / "ds", frames, {})
    ds, counts = load_dataset_sample(tmp_path / "ds", max_rows=400)
    assert counts is not None and counts.sampled_rows <= 400 and len(ds.frames) <= 400
    want = frames["split"].value_counts().to_dict()
    assert counts.rows == 3000 and counts.split_rows == want  # exact, from info.json
    full, none = load_dataset_sample(tmp_path / "ds", max_rows=10_000)
    assert none is None and len(full.frames) == 3000  # small: the whole dataset, as before
    # the sample's readings are the dataset's own rows (the usability line judges them)
    sample_t = ds.frames["time_ns"].to_numpy()
    rows = full.frames.set_index("time_ns").loc[sample_t]
    cols = [c for c in full.frames.columns if c.startswith("mag_s") and not c.endswith("_ok")]
    assert cols
    np.testing.assert_array_equal(ds.frames[cols].to_numpy(), rows[cols].to_numpy())


def test_a_dataset_over_a_memory_budget_loads_spread_blocks(tmp_path):
    from joint_calib.calibrate.dataset import load_dataset

    write_dataset(tmp_path / "ds", [make_frames(300, episode=0), make_frames(300, episode=1)], {})
    part = load_dataset(tmp_path / "ds", max_rows=350)
    assert part.rows_on_disk == 600 and len(part.frames) <= 350
    whole = load_dataset(tmp_path / "ds", max_rows=600)
    assert whole.rows_on_disk is None and len(whole.frames) == 600
    assert part.fingerprint == whole.fingerprint  # the dataset's, not the part's


def test_rows_written_as_arrays_match_the_frames_path_byte_for_byte(tmp_path):
    """align writes its rows as arrays (no pandas): the same files as the frame path, and the
    returned dataset's rows, stats and arrays are those the files hold when read back."""
    from joint_calib.calibrate.dataset import arrays_from_frames

    frames = [make_frames(300, seed=3, episode=0), make_frames(120, seed=4, episode=1)]
    frames[0].loc[7, "mag_s1_x"] = np.nan
    frames[0].loc[7, "mag_s1_ok"] = False
    for i, f in enumerate(frames):
        f["log_index"] = np.int16(i)
    info = {"rig": load_rig().to_dict(), "joint": {"name": "shoulder_left", "euler": "xyz"}}
    by_frames = write_dataset(tmp_path / "frames", frames, info)
    arrays = [arrays_from_frames(f, 4) for f in frames]
    by_arrays = write_dataset(tmp_path / "arrays", arrays, info)
    for name in ("part-00000.parquet", "part-00001.parquet"):
        a = (tmp_path / "frames" / "data" / name).read_bytes()
        assert a == (tmp_path / "arrays" / "data" / name).read_bytes(), name
    assert by_arrays.stats == by_frames.stats
    assert by_arrays.info.row_counts == by_frames.info.row_counts
    assert by_arrays.fingerprint == load_dataset(tmp_path / "arrays").fingerprint
    # the rows as arrays before any frame is made, then as the frame, equal what is on disk
    back = load_dataset(tmp_path / "arrays")
    for split in (None, "train", "val"):
        got, want = by_arrays.arrays(split), back.arrays(split)
        assert len(got) == len(want) > 0
        for field in ("episode", "time_ns", "field_mT", "ok", "quat", "gt_valid", "split"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), field)
        np.testing.assert_array_equal(got.extra["log_index"], want.extra["log_index"])
    pd.testing.assert_frame_equal(by_arrays.frames, back.frames)
    assert by_arrays.sensor_count == 4


def test_rows_written_as_arrays_are_checked_like_frames(tmp_path):
    """The arrays path refuses what the frame path refuses (a bad split label, a reading flagged
    ok beyond the sensor's range) with the same line."""
    from joint_calib.calibrate.dataset import arrays_from_frames

    info = {"rig": load_rig().to_dict(), "joint": {"name": "shoulder_left", "euler": "xyz"}}
    bad_split = make_frames(50)
    bad_split.loc[3, "split"] = "holdout"
    far = make_frames(50, seed=1)
    far.loc[4, "mag_s0_x"], far.loc[4, "mag_s0_ok"] = 1e6, True
    for k, frame in enumerate((bad_split, far)):
        lines = []
        for what, rows in (("frames", frame), ("arrays", arrays_from_frames(frame, 4))):
            with pytest.raises(DatasetError) as err:
                write_dataset(tmp_path / f"{what}{k}", rows, info)
            lines.append(str(err.value).replace(f"{what}{k}", "DS"))
        assert lines[0] == lines[1]
