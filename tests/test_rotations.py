"""Rotation maths (numpy, torch, the streaming fast path) against scipy.spatial.transform."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from joint_calib import rotations as rot
from joint_calib.train import fast
from joint_calib.train import rotations_torch as rt

SEQS = ["xyz", "zyx", "XYZ", "ZYX", "yzx"]
finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 0.2)
six_vectors = arrays(np.float64, (6,), elements=st.floats(-5, 5, allow_nan=False, width=64)).filter(
    lambda v: (
        np.linalg.norm(v[:3]) > 0.1
        and np.linalg.norm(np.cross(v[:3], v[3:])) > 0.1 * np.linalg.norm(v[:3])
    )
)


def _rotation(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(q / np.linalg.norm(q))


def assert_same_quat(got: np.ndarray, expected: np.ndarray) -> None:
    """Same rotation, canonical sign (w >= 0; at w = 0 either sign is canonical)."""
    assert got[3] >= -1e-12
    sign = 1.0 if np.dot(got, expected) >= 0 else -1.0
    np.testing.assert_allclose(got, sign * expected, atol=1e-10)
    assert abs(np.dot(got, expected)) == pytest.approx(1.0, abs=1e-10)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_6d_layout_is_first_two_columns_and_round_trips(q):
    m = _rotation(q).as_matrix()
    six = rot.matrix_to_6d(m)
    np.testing.assert_allclose(six, [m[0, 0], m[1, 0], m[2, 0], m[0, 1], m[1, 1], m[2, 1]])
    np.testing.assert_allclose(rot.sixd_to_matrix(six), m, atol=1e-12)
    t = torch.from_numpy(m)
    np.testing.assert_allclose(rt.matrix_to_sixd(t).numpy(), six)
    np.testing.assert_allclose(rt.sixd_to_matrix(torch.from_numpy(six)).numpy(), m, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(six_vectors)
def test_gram_schmidt_gives_a_rotation_and_all_versions_agree(v):
    m = rot.sixd_to_matrix(v)
    np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-9)
    assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-9)
    # first column is the normalised first 3-vector; the second lies in the span of both inputs
    np.testing.assert_allclose(m[:, 0], v[:3] / np.linalg.norm(v[:3]), atol=1e-12)
    assert abs(np.dot(m[:, 2], v[3:])) < 1e-9 * max(1.0, np.linalg.norm(v[3:]))
    np.testing.assert_allclose(rt.sixd_to_matrix(torch.from_numpy(v)).numpy(), m, atol=1e-10)
    np.testing.assert_allclose(rot.sixd_to_matrix_single(v), m, atol=1e-12)
    np.testing.assert_allclose(rot.sixd_to_matrix(v[None])[0], m, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_matrix_quat_conversions_match_scipy(q):
    r = _rotation(q)
    m = r.as_matrix()
    expected = r.as_quat()
    assert_same_quat(rot.matrix_to_quat(m), expected)
    assert_same_quat(fast.matrix_to_quat_xyzw(m), expected)
    assert_same_quat(rot.sixd_to_quat(rot.matrix_to_6d(m)), expected)
    np.testing.assert_allclose(rot.quat_to_matrix(q / np.linalg.norm(q)), m, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (3,), elements=st.floats(-1.4, 1.4, allow_nan=False, width=64)),
    st.sampled_from(SEQS),
)
def test_euler_round_trip_matches_scipy(q, seq):
    m = rot.euler_to_matrix(q, seq)
    np.testing.assert_allclose(m, Rotation.from_euler(seq, q).as_matrix(), atol=1e-12)
    # |middle angle| < π/2 keeps clear of gimbal lock, so the angles themselves come back
    np.testing.assert_allclose(rot.matrix_to_euler(m, seq), q, atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(quats)
def test_fast_xyz_euler_matches_scipy_and_the_robot_formula(q):
    m = _rotation(q).as_matrix()
    got = fast.matrix_to_euler_xyz(m)
    # whatever the pose (gimbal lock included), the angles rebuild the same rotation
    np.testing.assert_allclose(rot.euler_to_matrix(got, "xyz"), m, atol=1e-7)
    if abs(m[2, 0]) < 0.999:  # away from gimbal lock the decomposition is unique
        diff = rot.wrap_angle(got - Rotation.from_matrix(m).as_euler("xyz"))  # ±π are one angle
        np.testing.assert_allclose(diff, 0.0, atol=1e-9)


def test_robot_convention_is_rz_ry_rx():
    # the robot's "xyz" (extrinsic x, then y, then z) is R = Rz(q2)·Ry(q1)·Rx(q0)
    q = np.array([0.3, -0.7, 1.1])
    rz = Rotation.from_euler("z", q[2]).as_matrix()
    ry = Rotation.from_euler("y", q[1]).as_matrix()
    rx = Rotation.from_euler("x", q[0]).as_matrix()
    np.testing.assert_allclose(rot.euler_to_matrix(q, "xyz"), rz @ ry @ rx, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(quats, quats)
def test_geodesic_angle_matches_scipy(a, b):
    ra, rb = _rotation(a), _rotation(b)
    expected = (ra.inv() * rb).magnitude()
    got = rot.geodesic_angle_matrix(ra.as_matrix(), rb.as_matrix())
    assert got == pytest.approx(expected, abs=1e-6)
    t = rt.geodesic_angle(torch.from_numpy(ra.as_matrix()), torch.from_numpy(rb.as_matrix()))
    assert float(t) == pytest.approx(expected, abs=1e-6)
    # the training loss is the chordal distance 4(1 - cos θ)
    chord = rt.chordal_loss(torch.from_numpy(ra.as_matrix()), torch.from_numpy(rb.as_matrix()))
    assert float(chord) == pytest.approx(4 * (1 - np.cos(expected)), abs=1e-9)


@given(st.floats(-50, 50, allow_nan=False))
def test_wrap_angle(x):
    w = rot.wrap_angle(x)
    assert -np.pi <= w < np.pi
    assert np.cos(w) == pytest.approx(np.cos(x), abs=1e-9) and np.sin(w) == pytest.approx(
        np.sin(x), abs=1e-9
    )


def test_torch_gram_schmidt_has_gradients():
    six = torch.randn(8, 6, dtype=torch.float64, requires_grad=True)
    target = torch.from_numpy(Rotation.random(8, random_state=1).as_matrix())
    rt.chordal_loss(rt.sixd_to_matrix(six), target).sum().backward()
    assert torch.isfinite(six.grad).all() and six.grad.abs().sum() > 0


# ---- the 6D map is total: no input gives a non-rotation ---------------------------------------

any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 5e-324, 1e300, -1e300, 1e308, np.nan, np.inf]),
)
any_six = arrays(np.float64, (6,), elements=any_float)


@st.composite
def degenerate_six(draw):
    """Zero, parallel, NaN or huge columns: what an untrained or diverging head can output."""
    a1 = draw(arrays(np.float64, (3,), elements=st.floats(-1e3, 1e3, width=64)))
    kind = draw(st.sampled_from(["zero1", "zero2", "parallel", "antiparallel", "nan", "huge"]))
    scale = draw(st.floats(1e-12, 1e12))
    if kind == "zero1":
        return np.r_[np.zeros(3), a1]
    if kind == "zero2":
        return np.r_[a1, np.zeros(3)]
    if kind in ("parallel", "antiparallel"):
        return np.r_[a1, (scale if kind == "parallel" else -scale) * a1]
    if kind == "nan":
        v = np.r_[a1, a1[::-1]]
        v[draw(st.integers(0, 5))] = np.nan
        return v
    return np.r_[a1, a1[::-1]] * 1e305


def assert_rotation(m: np.ndarray, atol: float = 1e-9) -> None:
    assert m.shape == (3, 3) and np.isfinite(m).all()
    np.testing.assert_allclose(m.T @ m, np.eye(3), atol=atol)
    assert np.linalg.det(m) == pytest.approx(1.0, abs=atol)


@pytest.mark.filterwarnings("ignore:Gimbal lock")  # a fallback axis may sit at ±90°: still valid
@settings(max_examples=300, deadline=None)
@given(st.one_of(any_six, degenerate_six()))
def test_every_6d_input_gives_a_rotation_in_all_three_versions(v):
    m = rot.sixd_to_matrix(v)
    assert_rotation(m)
    assert_rotation(rot.sixd_to_matrix_single(v))
    np.testing.assert_allclose(rot.sixd_to_matrix_single(v), m, atol=1e-9)
    t = rt.sixd_to_matrix(torch.from_numpy(v)).numpy()
    assert_rotation(t)
    np.testing.assert_allclose(t, m, atol=1e-9)
    # and everything downstream of it takes it (the DVBF crash was matrix_to_euler on a det-0 R)
    assert np.isfinite(rot.matrix_to_euler(m, "xyz")).all()
    assert np.isfinite(rot.matrix_to_quat(m)).all()
    assert np.isfinite(fast.matrix_to_euler_xyz(m)).all()


@settings(max_examples=100, deadline=None)
@given(
    arrays(np.float64, (3,), elements=st.floats(-10, 10, width=64)).filter(
        lambda a: np.linalg.norm(a) > 1e-3
    ),
    st.floats(-1e6, 1e6).filter(lambda c: c != 0),
)
def test_parallel_columns_keep_the_first_direction(a1, c):
    m = rot.sixd_to_matrix(np.r_[a1, c * a1])
    assert_rotation(m)
    np.testing.assert_allclose(m[:, 0], a1 / np.linalg.norm(a1), atol=1e-12)


def test_a_batch_of_degenerate_outputs_is_a_batch_of_rotations_in_float32_torch():
    six = torch.tensor(
        [[0.0] * 6, [1.0, 2, 3, 2, 4, 6], [float("nan")] * 6, [3e38, 0, 0, 0, 3e38, 0]],
        dtype=torch.float32,
        requires_grad=True,
    )
    m = rt.sixd_to_matrix(six)
    eye = torch.eye(3).expand(4, 3, 3)
    torch.testing.assert_close(m.transpose(-1, -2) @ m, eye, atol=1e-5, rtol=0)
    rt.chordal_loss(m, eye).sum().backward()
    assert torch.isfinite(six.grad).all()  # a degenerate row never poisons the optimiser


quat_batches = (
    st.integers(1, 40)
    .flatmap(
        lambda n: arrays(np.float64, (n, 4), elements=st.floats(-10, 10, allow_nan=False, width=64))
    )
    .filter(lambda q: (np.linalg.norm(q, axis=1) > 1e-3).all())
)


@settings(max_examples=80, deadline=None)
@given(quat_batches, quat_batches, quats)
def test_compose_quat_is_scipys_composition_to_the_last_bit(p, q, single):
    """The simulator's data depend on it: same arithmetic, same order, same bits."""
    n = min(len(p), len(q))
    a, b, s = Rotation.from_quat(p[:n]), Rotation.from_quat(q[:n]), Rotation.from_quat(single)
    for x, y in ((a, b), (a, s), (s, a), (s, s)):
        got = rot.compose_quat(x.as_quat(), y.as_quat())
        np.testing.assert_array_equal(got, (x * y).as_quat())
    # one rotation against many along a leading axis, as the field composes each magnet
    got = rot.compose_quat(a.as_quat()[None], np.stack([s.as_quat(), s.inv().as_quat()])[:, None])
    np.testing.assert_array_equal(got[0], (a * s).as_quat())
    np.testing.assert_array_equal(got[1], (a * s.inv()).as_quat())


@settings(max_examples=40, deadline=None)
@given(quat_batches)
def test_rotation_of_quat_keeps_the_quaternions_bit_for_bit(p):
    unit = rot.compose_quat(Rotation.from_quat(p).as_quat(), np.array([0.0, 0.0, 0.0, 1.0]))
    held = rot.rotation_of_quat(unit)
    np.testing.assert_array_equal(held.as_quat(), unit)
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(held.apply(v), Rotation.from_quat(unit).apply(v), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(quat_batches, quat_batches, quats)
def test_compose_of_rotations_is_scipys_product_to_the_last_bit(p, q, single):
    """Calibration composes through it: its datasets must not move by a bit."""
    n = min(len(p), len(q))
    a, b, s = Rotation.from_quat(p[:n]), Rotation.from_quat(q[:n]), Rotation.from_quat(single)
    for parts in ((a, b), (s.inv(), a, s.inv()), (a.inv(), b), (s, s), (s, a, b.inv())):
        want = parts[0]
        for r in parts[1:]:
            want = want * r
        got = rot.compose(*parts)
        np.testing.assert_array_equal(got.as_quat(), want.as_quat())
        assert got.single == want.single
