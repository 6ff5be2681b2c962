"""The recording format: what is written is what is read, and broken files fail clearly."""

from __future__ import annotations

import json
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
    LogWindows,
    LogWriter,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
    Window,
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


# ---- the writer: what mcap and protobuf would write, byte for byte -------------------------------

_OPS = st.lists(
    st.tuples(
        st.sampled_from(["msgs", "msgs", "msgs", "flush", "metadata", "attachment", "channel"]),
        st.integers(0, 2**32 - 1),
    ),
    min_size=1,
    max_size=25,
)


def _apply(writer: object, ops: list, *, blocks: bool) -> None:
    """The same calls on McapBlockWriter (``blocks``) and on mcap's Writer (one message a call)."""
    from joint_calib.collect.log_format.wire import Rows

    w: object = writer
    w.start("prof", "lib/1")  # type: ignore[attr-defined]
    sid = w.register_schema(name="s", encoding="protobuf", data=b"schema")  # type: ignore[attr-defined]
    channels = [w.register_channel(topic="/a", message_encoding="protobuf", schema_id=sid)]  # type: ignore[attr-defined]
    for kind, seed in ops:
        r = np.random.default_rng(seed)
        if kind == "msgs":
            n = int(r.integers(1, 200))
            cid = r.choice(channels, n)
            t = r.integers(0, 2**62, n)
            data = [
                r.integers(0, 256, int(k)).astype(np.uint8).tobytes() for k in r.integers(0, 90, n)
            ]
            if blocks:
                lens = np.array([len(d) for d in data])
                w.add_messages(cid, t, t + 3, Rows(lens, np.frombuffer(b"".join(data), np.uint8)))  # type: ignore[attr-defined]
            else:
                for c, a, d in zip(cid.tolist(), t.tolist(), data, strict=True):
                    w.add_message(c, a, d, a + 3)  # type: ignore[attr-defined]
        elif kind == "flush":
            w.flush()  # type: ignore[attr-defined]
        elif kind == "metadata":
            w.add_metadata(f"m{seed % 7}", {"k": str(seed), "json": "[1, 2]"})  # type: ignore[attr-defined]
        elif kind == "attachment":
            w.add_attachment(
                create_time=seed,
                log_time=seed + 1,
                name="a.toml",
                media_type="text/plain",
                data=bytes(seed % 300),
            )  # type: ignore[attr-defined]
        elif kind == "channel" and len(channels) < 5:
            channels.append(
                w.register_channel(
                    topic=f"/c{len(channels)}", message_encoding="protobuf", schema_id=sid
                )
            )  # type: ignore[attr-defined]
    w.finish()  # type: ignore[attr-defined]


@settings(max_examples=25, deadline=None)
@given(ops=_OPS, chunk_size=st.sampled_from([200, 3000, 64 * 1024]))
def test_block_writer_writes_what_mcaps_writer_writes(ops: list, chunk_size: int) -> None:
    """Chunks (split where mcap splits them), message indexes, summary, CRCs: the same bytes."""
    import io

    from mcap.writer import CompressionType, Writer

    from joint_calib.collect.log_format.container import McapBlockWriter

    ours, theirs = io.BytesIO(), io.BytesIO()
    _apply(McapBlockWriter(ours, chunk_size=chunk_size), ops, blocks=True)
    _apply(
        Writer(
            theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True
        ),
        ops,
        blocks=False,
    )
    assert ours.getvalue() == theirs.getvalue()


def _floats(shape: tuple[int, ...], rng: np.random.Generator, dtype: type) -> np.ndarray:
    """Values protobuf treats specially among ordinary ones: ±0, NaN, ±inf, tiny and huge."""
    special = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1e-40, 3e38, 1.0], dtype=dtype)
    out = rng.normal(0, 50, shape).astype(dtype)
    pick = rng.random(shape) < 0.3
    out[pick] = rng.choice(special, int(pick.sum()))
    return out


