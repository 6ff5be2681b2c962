"""The rig file: the default loads, and every kind of mistake is one line with exit code 2."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.errors import RigError
from joint_calib.rig import PolygonLimits, default_rig_path, load_rig, points_in_polygon
from tests.helpers import run_cli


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
    with pytest.raises(RigError, match="cannot read rig file"):
        load_rig(tmp_path)  # a folder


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
