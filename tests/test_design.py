"""``joint-calib design``: the batched bound it searches with is ``bound``'s, its layouts keep the
build constraints, and the figures it reports are what ``bound`` says of the rig it writes.

Every search here is tiny (tens of candidates on a 30° grid): the tests check what the search
returns and reports, not how good it is (that is the closing note's measurement)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from joint_calib.errors import UserError
from joint_calib.field import field_mT
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_matrix
from joint_calib.train import design as d
from joint_calib.train.bound import ReadingNoise, bound_at, limits_grid
from tests.helpers import cli

RIG = load_rig()
NOISE = ReadingNoise.from_rig(RIG)
START = d.Layout.from_rig(RIG)


def tiny(**kw) -> d.DesignOptions:
    base = dict(
        evaluations=40,
        coarse_deg=30.0,
        fine_deg=16.0,
        tolerance=d.Tolerance(search_builds=1, final_builds=2),
    )
    return d.DesignOptions(**(base | kw))


def test_the_batched_bound_is_bounds_for_every_drawn_build() -> None:
    rot = euler_to_matrix(limits_grid(RIG, math.radians(20)), RIG.joint.euler)
    builds = d.draw_builds(d.Tolerance(), 3, 4, 3, seed=1)
    reading, jac = d.batched_field_jacobian(START, builds, rot)
    rms = d.bound_rms_rad(jac, NOISE.sigma_mT)
    for k, geom in enumerate(d.built_geometries(START, builds)):
        np.testing.assert_allclose(reading[k], field_mT(geom, rot), rtol=1e-9, atol=1e-9)
        # forward-difference gradient against field.py's central one
        np.testing.assert_allclose(rms[k], bound_at(geom, rot, NOISE).rms_rad, rtol=2e-3)
    assert not np.allclose(rms[0], rms[1])  # a drawn build is another joint


def test_box_gap_tells_overlap_from_clearance() -> None:
    eye, h = np.eye(3), np.full(3, 0.005)
    z = np.zeros(3)
    assert d.box_gap_m(z, eye, h, np.array([0.011, 0, 0]), eye, h) == pytest.approx(0.001)
    assert d.box_gap_m(z, eye, h, np.array([0.009, 0, 0]), eye, h) < 0
    turned = d._rot(np.array([0.0, 0.0, 45.0]))
    # a cube turned 45° reaches 5√2 mm along x: 11 mm apart they overlap, 12.1 mm they do not
    assert d.box_gap_m(z, eye, h, np.array([0.011, 0, 0]), turned, h) < 0
    assert d.box_gap_m(z, eye, h, np.array([0.0121, 0, 0]), turned, h) > 0


def test_the_start_layout_keeps_the_default_constraints() -> None:
    assert not any(d.geometric_violations(START, d.Constraints()).values())
    bad = d.Layout.from_rig(RIG)
    bad.magnet_position_m[1] = bad.magnet_position_m[0] + [0.004, 0, 0]
    v = d.geometric_violations(bad, d.Constraints())
    assert v["overlap_m"] > 0 and v["spacing_m"] > 0


def test_a_vector_decodes_to_the_layout_it_encodes() -> None:
    for move in (False, True):
        space = d.Space(START, move, 0.02)
        again = space.decode(space.encode(START))
        np.testing.assert_allclose(again.magnet_position_m, START.magnet_position_m, atol=1e-12)
        np.testing.assert_allclose(
            d._rot(again.magnet_euler_deg), d._rot(START.magnet_euler_deg), atol=1e-9
        )
        np.testing.assert_allclose(again.sensor_position_m, START.sensor_position_m, atol=1e-9)
        np.testing.assert_allclose(
            d._rot(again.sensor_euler_deg), d._rot(START.sensor_euler_deg), atol=1e-9
        )


def _fine_fields(rig, layout: d.Layout, opts: d.DesignOptions) -> tuple[float, float]:
    """Largest |axis| and smallest |B| over the fine grid and the final drawn builds."""
    rot = euler_to_matrix(limits_grid(rig, math.radians(opts.fine_deg)), rig.joint.euler)
    builds = d.draw_builds(opts.tolerance, layout.magnet_count, 4, opts.tolerance.final_builds, 7)
    peak, low = 0.0, math.inf
    for g in d.built_geometries(layout, builds):
        f = field_mT(g, rot)
        peak, low = (
            max(peak, float(np.abs(f).max())),
            min(low, float(np.linalg.norm(f, axis=-1).min())),
        )
    return peak, low


@settings(
    max_examples=6,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    seed=st.integers(0, 10_000),
    range_mT=st.floats(60.0, 200.0),
    spacing_mm=st.floats(0.0, 22.0),
    clearance_mm=st.floats(0.0, 2.0),
    move=st.booleans(),
)
def test_the_search_never_returns_an_overlapping_or_saturating_layout(
    tmp_path_factory, seed: int, range_mT: float, spacing_mm: float, clearance_mm: float, move: bool
) -> None:
    c = d.Constraints(
        clearance_m=clearance_mm * 1e-3, spacing_m=spacing_mm * 1e-3, range_mT=range_mT
    )
    opts = tiny(seed=seed, move_sensors=move, constraints=c)
    out = tmp_path_factory.mktemp("design") / "found.toml"
    try:
        result = d.design(None, opts, out=out)
    except UserError as err:  # nothing found that keeps the constraints: said, nothing written
        assert "no layout found" in str(err) and not out.exists()
        return
    written = load_rig(out)
    layout = d.Layout.from_rig(written)
    assert not any(d.geometric_violations(layout, c).values())
    # every magnet pair by the separating-axis test, without the clearance: no overlap at all
    rot, half = d._rot(layout.magnet_euler_deg), layout.magnet_dimension_m / 2
    pos = layout.magnet_position_m
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            assert d.box_gap_m(pos[i], rot[i], half[i], pos[j], rot[j], half[j]) >= 0
    peak, low = result.found_score.max_field_mT, result.found_score.min_field_mT
    assert peak <= range_mT and low >= c.floor_mT
    # and independently of the search's own bookkeeping: the nominal joint on the fine grid
    q = limits_grid(written, math.radians(opts.fine_deg))
    f = field_mT(layout.geometry(), euler_to_matrix(q, written.joint.euler))
    assert np.abs(f).max() <= range_mT and np.linalg.norm(f, axis=-1).min() >= c.floor_mT


def test_the_figure_reported_is_bound_of_the_written_rig(capsys, tmp_path) -> None:
    out = tmp_path / "found.toml"
    args = ["--evaluations", "40", "--coarse-deg", "30", "--grid-deg", "8", "--builds", "1"]
    r = cli(capsys, "design", *args, "--final-builds", "2", "--json", "-o", out)
    assert r.code == 0, r.err
    found = json.loads(r.out)["found"]["nominal"]
    b = cli(capsys, "bound", "--rig", out, "--grid-deg", "8", "--json")
    assert b.code == 0, b.err
    lim = json.loads(b.out)["limits"]
    assert found["p95"] == lim["p95_deg"] and found["median"] == lim["median_deg"]
    assert found["worst"] == lim["max_deg"] and found["bad-share"] == lim["bad_fraction"]
    assert "generation" in r.err or "polished" in r.err  # progress with the best so far
    # the written rig is an ordinary rig: every other key as the start's
    assert load_rig(out).limits == RIG.limits and load_rig(out).magnetic == RIG.magnetic


def test_the_same_seed_finds_the_same_layout(tmp_path) -> None:
    a = d.design(None, tiny(seed=3), out=tmp_path / "a.toml")
    b = d.design(None, tiny(seed=3), out=tmp_path / "b.toml")
    assert (tmp_path / "a.toml").read_text() == (tmp_path / "b.toml").read_text()
    assert a.found_score.tolerance == b.found_score.tolerance


def test_the_table_compares_start_and_found(capsys, tmp_path) -> None:
    out = tmp_path / "found.toml"
    args = ["--evaluations", "30", "--coarse-deg", "30", "--grid-deg", "16", "--builds", "1"]
    r = cli(capsys, "design", *args, "--final-builds", "2", "--magnets", "2-3", "-o", out)
    assert r.code == 0, r.err
    for word in ("median", "p95", "worst", "bad share", "start (tol.)", "found (tol.)"):
        assert word in r.out
    assert "2 magnets:" in r.err and "3 magnets:" in r.err  # both counts searched


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--tol-remanence", "1.5"], "--tol-remanence"),
        (["--evaluations", "0"], "--evaluations"),
        (["--ball-radius-mm", "-1"], "--ball-radius-mm"),
        (["--rig", "recordings/no-such.toml"], "no such rig file"),
    ],
)
def test_bad_input_is_one_line(capsys, tmp_path, args: list[str], words: str) -> None:
    r = cli(capsys, "design", *args, "-o", tmp_path / "x.toml")
    assert r.code == 2 and words in r.error_line


def test_a_non_toml_output_is_refused(capsys, tmp_path) -> None:
    r = cli(capsys, "design", "-o", tmp_path / "x.json")
    assert r.code == 2 and ".toml" in r.error_line


def test_viz_draws_a_rigs_layout_and_its_bound_map(capsys, tmp_path) -> None:
    from joint_calib.field import Geometry
    from joint_calib.train.bound import bound_map
    from joint_calib.viz.design_view import OUTSIDE, band_images, colour

    bmap = bound_map(RIG, Geometry.from_rig(RIG), NOISE, math.radians(8))
    bands, top = band_images(RIG, bmap)
    assert top == pytest.approx(np.degrees(bmap.bound.rms_rad).max())
    pixels = np.concatenate([img.reshape(-1, 3) for img, _ in bands])
    assert (pixels == colour(np.array(top), top)).all(axis=1).any()  # the worst cell is drawn
    assert (pixels == OUTSIDE).all(axis=1).any()  # the polygon leaves cells outside the limits
    lo, hi = bands[0][1][0], bands[-1][1][1]
    assert (lo, hi) == pytest.approx(tuple(RIG.limits.bounds()[2]))  # bands cover q2's range
    out = tmp_path / "layout.rrd"
    r = cli(capsys, "viz", "joint_calib/rigs/sim-shoulder-left.toml", "-o", out)
    assert r.code == 0, r.err
    assert out.stat().st_size > 10_000