def _protobuf_reference(rng: np.random.Generator, n: int, s: int):
    """Random batches and the payloads protobuf itself serialises for them, per channel."""
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    from joint_calib.collect.log_format import payloads
    from joint_calib.collect.log_format.schema import (
        JointOrientation,
        MagneticReading,
        SimTrackerTruth,
        SimTruth,
        TrackerState,
    )

    def stamp(m, t):
        m.timestamp.seconds, m.timestamp.nanos = int(t // 10**9), int(t % 10**9)

    t = rng.integers(-(2**40), 2**62, n)
    t[: min(n, 2)] = 0
    ids = rng.integers(0, 2**32, s).tolist()
    f = _floats((n, s, 3), rng, np.float32)
    status = rng.choice([0, 1, 127, 128, 2**31, 2**32 - 1], (n, s)).astype(np.uint32)
    temp = _floats((n, s), rng, np.float32)
    fc = rng.integers(0, 2**32, (n, s)).astype(np.uint32)
    jid = int(rng.choice([0, 1, 300]))
    q = _floats((n, 3), rng, np.float64)
    quat = _floats((n, 4), rng, np.float64)
    names = [str(rng.choice(["", "axis0", "shoulder_left_axis2"])) for _ in range(3)]
    valid = rng.random((n, 2)) < 0.5
    results = rng.choice([0, 1, 200, 201, -1, -(2**31)], (n, 2))
    flag = rng.random(n) < 0.5
    true_t = rng.integers(-(2**62), 2**62, n)
    cases = {
        "magnetic": (
            payloads.magnetic(jid, ids, f, status, temp, fc),
            [
                MagneticReading(
                    joint_id=jid,
                    sensor_id=ids,
                    x=f[i, :, 0].tolist(),
                    y=f[i, :, 1].tolist(),
                    z=f[i, :, 2].tolist(),
                    status=status[i].tolist(),
                    temperature_c=temp[i].tolist(),
                    frame_counter=fc[i].tolist(),
                )
                for i in range(n)
            ],
        ),
        "joint_states": (payloads.joint_states(t, names, q), []),
        "poses": (payloads.poses(names[2], t, q, quat), []),
        "tracker_state": (
            payloads.tracker_state(
                ("base", "moving"), (names[0], "LHR-1"), valid, valid[:, ::-1], results, flag
            ),
            [
                TrackerState(
                    role=("base", "moving"),
                    serial=(names[0], "LHR-1"),
                    pose_valid=valid[i].tolist(),
                    connected=valid[i, ::-1].tolist(),
                    tracking_result=results[i].tolist(),
                    relative_valid=bool(flag[i]),
                )
                for i in range(n)
            ],
        ),
        "joint_orientation": (
            payloads.joint_orientation(q, quat, flag),
            [
                JointOrientation(q=q[i].tolist(), quat=quat[i].tolist(), valid=bool(flag[i]))
                for i in range(n)
            ],
        ),
        "sim_truth": (
            payloads.sim_truth(true_t, q, quat, status, f, temp),
            [
                SimTruth(
                    true_time_ns=int(true_t[i]),
                    q=q[i].tolist(),
                    quat=quat[i].tolist(),
                    injected=status[i].tolist(),
                    field_true_mT=f[i].reshape(-1).tolist(),
                    temperature_c=temp[i].tolist(),
                )
                for i in range(n)
            ],
        ),
        "sim_tracker_truth": (
            payloads.sim_tracker_truth(true_t, q, quat, results.astype(np.uint32)),
            [
                SimTrackerTruth(
                    true_time_ns=int(true_t[i]),
                    q=q[i].tolist(),
                    relative_quat=quat[i].tolist(),
                    injected=results[i].astype(np.uint32).tolist(),
                )
                for i in range(n)
            ],
        ),
    }
    for i in range(n):
        m = JointStates()
        stamp(m, t[i])
        for name, v in zip(names, q[i].tolist(), strict=True):
            m.joints.add(name=name, position=v)
        cases["joint_states"][1].append(m)
        p = PoseInFrame(frame_id=names[2])
        stamp(p, t[i])
        p.pose.position.x, p.pose.position.y, p.pose.position.z = q[i].tolist()
        o = p.pose.orientation
        o.x, o.y, o.z, o.w = quat[i].tolist()
        cases["poses"][1].append(p)
    return cases


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 60), sensors=st.integers(0, 6))
def test_payloads_are_the_bytes_protobuf_serialises(seed: int, n: int, sensors: int) -> None:
    rng = np.random.default_rng(seed)
    for name, (rows, messages) in _protobuf_reference(rng, n, sensors).items():
        want = [m.SerializeToString() for m in messages]
        assert rows.rows().tolist() == want, name


# ---- the reader: the vectorised path equals protobuf's, message by message -----------------------


def _wire_fields(data: bytes) -> list[tuple[int, int, bytes]] | None:
    """(field number, wire type, the field's bytes with its tag) of a serialised message."""
    from joint_calib.collect.log_format.wire import _varint_at

    out, p = [], 0
    while p < len(data):
        t = _varint_at(data, p, len(data))
        if t is None:
            return None
        q = p + t[1]
        wt = t[0] & 7
        if wt == 0:
            v = _varint_at(data, q, len(data))
            if v is None:
                return None
            q += v[1]
        elif wt in (1, 5):
            q += 8 if wt == 1 else 4
        elif wt == 2:
            v = _varint_at(data, q, len(data))
            if v is None:
                return None
            q += v[1] + v[0]
        else:
            return None
        out.append((t[0] >> 3, wt, data[p:q]))
        p = q
    return out


