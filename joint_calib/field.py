"""The magnetic field of the joint's magnets at its Hall sensors (magpylib, SI units).

Shared by every stage that needs the physics: the simulator (``collect.sim``) and the estimators
that invert or bound it (``train``).

Geometry from the rig (``[[sim.magnets]]``, ``[[sim.sensors]]``): magnets sit in the ball frame,
sensors in the socket frame; both frames coincide at the joint's zero pose and share the ball
centre as origin. A joint orientation ``R(q)`` (rig Euler convention) turns the ball, so each
magnet's pose is rotated about the origin: position ``R·p``, orientation ``R·R_magnet``. The
field is returned in each sensor's own (right-handed) frame, in mT — what the robot's firmware
publishes after it has negated the TLE493D's z axis, so the simulator never negates anything.

One implementation, functional and vectorised as magpylib's core is: a :class:`Geometry` (every
geometry parameter an array: magnet poses and polarisations, sensor poses, per-axis gains and
offsets) and :func:`field_mT`, :func:`field_jacobian` and :func:`magnet_terms`, one call of
``magpylib.core.magnet_cuboid_Bfield`` per block of orientations, vectorised over orientations,
magnets and sensors. It also gives the field's spatial gradient in each magnet's frame (central
differences, see :data:`GRADIENT_STEP_M`), from which the Jacobians with respect to the joint's
orientation and to every geometry parameter follow in closed form. The simulator, the
Cramér–Rao bound and the physics estimator all build a :meth:`Geometry.from_rig` and call it; a
test keeps it equal to magpylib's object interface (magnets on a path of poses, static sensors)
to 1e-9 relative.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from magpylib.core import magnet_cuboid_Bfield
from scipy.spatial.transform import Rotation

from joint_calib.rig import Rig

GRADIENT_STEP_M = 1e-6
"""Central-difference step for the field gradient. The sensors sit ~5–15 mm from the magnets'
surfaces, so the truncation error is ~(1 µm / 5 mm)² ≈ 4e-8 relative, and the rounding error of a
~30 mT field over 2 µm is ~1e-8 T/m against gradients of ~1–10 T/m: both far below any figure
reported (a test checks the gradient against a 10× smaller step and against div B = curl B = 0)."""

CHUNK_READINGS = 4096
"""Orientations per core call: bounds the temporary arrays to a few tens of MB."""


def skew(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` → ``(..., 3, 3)`` with ``skew(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _euler_deg(values: list) -> np.ndarray:
    return Rotation.from_euler("xyz", np.asarray(values, dtype=float), degrees=True).as_matrix()


_NOMINAL = np.empty((0, 3))
"""Stands for a :class:`Geometry`'s gains or offsets left out: the nominal ones (ones, zeros)."""


