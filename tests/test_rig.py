"""The rig file: the default loads, and every kind of mistake is one line with exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.errors import RigError
from joint_calib.rig import PolygonLimits, default_rig_path, load_rig, points_in_polygon
from tests.helpers import cli, run_cli


def _default() -> dict:
    return tomllib.loads(default_rig_path().read_text())


def test_default_rig_is_the_papers_left_shoulder() -> None:
    rig = load_rig()
    assert rig.joint.name == "shoulder_left"
    assert rig.joint.euler == "xyz"
    assert (rig.magnetic.rate_hz, rig.trackers.rate_hz, rig.trajectory.target_rate_hz) == (
        65.0,
        90.0,
        50.0,
    )
    assert rig.limits.kind == "polygon"
    assert len(rig.sim.magnets) == 3 and len(rig.sim.sensors) == 4
    # magnets on a 12.5 mm circle (facts file)
    radii = [np.hypot(*m.position_m[:2]) for m in rig.sim.magnets]
    np.testing.assert_allclose(radii, 0.0125, atol=1e-4)


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _mutations() -> list[tuple[str, callable, str]]:
    def unknown_key(d):
        d["trackers"]["rate_hzz"] = 90

    def wrong_type(d):
        d["magnetic"]["rate_hz"] = "fast"

    def min_gt_max(d):
        d["limits"]["q2"] = [0.5, -0.5]

    def short_polygon(d):
        d["limits"]["q0q1"] = [[0.0, 0.0], [1.0, 0.0]]

    def zero_rate(d):
        d["trackers"]["rate_hz"] = 0

    def negative_rate(d):
        d["trajectory"]["target_rate_hz"] = -5.0

    def box_min_gt_max(d):
        d["limits"] = {"kind": "box", "q0": [1.0, 0.0], "q1": [-1, 1], "q2": [-1, 1]}

    def nan_rate(d):
        d["magnetic"]["rate_hz"] = float("nan")  # TOML has nan and inf literals

    def inf_limit(d):
        d["limits"]["q2"] = [float("-inf"), 0.0]

    def rate_beyond_hardware(d):
        d["magnetic"]["rate_hz"] = 65000.0  # a typo for 65: would run the recorder out of memory

    def negative_dwell(d):
        d["trajectory"]["dwell"] = [-1.0, 0.5]

    def flat_magnet(d):
        d["sim"]["magnets"][0]["dimension_m"] = [0.01, 0.0, 0.01]

    def negative_sensor_id(d):
        d["magnetic"]["sensor_ids"] = [-1, 1, 2, 3]

    def sliver_polygon(d):  # an L of thin arms: almost none of its bounding box is inside
        d["limits"]["q0q1"] = [[0, 0], [6, 0], [6, 0.01], [0.01, 0.01], [0.01, 6], [0, 6]]

    def sensor_count_mismatch(d):
        d["magnetic"]["sensor_ids"] = [0, 1, 2]  # the [[sim.sensors]] table still has four

    return [
        ("unknown key", unknown_key, "trackers.rate_hzz"),
        ("wrong type", wrong_type, "magnetic.rate_hz"),
        ("min > max", min_gt_max, "limits.q2"),
        ("polygon < 3 points", short_polygon, "limits.q0q1"),
        ("rate = 0", zero_rate, "trackers.rate_hz"),
        ("rate < 0", negative_rate, "trajectory.target_rate_hz"),
        ("box min > max", box_min_gt_max, "limits.q0"),
        ("nan", nan_rate, "magnetic.rate_hz"),
        ("inf", inf_limit, "limits.q2"),
        ("rate beyond hardware", rate_beyond_hardware, "magnetic.rate_hz"),
        ("negative dwell", negative_dwell, "trajectory.dwell"),
        ("zero magnet size", flat_magnet, "sim.magnets[0].dimension_m"),
        ("negative sensor id", negative_sensor_id, "magnetic.sensor_ids[0]"),
        ("sensor count mismatch", sensor_count_mismatch, "magnetic.sensor_ids"),
        ("sliver polygon", sliver_polygon, "limits.q0q1"),
    ]


@pytest.mark.parametrize(("kind", "mutate", "key"), _mutations(), ids=[m[0] for m in _mutations()])
def test_bad_rig_is_rejected_with_one_line(tmp_path: Path, kind: str, mutate, key: str) -> None:
    data = _default()
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(RigError) as err:
        load_rig(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(path) in msg and key in msg, msg


def test_bad_rig_exit_code_2_from_the_cli(tmp_path: Path) -> None:
    data = _default()
    data["limits"]["q2"] = [0.5, -0.5]
    path = _write(tmp_path, data)
    res = run_cli(
        "collect", "--rig", path, "--duration", "1", "--speed", "max", "-o", tmp_path / "x.mcap"
    )
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "limits.q2" in lines[0] and "min" in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_missing_and_non_toml_rig(tmp_path: Path) -> None:
    with pytest.raises(RigError, match="no such rig file"):
        load_rig(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[joint\nname=")
    with pytest.raises(RigError, match="not valid TOML"):
        load_rig(bad)
    binary = tmp_path / "session.mcap"  # a log passed as --rig by mistake
    binary.write_bytes(b"\x89MCAP0\r\n\x00\xff")
    with pytest.raises(RigError, match="not a text file") as err:
        load_rig(binary)
    assert "\n" not in str(err.value)
    with pytest.raises(RigError, match="is a directory"):
        load_rig(tmp_path)  # a folder


def test_only_regular_files_are_read_and_deep_nesting_is_one_line(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # reading it would wait forever for a writer
    zero = tmp_path / "zero.toml"
    zero.symlink_to("/dev/zero")  # reading it would never end
    for path in (fifo, zero):
        with pytest.raises(RigError, match="not a regular file"):
            load_rig(path)
    deep = tmp_path / "deep.toml"
    deep.write_text(default_rig_path().read_text() + "\nx = " + "[" * 500 + "]" * 500 + "\n")
    with pytest.raises(RigError) as err:
        load_rig(deep)
    assert "\n" not in str(err.value) and "nested" in str(err.value)


# Rigs that `joint-calib rig` once called valid and `collect` crashed on: each is refused by
# name, in the units the key is in.
def _set(path: str, value):
    def mutate(d):
        node = d
        *parents, last = path.split(".")
        for key in parents:
            node = node[int(key)] if key.isdigit() else node[key]
        node[last] = value

    return mutate


SIMULATOR_CRASHES = [
    ("sim.clock.magnetic_offset_s", 1e18),
    ("sim.clock.magnetic_offset_s", -1e300),
    ("sim.clock.magnetic_transport_delay_s", 1e9),
    ("sim.robot.delay_s", 1e18),
    ("sim.robot.lag_s", 1e300),
    ("sim.trackers.latency_s", 1e18),
    ("sim.trackers.torso_sway_period_s", 1e-320),
    ("sim.robot.error_period_s", 1e-320),
    ("sim.trackers.orientation_noise_deg", 1e300),
    ("sim.trackers.torso_sway_deg", 1e300),
    ("sim.trackers.dropout_rate_hz", 1e6),
    ("sim.magnetic.faults.spike_rate_hz", 1e18),
    ("trajectory.coverage_candidates", 10**9),
    ("trajectory.max_speed", 1e-9),
    ("trajectory.max_speed", 1e308),
    ("trajectory.target_rate_hz", 1e-320),
    ("magnetic.rate_hz", 1e-320),
    ("magnetic.lsb_mT", 1e300),
    ("robot.max_speed", 1e308),
    ("limits.q2", [-1e308, 1e308]),
    ("limits.q0q1", [[-1e308, -1e308], [1e308, -1e308], [0.0, 1e308]]),
    ("sim.magnets.0.position_m", [1e300, 0.0, 0.0]),
    ("sim.magnets.0.polarization_T", [0.0, 0.0, 1e300]),
]


@pytest.mark.parametrize(
    ("key", "value"), SIMULATOR_CRASHES, ids=[f"{k}={v}" for k, v in SIMULATOR_CRASHES]
)
def test_what_the_simulator_cannot_run_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture, key: str, value
) -> None:
    data = _default()
    _set(key, value)(data)
    path = _write(tmp_path, data)
    named = key.split(".0.")[0]
    rig = cli(capsys, "rig", path)
    collect = cli(
        capsys, "collect", "--rig", path, "--speed", "max", "--duration", "2", "--quiet",
        "-o", tmp_path / "x.mcap",
    )  # fmt: skip
    for r in (rig, collect):
        assert r.code == 2
        assert named in r.error_line and str(path) in r.error_line, r.error_line
    assert not (tmp_path / "x.mcap").exists()


def test_the_box_limits_and_speeds_a_sink_enforces_are_bounded(tmp_path: Path) -> None:
    data = _default()
    data["limits"] = {"kind": "box", "q0": [-1000.0, 1.0], "q1": [-1, 1], "q2": [-1, 1]}
    with pytest.raises(RigError, match=r"limits\.q0: .*full turn"):
        load_rig(_write(tmp_path, data))
    data = _default()
    data["robot"]["max_speed"] = float("inf")
    with pytest.raises(RigError, match="robot.max_speed"):
        load_rig(_write(tmp_path, data))


def test_hardware_tables_are_validated_by_their_backends(tmp_path, capsys) -> None:
    rig_file = Path("joint_calib/rigs/robot-shoulder-left.toml")
    data = tomllib.loads(rig_file.read_text())
    data["magnetic"]["i2c"]["sensors"][1]["channel"] = 6  # a TCA9546A has channels 0..3
    path = _write(tmp_path, data)
    load_rig(path)  # the rig alone does not read [magnetic.i2c] ...
    r = cli(capsys, "rig", path)  # ... its backend does, wherever the rig is checked
    assert r.code == 2
    assert "magnetic.i2c.sensors[1].channel 6: a tca9546a has channels 0..3" in r.error_line
    data = tomllib.loads(rig_file.read_text())
    data["robot"]["rosbridge"]["prot"] = 9090
    r = cli(capsys, "rig", _write(tmp_path, data))
    assert r.code == 2 and "robot.rosbridge.prot: unknown key" in r.error_line
    data = tomllib.loads(rig_file.read_text())
    data["magnetic"]["i2c"]["rate_hz"] = 100.0  # belongs in [magnetic]
    r = cli(capsys, "rig", _write(tmp_path, data))
    assert r.code == 2 and "magnetic.i2c.rate_hz: unknown key; it belongs in [magnetic]" in (
        r.error_line
    )
    # a table the rig does not use is checked too: flipping the source must not reveal typos
    data = tomllib.loads(rig_file.read_text())
    data["magnetic"]["source"] = "sim"
    data["sim"] = _default()["sim"]
    data["trackers"]["source"] = data["robot"]["sink"] = "sim"
    data["magnetic"]["i2c"]["switch"] = "tca9999"
    r = cli(capsys, "rig", _write(tmp_path, data))
    assert r.code == 2 and "magnetic.i2c.switch" in r.error_line


def test_loading_a_rig_never_imports_the_hardware_layer() -> None:
    code = (
        "import sys; from joint_calib.rig import load_rig; "
        "load_rig('joint_calib/rigs/robot-shoulder-left.toml'); "
        "print(sorted(m for m in sys.modules if m.startswith('joint_calib.collect')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


SHIPPED = sorted(Path("joint_calib/rigs").glob("*.toml")) + [Path("recordings/rigs/faulty.toml")]


def _keys(model, data, prefix=""):
    """Every key of ``data`` (a rig as JSON) and every unset optional key of ``model``, as
    (dotted path, what its line in the printed file starts with)."""
    from joint_calib.rig_toml import _is_list_of_models, _limits_model, _model_of

    for key, info in model.model_fields.items():
        sub = _model_of(info.annotation)
        value = data.get(key)
        path = f"{prefix}{key}"
        if value is None:
            if path in ("magnetic.i2c", "magnetic.rosbridge", "robot.rosbridge"):
                yield path, f"# [{path}]"  # a hardware table: its backend documents it
            elif not info.is_required():
                yield path, f"# [{key}] (optional" if not prefix else f"# {key} (optional"
        elif _is_list_of_models(info.annotation):
            for item in value:
                yield from _keys(sub, item, path + ".")
        elif isinstance(value, dict) and path in ("magnetic.i2c", "magnetic.rosbridge"):
            yield path, f"[{path}]"
        elif isinstance(value, dict) and path == "robot.rosbridge":
            yield path, f"[{path}]"
        elif isinstance(value, dict) and sub is not None and sub.__name__ != "Range":
            sub = _limits_model(value) if key == "limits" else sub
            yield from _keys(sub, value, path + ".")
        else:
            yield path, f"{key} ="


@pytest.mark.parametrize("rig_file", [None, *SHIPPED], ids=lambda p: p.name if p else "default")
def test_rig_prints_a_valid_rig_with_every_key(tmp_path, capsys, rig_file) -> None:
    from joint_calib.rig import Rig

    args = [rig_file] if rig_file else []
    printed = cli(capsys, "rig", *args)
    assert printed.code == 0
    as_json = json.loads(cli(capsys, "rig", *args, "--json").out)
    again = tmp_path / "printed.toml"
    again.write_text(printed.out)
    # the printed file is itself a rig that `joint-calib rig` accepts, and the same rig
    assert json.loads(cli(capsys, "rig", again, "--json").out) == as_json
    # every key of every table present is printed (an unset optional one as a comment)
    lines = printed.out.splitlines()
    for path, start in _keys(Rig, as_json):
        assert any(ln.startswith(start) for ln in lines), f"{path} missing"
    for where in ("magnetic.i2c", "magnetic.rosbridge", "robot.rosbridge"):
        section, table = where.split(".")
        value = as_json.get(section, {}).get(table)
        for key, item in (value or {}).items():
            start = (
                f"[[{where}.{key}]]"
                if isinstance(item, list) and item and isinstance(item[0], dict)
                else f"{key} ="
            )
            assert any(ln.startswith(start) for ln in lines), (where, key)
    assert all(len(ln) <= 100 for ln in lines)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=1, max_size=50),
    st.floats(0.2, 1.5),
)
def test_polygon_contains_matches_convex_hull_test(points, radius) -> None:
    # A regular polygon is convex: inside ⟺ on the inner side of every edge.
    n = 7
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poly = np.c_[radius * np.cos(ang), radius * np.sin(ang)]
    pts = np.asarray(points)
    edges = np.roll(poly, -1, axis=0) - poly
    cross = edges[None, :, 0] * (pts[:, None, 1] - poly[None, :, 1]) - edges[None, :, 1] * (
        pts[:, None, 0] - poly[None, :, 0]
    )
    inside = np.all(cross > 1e-9, axis=1)
    outside = np.any(cross < -1e-9, axis=1)
    got = points_in_polygon(pts, poly)
    assert np.all(got[inside]) and not np.any(got[outside])
    lim = PolygonLimits(q0q1=[tuple(p) for p in poly], q2={"min": -1, "max": 1})
    q = np.c_[pts, np.zeros(len(pts))]
    assert np.all(lim.contains(q)[inside])