def _unpacked(msg: object, number: int, field: bytes) -> bytes:
    """A packed repeated field written the other legal way: one tagged value per entry."""
    from google.protobuf.descriptor import FieldDescriptor as FD

    from joint_calib.collect.log_format.wire import _varint_at, tag, varint_bytes

    f = msg.DESCRIPTOR.fields_by_number[number]  # type: ignore[attr-defined]
    t = _varint_at(field, 0, len(field))
    ln = _varint_at(field, t[1], len(field))
    body = field[t[1] + ln[1] :]
    if f.type in (FD.TYPE_FLOAT, FD.TYPE_DOUBLE):
        size = 4 if f.type == FD.TYPE_FLOAT else 8
        wt = 5 if size == 4 else 1
        return b"".join(tag(number, wt) + body[i : i + size] for i in range(0, len(body), size))
    out, p = b"", 0
    while p < len(body):
        v = _varint_at(body, p, len(body))
        out += tag(number, 0) + varint_bytes(v[0])
        p += v[1]
    return out


def _variant(msg: object, rng: np.random.Generator) -> bytes:
    """A message written in a way protobuf accepts (or not) that is not our canonical layout."""
    from joint_calib.collect.log_format.wire import tag, varint_bytes

    data = msg.SerializeToString()  # type: ignore[attr-defined]
    fields = _wire_fields(data) or []
    kind = int(rng.integers(8))
    if kind == 0 and len(fields) > 1:  # another field order
        order = rng.permutation(len(fields))
        return b"".join(fields[i][2] for i in order)
    if kind == 1:  # packed vs unpacked
        out = b""
        for number, wt, raw in fields:
            f = msg.DESCRIPTOR.fields_by_number.get(number)  # type: ignore[attr-defined]
            packable = f is not None and f.is_repeated and f.message_type is None and wt == 2
            packable = packable and f.type != f.TYPE_STRING
            out += _unpacked(msg, number, raw) if packable and rng.random() < 0.7 else raw
        return out
    if kind == 2:  # an unknown field
        at = int(rng.integers(len(fields) + 1))
        extra = tag(int(rng.integers(20, 2000)), 0) + varint_bytes(int(rng.integers(0, 2**40)))
        return b"".join(f[2] for f in fields[:at]) + extra + b"".join(f[2] for f in fields[at:])
    if kind == 3 and fields:  # a field twice (last one wins, or the two concatenate)
        k = int(rng.integers(len(fields)))
        return data + fields[k][2]
    if kind == 4 and data:  # cut short
        return data[: int(rng.integers(len(data)))]
    if kind == 5 and data:  # a flipped byte
        b = bytearray(data)
        b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
        return bytes(b)
    if kind == 6 and fields:  # a known field in the wrong wire type
        number = fields[int(rng.integers(len(fields)))][0]
        return data + tag(number, 2 if fields[0][1] != 2 else 0) + b"\x01\x01"
    return b""  # every field at its default


def _decode_both(messages: list[bytes], schema: str):
    from joint_calib.collect.log_format.decode import CODECS, ChannelDecoder, ShapeError

    buf = np.frombuffer(b"".join(messages) + b"\x00", dtype=np.uint8)
    lens = np.array([len(m) for m in messages], dtype=np.int64)
    starts = np.cumsum(lens) - lens
    out = []
    for vectorised in (True, False):
        dec = ChannelDecoder(CODECS[schema], vectorised=vectorised)
        try:
            r = dec.decode(buf, starts, starts + lens)
            out.append(("ok", r.keep, r.columns, dec.width, dec.constants))
        except ShapeError as exc:
            out.append(("refused", exc.row))
    return out


def _same(a: tuple, b: tuple) -> None:
    assert a[0] == b[0], (a[0], b[0])
    if a[0] == "refused":
        assert a[1] == b[1]
        return
    np.testing.assert_array_equal(a[1], b[1])
    assert a[3] == b[3]
    assert a[2].keys() == b[2].keys()
    for k in a[2]:
        assert a[2][k].dtype == b[2][k].dtype and a[2][k].shape == b[2][k].shape, k
        np.testing.assert_array_equal(a[2][k], b[2][k], err_msg=k)
    assert (a[4] or {}).keys() == (b[4] or {}).keys()
    for k in a[4] or {}:
        np.testing.assert_array_equal(a[4][k], b[4][k])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 400),
    sensors=st.integers(0, 5),
    unusual=st.sampled_from([0.0, 0.02, 0.3, 1.0]),
)
def test_vectorised_decoding_equals_protobufs_on_generated_messages(
    seed: int, n: int, sensors: int, unusual: float
) -> None:
    """Canonical messages (all default values included), and others written in every way
    protobuf accepts or rejects: another field order, unpacked repeated fields, unknown fields,
    a field twice, cut short, a flipped byte, a wrong wire type, a sensor count of its own."""
    rng = np.random.default_rng(seed)
    for name, (_, messages) in _protobuf_reference(rng, n, sensors).items():
        if name in ("magnetic", "sim_truth"):
            for m in messages:
                if rng.random() < unusual / 2:  # a reading with another sensor count
                    for field in ("x", "status", "temperature_c", "injected", "field_true_mT"):
                        if hasattr(m, field) and len(getattr(m, field)):
                            del getattr(m, field)[-1]
        payloads = [
            _variant(m, rng) if rng.random() < unusual else m.SerializeToString() for m in messages
        ]
        fast, slow = _decode_both(payloads, messages[0].DESCRIPTOR.full_name)
        _same(fast, slow)