@dataclass(frozen=True)
class Geometry:
    """The joint's magnets and sensors as arrays, SI units (what the physics estimator fits).

    A reading of sensor ``s`` is ``gain ⊙ (R_sᵀ · B(x_s)) + offset`` (mT), with ``B`` the sum of
    the magnets' fields in the socket frame. Nominal geometry (from a rig) has unit gains and zero
    offsets.
    """

    magnet_position_m: np.ndarray  # (M, 3) ball frame
    magnet_rotation: np.ndarray  # (M, 3, 3) ball frame <- magnet frame
    magnet_dimension_m: np.ndarray  # (M, 3)
    magnet_polarization_T: np.ndarray  # (M, 3) in the magnet's frame
    sensor_position_m: np.ndarray  # (S, 3) socket frame
    sensor_rotation: np.ndarray  # (S, 3, 3) socket frame <- sensor frame
    sensor_gain: np.ndarray = field(default_factory=lambda: _NOMINAL)  # (S, 3)
    sensor_offset_mT: np.ndarray = field(default_factory=lambda: _NOMINAL)  # (S, 3)

    def __post_init__(self) -> None:
        s = len(self.sensor_position_m)
        if self.sensor_gain is _NOMINAL:
            object.__setattr__(self, "sensor_gain", np.ones((s, 3)))
        if self.sensor_offset_mT is _NOMINAL:
            object.__setattr__(self, "sensor_offset_mT", np.zeros((s, 3)))
        for name in self.__dataclass_fields__:
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))

    @property
    def magnet_count(self) -> int:
        return len(self.magnet_position_m)

    @property
    def sensor_count(self) -> int:
        return len(self.sensor_position_m)

    @classmethod
    def from_rig(cls, rig: Rig) -> Geometry:
        """The nominal geometry of a rig's ``[[sim.magnets]]`` and ``[[sim.sensors]]``."""
        if rig.sim is None:
            raise ValueError("the rig has no [sim] table with [[sim.magnets]] and [[sim.sensors]]")
        mags, sens = rig.sim.magnets, rig.sim.sensors
        return cls(
            magnet_position_m=np.array([m.position_m for m in mags]),
            magnet_rotation=_euler_deg([m.orientation_deg for m in mags]),
            magnet_dimension_m=np.array([m.dimension_m for m in mags]),
            magnet_polarization_T=np.array([m.polarization_T for m in mags]),
            sensor_position_m=np.array([s.position_m for s in sens]),
            sensor_rotation=_euler_deg([s.orientation_deg for s in sens]),
        )

    def replace(self, **changes: Any) -> Geometry:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, list]:
        """JSON-able (nested lists), the inverse of :meth:`from_dict`."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Geometry:
        return cls(**{k: np.asarray(d[k], dtype=float) for k in cls.__dataclass_fields__})


@dataclass
class MagnetTerms:
    """Per reading, magnet and sensor: where the sensor is in the magnet's frame and the field
    there. ``N`` readings, ``M`` magnets, ``S`` sensors."""

    y: np.ndarray  # (N, S, 3) sensor positions in the ball frame, m (R^T x_s)
    u: np.ndarray  # (N, M, S, 3) sensor positions in each magnet's frame, m
    b: np.ndarray  # (N, M, S, 3) field in the magnet's frame, mT (nominal polarisation)
    grad: np.ndarray | None  # (N, M, S, 3, 3) d b / d u in the magnet's frame, mT/m


def _core_mT(geom: Geometry, u: np.ndarray) -> np.ndarray:
    """Field in each magnet's frame, mT, at local positions ``u`` ``(..., M, S, 3)``."""
    m, s = geom.magnet_count, geom.sensor_count
    shape = u.shape
    dims = np.broadcast_to(geom.magnet_dimension_m[:, None, :], shape)
    pols = np.broadcast_to(geom.magnet_polarization_T[:, None, :], shape)
    assert shape[-3:] == (m, s, 3)
    b = magnet_cuboid_Bfield(
        observers=u.reshape(-1, 3),
        dimensions=np.ascontiguousarray(dims).reshape(-1, 3),
        polarizations=np.ascontiguousarray(pols).reshape(-1, 3),
    )
    return np.asarray(b, dtype=float).reshape(shape) * 1e3


def magnet_terms(geom: Geometry, joint_rotation: np.ndarray, *, gradient: bool) -> MagnetTerms:
    """Sensor positions in each magnet's frame and the field there, for ``(N, 3, 3)`` rotations."""
    rot = np.asarray(joint_rotation, dtype=float).reshape(-1, 3, 3)
    y = np.einsum("nji,sj->nsi", rot, geom.sensor_position_m)  # R^T x
    # u = R_m^T (y - p_m)
    rel = y[:, None, :, :] - geom.magnet_position_m[None, :, None, :]
    u = np.einsum("mji,nmsj->nmsi", geom.magnet_rotation, rel)
    if not gradient:
        return MagnetTerms(y, u, _core_mT(geom, u), None)
    h = GRADIENT_STEP_M
    steps = np.concatenate([np.zeros((1, 3)), h * np.eye(3), -h * np.eye(3)])  # (7, 3)
    probes = u[None] + steps[:, None, None, None, :]  # (7, N, M, S, 3)
    bp = _core_mT(geom, probes)
    grad = (bp[1:4] - bp[4:7]) / (2 * h)  # (3 [j], N, M, S, 3 [i]) -> d b_i / d u_j
    return MagnetTerms(y, u, bp[0], np.moveaxis(grad, 0, -1))


