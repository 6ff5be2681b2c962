"""The recording format: what is written is what is read, and broken files fail clearly."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    LogWriter,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
    read_log,
)
from joint_calib.errors import LogError
from tests.helpers import RECORDINGS

T0 = 1_765_000_000_000_000_000


def _batches(rng: np.random.Generator, n: int, sensors: int, t0: int = T0):
    t = t0 + np.cumsum(rng.integers(1, 30_000_000, n))
    field = rng.normal(0, 30, (n, sensors, 3)).astype(np.float32)
    field[rng.random((n, sensors)) < 0.1] = np.nan
    status = rng.choice([0, SENSOR_ERROR_VALUE, 1], size=(n, sensors)).astype(np.uint32)
    mag = MagneticBatch(
        t,
        t - 7,
        field,
        status,
        rng.normal(25, 1, (n, sensors)).astype(np.float32),
        rng.integers(0, 2**16, (n, sensors)).astype(np.uint32),
    )
    quat = (
        Rotation.random(2 * n, random_state=int(rng.integers(1 << 31))).as_quat().reshape(n, 2, 4)
    )
    trk = TrackerBatch(
        t,
        t,
        rng.normal(0, 1, (n, 2, 3)),
        quat,
        rng.random((n, 2)) > 0.2,
        np.ones((n, 2), bool),
        rng.choice([200, 201, 101], (n, 2)),
    )
    tgt = TargetBatch(t, t + 1, rng.uniform(-2, 2, (n, 3)))
    return mag, trk, tgt


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 200), sensors=st.integers(1, 6))
def test_round_trip(tmp_path: Path, seed: int, n: int, sensors: int) -> None:
    rng = np.random.default_rng(seed)
    mag, trk, tgt = _batches(rng, n, sensors)
    path = tmp_path / f"rt-{seed}-{n}-{sensors}.mcap"
    with LogWriter(path, sensor_ids=range(sensors), tracker_serials=("A", "B")) as w:
        w.write_magnetic(mag)
        w.write_trackers(trk)
        w.write_targets(tgt)
    log = read_log(path)
    assert log.recovery.complete
    m = log.stream(TOPIC_MAGNETIC)
    np.testing.assert_array_equal(m.log_time_ns, mag.log_time_ns)
    np.testing.assert_array_equal(m.publish_time_ns, mag.publish_time_ns)
    np.testing.assert_array_equal(m["field_mT"], mag.field_mT)  # NaN positions equal too
    np.testing.assert_array_equal(m["status"], mag.status)
    np.testing.assert_array_equal(m["frame_counter"], mag.frame_counter)
    np.testing.assert_array_equal(m["sensor_id"], np.arange(sensors))
    np.testing.assert_allclose(log.stream(TOPIC_TARGET)["q"], tgt.q)
    s = log.stream(TOPIC_TRACKER_STATE)
    np.testing.assert_array_equal(s["pose_valid"], trk.pose_valid)
    np.testing.assert_array_equal(s["tracking_result"], trk.tracking_result)
    np.testing.assert_array_equal(
        s["relative_valid"], (trk.pose_valid & (trk.tracking_result == 200)).all(axis=1)
    )
    # the relative orientation is base⁻¹·moving
    rel = Rotation.from_quat(log.stream(TOPIC_TRACKER_RELATIVE)["quat"])
    want = Rotation.from_quat(trk.quat[:, 0]).inv() * Rotation.from_quat(trk.quat[:, 1])
    assert np.all((rel.inv() * want).magnitude() < 1e-9)


def test_truncated_log_recovers_complete_chunks(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    path = tmp_path / "full.mcap"
    with LogWriter(path, chunk_size=4096) as w:
        for i in range(20):
            mag, _, _ = _batches(rng, 50, 4, t0=T0 + i * 2_000_000_000)
            w.write_magnetic(mag)
    full = read_log(path)
    data = path.read_bytes()
    with open(path, "rb") as fh:
        data_end = make_reader(fh).get_summary().chunk_indexes[-1].chunk_start_offset + 100
    for frac in (0.3, 0.77, 0.99):  # of the data section: a crash mid-write
        cut = tmp_path / f"cut-{frac}.mcap"
        cut.write_bytes(data[: int(data_end * frac)])
        log = read_log(cut)
        assert not log.recovery.complete and log.recovery.error
        n = len(log.stream(TOPIC_MAGNETIC))
        assert 0 < n < len(full.stream(TOPIC_MAGNETIC))
        # what is recovered is an exact prefix of what was written
        np.testing.assert_array_equal(
            log.stream(TOPIC_MAGNETIC).log_time_ns, full.stream(TOPIC_MAGNETIC).log_time_ns[:n]
        )


def test_topic_filter_reads_the_same_messages_as_a_full_read(tmp_path: Path) -> None:
    # Each channel's record sits in the chunk of its first messages; a filtered read must keep them.
    rng = np.random.default_rng(3)
    path = tmp_path / "filtered.mcap"
    with LogWriter(path, chunk_size=8192) as w:
        for i in range(6):
            mag, trk, tgt = _batches(rng, 40, 4, t0=T0 + i * 2_000_000_000)
            w.write_magnetic(mag)
            w.write_trackers(trk)
            w.write_targets(tgt)
    full = read_log(path)
    for topics in ([TOPIC_MAGNETIC], [TOPIC_TARGET, TOPIC_TRACKER_STATE], [TOPIC_TRACKER_RELATIVE]):
        part = read_log(path, topics=topics)
        assert set(part.streams) == set(topics)
        for topic in topics:
            a, b = full.stream(topic), part.stream(topic)
            assert len(a) == 240
            np.testing.assert_array_equal(b.log_time_ns, a.log_time_ns)
            np.testing.assert_array_equal(b.publish_time_ns, a.publish_time_ns)
            for key, col in a.columns.items():
                np.testing.assert_array_equal(b.columns[key], col, err_msg=f"{topic} {key}")


def test_writer_output_opens_with_the_mcap_reader_including_summary(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    mag, trk, tgt = _batches(rng, 100, 4)
    path = tmp_path / "a.mcap"
    with LogWriter(path) as w:
        w.write_magnetic(mag)
        w.write_trackers(trk)
        w.write_targets(tgt)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 100 * 6
        assert {c.topic for c in summary.channels.values()} >= {
            TOPIC_MAGNETIC,
            TOPIC_TARGET,
            TOPIC_TRACKER_STATE,
        }
        assert summary.chunk_indexes and all(
            ci.compression == "zstd" for ci in summary.chunk_indexes
        )


def test_writer_refuses_to_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(LogError, match="already exists"):
        LogWriter(path)
    assert path.read_bytes() == b"precious"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty"),
        (b"time qx qy qz qw\n1 0 0 0 1\n", "not an MCAP file"),
        (b"\x89MCAP0\r\n", "no complete record"),
    ],
)
def test_unreadable_files_give_one_line(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError, match=message) as err:
        read_log(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_missing_channel_is_named(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    mag, _, _ = _batches(rng, 10, 4)
    path = tmp_path / "mag-only.mcap"
    with LogWriter(path) as w:
        w.write_magnetic(mag)
    with pytest.raises(LogError, match="/tracker/state"):
        read_log(path, require=[TOPIC_TRACKER_STATE])


RERUN = str(Path(sys.executable).parent / "rerun")


@pytest.mark.parametrize("name", ["clean.mcap", "faulty.mcap"])
def test_recordings_open_in_the_mcap_reader_and_in_rerun(tmp_path: Path, name: str) -> None:
    """The issue's interoperability promise, on the sample logs `joint-calib collect` made."""
    from mcap_protobuf.decoder import DecoderFactory

    path = RECORDINGS / name
    ours = read_log(path)
    counts = {t: len(s) for t, s in ours.streams.items()}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == sum(counts.values())
        by_topic = {
            c.topic: summary.statistics.channel_message_counts[cid]
            for cid, c in summary.channels.items()
        }
        assert by_topic == counts
        assert {m.name for m in reader.iter_metadata()} >= {
            "format",
            "rig",
            "session",
            "devices",
            "sim_truth",
        }
        assert [a.name for a in reader.iter_attachments()] == ["rig.toml"]
        # every message decodes with the stock protobuf decoder, from the schemas the file carries
        decoded = Counter(
            ch.topic for _, ch, _, msg in reader.iter_decoded_messages() if msg is not None
        )
        assert decoded == counts

    info = subprocess.run(
        [RERUN, "mcap", "info", str(path)], capture_output=True, text=True, timeout=120
    )
    assert info.returncode == 0, info.stderr
    assert "Summary                  embedded" in info.stdout
    for topic, n in counts.items():
        assert any(topic in line and f" {n} " in line for line in info.stdout.splitlines()), (
            topic,
            n,
        )
    rrd = tmp_path / name.replace(".mcap", ".rrd")
    conv = subprocess.run(
        [RERUN, "mcap", "convert", str(path), "--application-id", "joint-calib", "-o", str(rrd)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert conv.returncode == 0, conv.stderr
    assert " WARN" not in conv.stderr and " ERROR" not in conv.stderr, conv.stderr
    verify = subprocess.run(
        [RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert verify.returncode == 0, verify.stderr
    import rerun.chunk as rrc

    rows: Counter[str] = Counter()
    for chunk in rrc.RrdReader(rrd).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    assert {t: rows[t] for t in counts} == counts  # one row per message, every channel