def _read_both(path: Path) -> None:
    fast, slow = read_log(path), read_log(path, vectorised=False)
    assert fast.streams.keys() == slow.streams.keys()
    for topic, a in fast.streams.items():
        b = slow.streams[topic]
        np.testing.assert_array_equal(a.log_time_ns, b.log_time_ns)
        np.testing.assert_array_equal(a.publish_time_ns, b.publish_time_ns)
        assert a.columns.keys() == b.columns.keys(), topic
        for key, col in a.columns.items():
            assert col.dtype == b.columns[key].dtype and col.shape == b.columns[key].shape
            np.testing.assert_array_equal(col, b.columns[key], err_msg=f"{path} {topic} {key}")
    assert fast.metadata == slow.metadata and fast.recovery == slow.recovery


@pytest.mark.parametrize("name", ["clean.mcap", "faulty.mcap", "truncated.mcap"])
def test_sample_logs_read_the_same_on_both_paths(name: str) -> None:
    _read_both(RECORDINGS / name)


def test_imported_logs_read_the_same_on_both_paths(tmp_path: Path) -> None:
    """A log from the text importer and one from the ROS-bag importer."""
    from joint_calib.collect.importers import import_source
    from tests.test_import_rosbag import make_truth, write_bag

    rng = np.random.default_rng(4)
    n = 300
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    field = rng.normal(0, 20, (n, 12))
    lines = ["time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * 4)]
    for i in range(n):
        lines.append(
            " ".join(map(repr, [i * 0.01, *q[i].tolist(), 0.0, 0.0, 0.0, *field[i].tolist()]))
        )
    text = tmp_path / "robot.log"
    text.write_text("\n".join(lines) + "\n")
    import_source(text, tmp_path / "from-text.mcap")
    bag = write_bag(tmp_path / "session.bag", make_truth(n=200), ros=1)
    import_source(bag, tmp_path / "from-bag.mcap", joint_id=0)
    for out in ("from-text.mcap", "from-bag.mcap"):
        log = read_log(tmp_path / out)
        assert log.recovery.intact and len(log.stream(TOPIC_MAGNETIC)) > 50
        _read_both(tmp_path / out)


# ---- damage: checked chunks, resynchronisation, and a report that says what was lost -------------


def _clean() -> tuple[bytes, object]:
    return (RECORDINGS / "clean.mcap").read_bytes(), read_log(RECORDINGS / "clean.mcap")


def _chunks(data: bytes) -> list:
    from tests.fuzz.mutators import records

    return [r for r in records(data) if r.opcode == 0x06]


def _is_subset(log, full) -> None:
    """Every message read is the pristine one, values and all."""
    for topic, s in log.streams.items():
        ref = full.streams[topic]
        idx = np.searchsorted(ref.log_time_ns, s.log_time_ns)
        np.testing.assert_array_equal(ref.log_time_ns[idx], s.log_time_ns)
        for key, col in s.columns.items():
            want = ref.columns[key] if key in ("sensor_id", "serial") else ref.columns[key][idx]
            np.testing.assert_array_equal(col, want, err_msg=f"{topic} {key}")


def _same_log(log, full) -> None:
    assert log.streams.keys() == full.streams.keys()
    for topic, s in full.streams.items():
        assert len(log.streams[topic]) == len(s), topic
    _is_subset(log, full)


def test_a_chunk_that_fails_its_crc_is_skipped_by_position_and_the_loss_counted(
    tmp_path: Path,
) -> None:
    import zstandard
    from mcap.stream_reader import CRCValidationError

    data, full = _clean()
    c = _chunks(data)[len(_chunks(data)) // 2]
    bad = bytearray(data)
    bad[c.offset + 9 + 60] ^= 0x10  # one bit of the compressed records
    path = tmp_path / "bitrot.mcap"
    path.write_bytes(bytes(bad))
    log = read_log(path)
    rec = log.recovery
    assert rec.complete and not rec.intact and rec.bad_chunks == [c.offset]
    lost = {t: len(s) - len(log.streams[t]) for t, s in full.streams.items()}
    assert sum(lost.values()) > 0
    assert rec.messages_lost == {t: n for t, n in lost.items() if n}  # exactly, per channel
    assert f"at byte {c.offset}" in rec.describe() and "lost" in rec.describe()
    _is_subset(log, full)
    for topic, s in full.streams.items():  # the chunks after the bad one are read
        assert log.streams[topic].log_time_ns[-1] == s.log_time_ns[-1]
    # the mcap library's own reader, validating CRCs, refuses the same file outright
    with open(path, "rb") as fh, pytest.raises((CRCValidationError, zstandard.ZstdError)):
        for _ in make_reader(fh, validate_crcs=True).iter_messages():
            pass


def test_a_repeated_chunk_yields_no_message_twice(tmp_path: Path) -> None:
    from tests.fuzz.mutators import _with_indexes

    data, full = _clean()
    a, b = _with_indexes(data, _chunks(data)[3])
    path = tmp_path / "twice.mcap"
    path.write_bytes(data[:b] + data[a:b] + data[b:])
    log = read_log(path)
    assert log.recovery.duplicate_chunks == [b]
    assert "1 repeated chunk(s) ignored" in log.recovery.describe()
    assert not log.recovery.messages_lost  # the summary was found where it moved to
    _same_log(log, full)


@pytest.mark.parametrize("damage", ["opcode", "length", "shorter length"])
def test_a_chunk_with_a_damaged_header_is_still_read(tmp_path: Path, damage: str) -> None:
    import struct

    data, full = _clean()
    c = _chunks(data)[5]
    bad = bytearray(data)
    if damage == "opcode":
        bad[c.offset] = 0x46
    else:
        delta = 1000 if damage == "length" else -1000
        struct.pack_into("<Q", bad, c.offset + 1, c.length + delta)
    path = tmp_path / "header.mcap"
    path.write_bytes(bytes(bad))
    log = read_log(path)
    assert not log.recovery.intact
    assert f"the chunk at byte {c.offset} has a damaged" in " ".join(log.recovery.damage)
    _same_log(log, full)  # nothing lost: the chunk's content passed its CRC


def test_damage_mid_file_is_skipped_and_the_rest_read(tmp_path: Path) -> None:
    data, full = _clean()
    chunks = _chunks(data)
    start = chunks[4].offset - 100
    bad = bytearray(data)
    bad[start : chunks[6].offset + 50] = bytes(chunks[6].offset + 50 - start)  # a lost run
    path = tmp_path / "hole.mcap"
    path.write_bytes(bytes(bad))
    rec = read_log(path).recovery
    log = read_log(path)
    assert rec.complete and "truncated" not in rec.describe()
    assert rec.bytes_skipped > 0 and rec.messages_lost
    assert sum(rec.messages_lost.values()) == sum(
        len(s) - len(log.streams[t]) for t, s in full.streams.items()
    )
    _is_subset(log, full)
    assert log.stream(TOPIC_MAGNETIC).log_time_ns[-1] == full.stream(TOPIC_MAGNETIC).log_time_ns[-1]


def test_damaged_metadata_is_reported_and_its_json_refused_in_one_line(tmp_path: Path) -> None:
    data, full = _clean()
    at = data.index(b'"magnetic": {')  # inside the rig's JSON metadata
    digit = data.index(b'"rate_hz": ', at) + len(b'"rate_hz": ')
    changed = bytearray(data)
    changed[digit] = ord("9") if data[digit] != ord("9") else ord("8")
    path = tmp_path / "digit.mcap"
    path.write_bytes(bytes(changed))
    log = read_log(path)
    assert log.recovery.metadata_suspect and "data section fails its CRC" in log.recovery.describe()
    broken = bytearray(data)
    broken[at] = ord("}")
    path.write_bytes(bytes(broken))
    with pytest.raises(LogError, match="metadata rig.json is not valid JSON") as err:
        _ = read_log(path).rig
    assert "\n" not in str(err.value)


def _foreign():
    from tests.fuzz.mutators import foreign_logs

    return foreign_logs()


@pytest.mark.parametrize("foreign", _foreign(), ids=lambda m: m.detail)
def test_foreign_mcaps_are_refused_naming_the_channel(tmp_path: Path, foreign) -> None:
    path = tmp_path / "foreign.mcap"
    path.write_bytes(foreign.data)
    if not foreign.refuse:
        log = read_log(path)
        assert set(log.streams) == set(foreign.extra_topics)
        assert all(not s.columns for s in log.streams.values())
        return
    with pytest.raises(LogError) as err:
        read_log(path)
    text = str(err.value)
    assert "\n" not in text and "not a joint-calib log channel" in text
    assert any(t in text for t in ("/magnetic", "/target", "/tracker/state")), text


def test_an_unchunked_mcap_reads_like_a_chunked_one(tmp_path: Path) -> None:
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    from joint_calib.collect.log_format import MagneticReading

    rng = np.random.default_rng(5)
    field = rng.normal(0, 20, (40, 3, 3)).astype(np.float32)
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False)
        w.start()
        cid = w.register_channel("/magnetic", "protobuf", register_schema(w, MagneticReading))
        for i in range(40):
            m = MagneticReading(sensor_id=[0, 1, 2], x=field[i, :, 0].tolist(),
                                y=field[i, :, 1].tolist(), z=field[i, :, 2].tolist(),
                                status=[0, 1, 0])  # fmt: skip
            w.add_message(cid, T0 + i, m.SerializeToString(), T0 + i)
        w.finish()
    log = read_log(path)
    assert log.recovery.intact
    np.testing.assert_array_equal(log.stream(TOPIC_MAGNETIC)["field_mT"], field)
    _read_both(path)


def test_info_says_what_a_damaged_log_lost(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    from tests.helpers import cli

    data, full = _clean()
    c = _chunks(data)[2]
    bad = bytearray(data)
    bad[c.offset + 9 + 80] ^= 0x01
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(bad))
    r = cli(capsys, "info", path)
    assert r.code == 0
    assert "DAMAGED" in r.out and f"damaged chunk(s) skipped (at byte {c.offset})" in r.out
    j = cli(capsys, "info", path, "--json")
    report = json.loads(j.out)["recovered"]
    assert report["chunks_bad"] == 1 and sum(report["messages_lost"].values()) > 0


def test_log_writer_writes_what_protobuf_and_mcaps_writer_would(tmp_path: Path) -> None:
    """The whole write path against the reference: each message serialised by protobuf and
    handed to mcap's writer one by one, in the order the log writer promises (the kinds as they
    came, the tracker channels poll by poll, then all of a flush by log time)."""
    import io

    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.Log_pb2 import Log as FoxgloveLog
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import register_schema

    from joint_calib import __version__
    from joint_calib.collect.log_format import (
        FORMAT_NAME,
        FORMAT_VERSION,
        PROFILE,
        TOPIC_EVENTS,
        TOPIC_SCHEMAS,
        TOPIC_TRACKER_BASE,
        TOPIC_TRACKER_MOVING,
        MagneticReading,
        TrackerState,
    )
    from joint_calib.rotations import relative_rotation

    rng = np.random.default_rng(9)
    mag, trk, tgt = _batches(rng, 400, 4)
    path = tmp_path / "ours.mcap"
    with LogWriter(
        path, sensor_ids=range(4), tracker_serials=("A", "B"), flush_interval_s=1e9
    ) as w:
        w.write_targets(tgt)
        w.write_trackers(trk)
        w.write_magnetic(mag)
        w.write_event(T0 + 5, "hello", level="WARNING")

    def stamp(m, t):
        m.timestamp.seconds, m.timestamp.nanos = int(t // 10**9), int(t % 10**9)

    def pose(frame, t, p, q):
        m = PoseInFrame(frame_id=frame)
        stamp(m, t)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = p
        o = m.pose.orientation
        o.x, o.y, o.z, o.w = q
        return m.SerializeToString()

    rel_q = relative_rotation(trk.quat[:, 0], trk.quat[:, 1])
    rel_p = (
        Rotation.from_quat(trk.quat[:, 0]).inv().apply(trk.position_m[:, 1] - trk.position_m[:, 0])
    )
    ok = trk.pose_valid & (trk.tracking_result == 200)
    messages: list[tuple[int, str, bytes]] = []
    for i in range(len(tgt)):
        m = JointStates()
        stamp(m, tgt.publish_time_ns[i])
        for k, v in enumerate(tgt.q[i].tolist()):
            m.joints.add(name=f"axis{k}", position=v)
        messages.append((int(tgt.log_time_ns[i]), TOPIC_TARGET, m.SerializeToString()))
    for i in range(len(trk)):
        lt, pt = int(trk.log_time_ns[i]), int(trk.publish_time_ns[i])
        pos, quat = trk.position_m[i].tolist(), trk.quat[i].tolist()
        messages += [
            (lt, TOPIC_TRACKER_BASE, pose("tracking_world", pt, pos[0], quat[0])),
            (lt, TOPIC_TRACKER_MOVING, pose("tracking_world", pt, pos[1], quat[1])),
            (lt, TOPIC_TRACKER_RELATIVE, pose("tracker_base", pt, rel_p[i].tolist(),
                                              rel_q[i].tolist())),
            (lt, TOPIC_TRACKER_STATE, TrackerState(
                role=("base", "moving"), serial=("A", "B"), pose_valid=trk.pose_valid[i].tolist(),
                connected=trk.connected[i].tolist(),
                tracking_result=trk.tracking_result[i].tolist(),
                relative_valid=bool(ok[i].all())).SerializeToString()),
        ]  # fmt: skip
    for i in range(len(mag)):
        m = MagneticReading(
            joint_id=0, sensor_id=[0, 1, 2, 3], x=mag.field_mT[i, :, 0].tolist(),
            y=mag.field_mT[i, :, 1].tolist(), z=mag.field_mT[i, :, 2].tolist(),
            status=mag.status[i].tolist(), temperature_c=mag.temperature_c[i].tolist(),
            frame_counter=mag.frame_counter[i].tolist(),
        )  # fmt: skip
        messages.append((int(mag.log_time_ns[i]), TOPIC_MAGNETIC, m.SerializeToString()))
    ev = FoxgloveLog(level=3, message="hello", name="joint-calib")
    stamp(ev, T0 + 5)
    messages.append((T0 + 5, TOPIC_EVENTS, ev.SerializeToString()))
    publish = {TOPIC_TARGET: tgt.publish_time_ns, TOPIC_MAGNETIC: mag.publish_time_ns}

    ref = io.BytesIO()
    mw = Writer(ref, chunk_size=256 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
    mw.start(profile=PROFILE, library=f"joint-calib/{__version__}")
    mw.add_metadata("format", {"name": FORMAT_NAME, "version": FORMAT_VERSION})
    ids = {}
    for topic in (TOPIC_TARGET, TOPIC_TRACKER_BASE, TOPIC_TRACKER_MOVING, TOPIC_TRACKER_RELATIVE,
                  TOPIC_TRACKER_STATE, TOPIC_MAGNETIC, TOPIC_EVENTS):  # fmt: skip
        ids[topic] = mw.register_channel(
            topic, "protobuf", register_schema(mw, TOPIC_SCHEMAS[topic])
        )
    index = {TOPIC_TARGET: 0, TOPIC_MAGNETIC: 0}
    for lt, topic, data in sorted(messages, key=lambda m: m[0]):  # stable: ties keep their order
        if topic in publish:
            pt = int(publish[topic][index[topic]])
            index[topic] += 1
        elif topic == TOPIC_EVENTS:
            pt = lt
        else:
            pt = int(trk.publish_time_ns[np.searchsorted(trk.log_time_ns, lt)])
        mw.add_message(ids[topic], lt, data, pt)
    mw.finish()
    assert path.read_bytes() == ref.getvalue()


def test_a_missing_chunk_is_named_from_the_summarys_index(tmp_path: Path) -> None:
    from tests.fuzz.mutators import _with_indexes

    data, full = _clean()
    c = _chunks(data)[7]
    a, b = _with_indexes(data, c)
    path = tmp_path / "gone.mcap"
    path.write_bytes(data[:a] + data[b:])
    log = read_log(path)
    rec = log.recovery
    assert any(f"the first at byte {c.offset}" in line for line in rec.damage), rec.damage
    lost = {t: len(s) - len(log.streams[t]) for t, s in full.streams.items()}
    assert rec.messages_lost == {t: n for t, n in lost.items() if n} and rec.messages_lost
    _is_subset(log, full)


# ---- the read in time windows ------------------------------------------------------------------


def _windowed(path: Path, window_s: float, topics=None):
    """Every window of ``path`` (checked to partition the log's time), and the final Log."""
    with LogWindows(path, topics, window_s=window_s) as windows:
        got = list(windows)
        assert windows.log is not None
        log = windows.log
    assert got and got[-1].last and all(not w.last for w in got[:-1])
    for before, after in zip(got, got[1:], strict=False):  # adjoining, in time order
        assert before.end_ns is not None and before.end_ns == after.start_ns
    for w in got:
        for s in w.streams.values():
            if len(s):
                assert w.start_ns is None or s.log_time_ns[0] >= w.start_ns
                assert w.end_ns is None or s.log_time_ns[-1] < w.end_ns
    return got, log, windows


def _concatenated(windows: list[Window], full) -> None:
    """The windows of each channel, concatenated, are the whole-log read: rows, order, values."""
    topics = set().union(*(w.streams for w in windows))
    assert topics == set(full.streams)
    for topic, ref in full.streams.items():
        parts = [w.streams[topic] for w in windows if topic in w.streams]
        for name in ("log_time_ns", "publish_time_ns"):
            got = np.concatenate([getattr(p, name) for p in parts])
            np.testing.assert_array_equal(got, getattr(ref, name), err_msg=f"{topic} {name}")
        for key, col in ref.columns.items():
            if key in ("sensor_id", "serial"):  # one value per channel, in every window
                for p in parts:
                    np.testing.assert_array_equal(p.columns[key], col, err_msg=f"{topic} {key}")
                continue
            got = np.concatenate([p.columns[key] for p in parts])
            assert got.dtype == col.dtype and got.shape == col.shape, (topic, key)
            np.testing.assert_array_equal(got, col, err_msg=f"{topic} {key}")


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 2**32 - 1),
    blocks=st.integers(1, 8),
    n=st.integers(1, 80),
    window_s=st.sampled_from([0.001, 0.3, 1.0, 4.0, 1000.0]),
    chunk_size=st.sampled_from([1500, 6000, 64 * 1024]),
    ties=st.booleans(),
)
def test_time_windows_concatenate_to_the_whole_log_read(
    tmp_path: Path,
    seed: int,
    blocks: int,
    n: int,
    window_s: float,
    chunk_size: int,
    ties: bool,
) -> None:
    """Chunks that overlap in time (each kind of stream is written a block at a time), repeated
    times (a window boundary through equal stamps) and windows shorter than a chunk: each row
    comes once, in the window of its time, and the windows make up read_log's streams."""
    rng = np.random.default_rng(seed)
    path = tmp_path / f"w-{seed}-{blocks}-{n}-{chunk_size}.mcap"
    with LogWriter(path, sensor_ids=range(3), chunk_size=chunk_size, overwrite=True) as w:
        for b in range(blocks):
            mag, trk, tgt = _batches(rng, n, 3, t0=T0 + b * 1_000_000_000)
            if ties:  # stamps repeat: equal times across a window's end stay in one window
                mag.log_time_ns = mag.log_time_ns // 50_000_000 * 50_000_000
            w.write_magnetic(mag)
            w.write_trackers(trk)
            w.write_targets(tgt)
    full = read_log(path)
    got, log, windows = _windowed(path, window_s)
    assert windows.windowed
    _concatenated(got, full)
    assert log.recovery == full.recovery and log.recovery.intact
    assert log.metadata == full.metadata == windows.metadata
    assert log.channel_schemas == full.channel_schemas
    if window_s <= 0.3 and chunk_size == 1500 and blocks * n > 100:
        assert len(got) > 2  # more than one window holds rows


def test_time_windows_of_the_sample_logs_and_a_topic_filter(tmp_path: Path) -> None:
    for name in ("clean.mcap", "faulty.mcap"):
        full = read_log(RECORDINGS / name)
        got, log, _ = _windowed(RECORDINGS / name, 2.0)
        assert len(got) > 3
        _concatenated(got, full)
        assert log.recovery == full.recovery
    topics = [TOPIC_MAGNETIC, TOPIC_TRACKER_STATE]
    got, _, _ = _windowed(RECORDINGS / "clean.mcap", 2.0, topics)
    _concatenated(got, read_log(RECORDINGS / "clean.mcap", topics=topics))


def test_a_log_without_its_summary_comes_whole_in_one_window(tmp_path: Path) -> None:
    """A truncated log has no chunk index to say when a window is whole: its rows wait for the
    end, and they and its recovery are read_log's."""
    data = (RECORDINGS / "clean.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    full = read_log(cut)
    got, log, windows = _windowed(cut, 1.0)
    assert not windows.windowed and len(got) == 1 and windows.metadata == {}
    _concatenated(got, full)
    assert log.recovery == full.recovery and not log.recovery.complete
    assert log.metadata == full.metadata


def test_a_damaged_chunk_in_a_windowed_read_is_lost_as_in_the_whole_read(tmp_path: Path) -> None:
    data, _ = _clean()
    c = _chunks(data)[len(_chunks(data)) // 2]
    bad = bytearray(data)
    bad[c.offset + 9 + 60] ^= 0x10  # one bit of the compressed records: fails its CRC
    path = tmp_path / "bitrot.mcap"
    path.write_bytes(bytes(bad))
    full = read_log(path)
    got, log, windows = _windowed(path, 1.0)
    assert windows.windowed and len(got) > 3
    _concatenated(got, full)
    assert log.recovery == full.recovery and log.recovery.bad_chunks == [c.offset]
    assert sum(log.recovery.messages_lost.values()) > 0


def test_a_decompression_bomb_is_refused_in_windows_too(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("JOINT_CALIB_MAX_DECODED_MB", "1")
    with pytest.raises(LogError, match="decodes to more than"):
        read_log(RECORDINGS / "clean.mcap")
    with pytest.raises(LogError, match="decodes to more than"):
        _windowed(RECORDINGS / "clean.mcap", 1.0)