def _chunks(n: int) -> list[slice]:
    return [slice(a, min(a + CHUNK_READINGS, n)) for a in range(0, max(n, 1), CHUNK_READINGS)]


def socket_field_mT(geom: Geometry, joint_rotation: np.ndarray, terms: MagnetTerms) -> np.ndarray:
    """Each magnet's field in the socket frame ``(N, M, S, 3)`` mT: ``R · R_m · b``."""
    rot = np.asarray(joint_rotation, dtype=float).reshape(-1, 3, 3)
    ball = np.einsum("mij,nmsj->nmsi", geom.magnet_rotation, terms.b)
    return np.einsum("nij,nmsj->nmsi", rot, ball)


def sensor_frame(geom: Geometry, socket_mT: np.ndarray) -> np.ndarray:
    """Socket-frame vectors ``(..., S, 3)`` into each sensor's frame (``R_sᵀ v``), before gains."""
    return np.einsum("sji,...sj->...si", geom.sensor_rotation, socket_mT)


def field_mT(geom: Geometry, joint_rotation: np.ndarray) -> np.ndarray:
    """Readings ``(N, S, 3)`` mT (gains and offsets applied) for rotations ``(N, 3, 3)``."""
    rot = np.asarray(joint_rotation, dtype=float).reshape(-1, 3, 3)
    out = np.empty((len(rot), geom.sensor_count, 3))
    for sl in _chunks(len(rot)):
        terms = magnet_terms(geom, rot[sl], gradient=False)
        total = socket_field_mT(geom, rot[sl], terms).sum(axis=1)
        out[sl] = geom.sensor_gain * sensor_frame(geom, total) + geom.sensor_offset_mT
    return out


def rotation_jacobian(geom: Geometry, joint_rotation: np.ndarray, terms: MagnetTerms) -> np.ndarray:
    """``d reading / d δ`` ``(N, S, 3, 3)`` mT/rad for a body-frame turn ``R → R·exp([δ]×)``.

    The geodesic angle of that turn is ``|δ|``. Per magnet, with ``v = R_m b`` and the gradient
    ``G`` in the magnet's frame, the socket-frame field changes by
    ``R (−[v]× + R_m G R_mᵀ [y]×) δ`` (the magnet turns with the ball; the sensor, seen from the
    ball, turns the other way).
    """
    rot = np.asarray(joint_rotation, dtype=float).reshape(-1, 3, 3)
    if terms.grad is None:
        raise ValueError(
            "rotation_jacobian needs the field's gradient: magnet_terms(gradient=True)"
        )
    rm = geom.magnet_rotation
    v = np.einsum("mij,nmsj->nmsi", rm, terms.b)
    g_ball = np.einsum("mij,nmsjk,mlk->nmsil", rm, terms.grad, rm)  # R_m G R_m^T
    d_ball = (-skew(v) + g_ball @ skew(terms.y)[:, None]).sum(axis=1)  # (N, S, 3, 3)
    d_socket = np.einsum("nij,nsjk->nsik", rot, d_ball)
    d_sensor = np.einsum("sji,nsjk->nsik", geom.sensor_rotation, d_socket)
    return geom.sensor_gain[None, :, :, None] * d_sensor


def field_jacobian(geom: Geometry, joint_rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Readings ``(N, S, 3)`` mT and their Jacobian ``(N, S, 3, 3)`` mT/rad (see
    :func:`rotation_jacobian`) for rotations ``(N, 3, 3)``."""
    rot = np.asarray(joint_rotation, dtype=float).reshape(-1, 3, 3)
    n, s = len(rot), geom.sensor_count
    out = np.empty((n, s, 3))
    jac = np.empty((n, s, 3, 3))
    for sl in _chunks(n):
        terms = magnet_terms(geom, rot[sl], gradient=True)
        total = socket_field_mT(geom, rot[sl], terms).sum(axis=1)
        out[sl] = geom.sensor_gain * sensor_frame(geom, total) + geom.sensor_offset_mT
        jac[sl] = rotation_jacobian(geom, rot[sl], terms)
    return out, jac
