"""Search a magnet (and sensor) layout for the smallest Cramér–Rao bound that survives a build.

``joint-calib bound`` says what a layout allows; this module searches for the layout to build.
A candidate is the magnets' centres and Euler angles in the ball (and, on request, the sensors'
places on the socket); its figure is one statistic (p95 by default) of the one-reading bound of
:mod:`joint_calib.train.bound` over the joint's limits, *averaged over a Monte Carlo of builds*
(each magnet and sensor off by up to ± a position, ± an angle, each magnet's remanence off by up
to ± a fraction). The draws are made once per search and reused for every candidate (common
random numbers), so the objective is a deterministic, smooth function of the layout and two
candidates are compared on the same builds.

Constraints a build needs are checked on every candidate and penalised (a candidate that breaks
one always scores worse than one that does not): every magnet inside the ball with a clearance,
no two magnets overlapping (oriented boxes, separating-axis test, clearance included) and their
centres at least a spacing apart, sensors outside the ball and apart, and at every pose and
every drawn build each sensor axis' field inside the sensor's range (no saturation) and each
sensor's field magnitude above a floor.

Speed: during the search the bound is evaluated on a coarse pose grid with a batched field
Jacobian (all drawn builds in one magpylib call; the field's spatial gradient by forward
differences). The winner is then re-scored with :func:`joint_calib.train.bound.bound_map` on
the fine grid ``bound`` uses, from the rig file as written, so the figures reported are the ones
``joint-calib bound --rig FOUND.toml`` prints, and its constraints are re-checked there on the
fine grid for every drawn build. Where the fine grid finds a field peak (or a weak spot) the
coarse one missed, the search's ceiling (floor) is moved by that overshoot and the polish resumes
from the winner: the margin is learned from the layout, not set, and reported.

The optimiser is scipy's differential evolution seeded with the start layout, then a
Nelder–Mead polish (``scipy.optimize``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from magpylib.core import magnet_cuboid_Bfield
from scipy.optimize import differential_evolution, minimize
from scipy.spatial.transform import Rotation

from joint_calib.errors import UserError
from joint_calib.field import Geometry, field_mT, skew
from joint_calib.files import write_text_atomic
from joint_calib.rig import Rig, load_rig, resolve_rig_path, rig_from_dict
from joint_calib.rig_toml import rig_toml
from joint_calib.rotations import euler_to_matrix

from .bound import BAD_FACTOR, ReadingNoise, bound_map, limits_grid

DEFAULT_BALL_RADIUS_M = 0.020
"""The ball is ~40 mm across (the paper's "three magnet" layout, "Sensing the joint..."; the
robot team's ``three_magnets_v0.2.yaml`` likewise puts 10 mm cubes at 11 mm and the sensors at
22 mm); the rig file has no radius, so ``--ball-radius-mm`` sets it."""

DEFAULT_CLEARANCE_M = 0.5e-3
"""Material left between a magnet and the ball's surface, between two magnets, and between the
ball and a sensor: a printed wall of half a millimetre."""

DEFAULT_FLOOR_MT = 0.5
"""Every sensor must see at least this field magnitude at every pose: 10× the earth's field
(~0.05 mT), so a stray field of that size or nearby iron moves no reading by more than ~10 %."""

SATURATION_MARGIN = 0.05
"""During the coarse-grid search a field must stay this fraction below the range: the fine grid
finds peaks between the coarse poses. The fine re-check uses the range itself."""

FIGURES = ("p95", "worst", "median", "bad-share")

GRADIENT_STEP_M = 1e-6
"""Forward-difference step of the field's gradient during the search (truncation ~h/5 mm ≈ 2e-4
relative, far below the differences between candidates; the final figures use
:mod:`joint_calib.field`'s central differences)."""

PENALTY = 1e3
"""Objective of a candidate that breaks a constraint: this much (in the figure's units, deg or
share) plus its violation, so any build-able candidate scores better."""

SENSOR_SPACING_M = 3.0e-3
"""Two moved sensors' centres stay this far apart: the TLE493D's package is 2.9 mm × 1.6 mm
(TSOP6, Infineon's data sheet)."""

SENSOR_ELEVATION_DEG = 30.0
"""A moved sensor stays within this elevation of the socket's equator (the ring the socket's PCB
carries); its azimuth is free."""


@dataclass(frozen=True)
class Tolerance:
    """A build's errors, each drawn uniformly within ±: every magnet's and sensor's centre per
    axis, its orientation (a turn about a random axis), every magnet's remanence (fraction)."""

    position_m: float = 0.3e-3
    angle_deg: float = 2.0
    remanence: float = 0.05
    search_builds: int = 6
    final_builds: int = 24

    def check(self) -> None:
        for name, v in (
            ("--tol-position-mm", self.position_m),
            ("--tol-angle-deg", self.angle_deg),
            ("--tol-remanence", self.remanence),
        ):
            if not (v >= 0 and math.isfinite(v)):
                raise UserError(f"{name} {v}: expected a number >= 0")
        if self.remanence >= 1:
            raise UserError(f"--tol-remanence {self.remanence}: expected a fraction below 1")
        for name, n in (("--builds", self.search_builds), ("--final-builds", self.final_builds)):
            if n < 1:
                raise UserError(f"{name} {n}: expected at least 1")


@dataclass(frozen=True)
class Constraints:
    """What a build needs; ``spacing_m`` None: the magnets' largest edge plus the clearance."""

    ball_radius_m: float = DEFAULT_BALL_RADIUS_M
    clearance_m: float = DEFAULT_CLEARANCE_M
    spacing_m: float | None = None
    floor_mT: float = DEFAULT_FLOOR_MT
    range_mT: float | None = None  # None: the rig's magnetic.range_mT

    def check(self) -> None:
        for name, v in (
            ("--ball-radius-mm", self.ball_radius_m),
            ("--range-mT", self.range_mT),
        ):
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise UserError(f"{name} {v}: expected a positive number")
        for name, v in (
            ("--clearance-mm", self.clearance_m),
            ("--spacing-mm", self.spacing_m),
            ("--floor-mT", self.floor_mT),
        ):
            if v is not None and not (v >= 0 and math.isfinite(v)):
                raise UserError(f"{name} {v}: expected a number >= 0")


@dataclass(frozen=True)
class DesignOptions:
    """The search: the figure, what may move, the grids, the effort and the seed."""

    figure: str = "p95"
    magnets: int | None = None  # None: the rig's count
    move_sensors: bool = False
    coarse_deg: float = 12.0
    fine_deg: float = 4.0
    evaluations: int = 3000
    seed: int = 0
    bad_factor: float = BAD_FACTOR
    tolerance: Tolerance = field(default_factory=Tolerance)
    constraints: Constraints = field(default_factory=Constraints)

    def check(self) -> None:
        if self.figure not in FIGURES:
            raise UserError(f"--figure {self.figure}: expected one of {', '.join(FIGURES)}")
        for name, v in (
            ("--coarse-deg", self.coarse_deg),
            ("--grid-deg", self.fine_deg),
            ("--bad-factor", self.bad_factor),
        ):
            if not (v > 0 and math.isfinite(v)):
                raise UserError(f"{name} {v}: expected a positive number")
        if self.magnets is not None and not 1 <= self.magnets <= 8:
            raise UserError(f"--magnets {self.magnets}: expected 1 to 8")
        if self.evaluations < 1:
            raise UserError(f"--evaluations {self.evaluations}: expected at least 1")
        self.tolerance.check()
        self.constraints.check()


# ---- the layout as a vector ---------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Magnets in the ball frame and sensors in the socket frame, as the rig writes them."""

    magnet_position_m: np.ndarray  # (M, 3)
    magnet_euler_deg: np.ndarray  # (M, 3) 'xyz'
    magnet_dimension_m: np.ndarray  # (M, 3)
    magnet_polarization_T: np.ndarray  # (M, 3) in the magnet's frame
    sensor_position_m: np.ndarray  # (S, 3)
    sensor_euler_deg: np.ndarray  # (S, 3)

    @classmethod
    def from_rig(cls, rig: Rig) -> Layout:
        if rig.sim is None:
            raise UserError(
                "the rig has no [sim] table with [[sim.magnets]] and [[sim.sensors]] to start "
                "from; pass --rig with one (joint-calib rig prints the default rig's)"
            )
        m, s = rig.sim.magnets, rig.sim.sensors
        return cls(
            np.array([x.position_m for x in m], dtype=float),
            np.array([x.orientation_deg for x in m], dtype=float),
            np.array([x.dimension_m for x in m], dtype=float),
            np.array([x.polarization_T for x in m], dtype=float),
            np.array([x.position_m for x in s], dtype=float),
            np.array([x.orientation_deg for x in s], dtype=float),
        )

    @property
    def magnet_count(self) -> int:
        return len(self.magnet_position_m)

    def geometry(self) -> Geometry:
        return Geometry(
            magnet_position_m=self.magnet_position_m,
            magnet_rotation=_rot(self.magnet_euler_deg),
            magnet_dimension_m=self.magnet_dimension_m,
            magnet_polarization_T=self.magnet_polarization_T,
            sensor_position_m=self.sensor_position_m,
            sensor_rotation=_rot(self.sensor_euler_deg),
        )

    def with_count(self, count: int) -> Layout:
        """``count`` magnets like the first one, on the start layout's circle, evenly apart
        (the start of a search over another count)."""
        if count == self.magnet_count:
            return self
        p = self.magnet_position_m
        r = float(np.median(np.linalg.norm(p, axis=1)))
        a = 2 * np.pi * np.arange(count) / count + math.pi / 2
        pos = np.stack([r * np.cos(a), r * np.sin(a), np.zeros(count)], axis=1)
        euler = np.stack([np.zeros(count), np.zeros(count), np.degrees(a)], axis=1)
        euler[:, 0] = 90.0  # polarisation in the ring's plane, tangential: as the default rig
        take = lambda arr: np.repeat(arr[:1], count, axis=0)  # noqa: E731
        return replace(
            self,
            magnet_position_m=pos,
            magnet_euler_deg=euler,
            magnet_dimension_m=take(self.magnet_dimension_m),
            magnet_polarization_T=take(self.magnet_polarization_T),
        )

    def rounded(self) -> Layout:
        """As written to the rig: centres to 1 µm, angles to 0.001°."""
        return replace(
            self,
            magnet_position_m=np.round(self.magnet_position_m, 6),
            magnet_euler_deg=np.round(_wrap_euler(self.magnet_euler_deg), 3),
            sensor_position_m=np.round(self.sensor_position_m, 6),
            sensor_euler_deg=np.round(_wrap_euler(self.sensor_euler_deg), 3),
        )


def _rot(euler_deg: np.ndarray) -> np.ndarray:
    e = np.asarray(euler_deg, dtype=float)
    return (
        Rotation.from_euler("xyz", e.reshape(-1, 3), degrees=True)
        .as_matrix()
        .reshape(e.shape[:-1] + (3, 3))
    )


def _wrap_euler(e: np.ndarray) -> np.ndarray:
    """The same rotations with canonical 'xyz' angles (x, z in (-180, 180], y in [-90, 90])."""
    return Rotation.from_euler("xyz", e, degrees=True).as_euler("xyz", degrees=True)


@dataclass(frozen=True)
class Space:
    """Maps a search vector (mm and degrees) to a layout: per magnet its centre and Euler
    angles, then per moved sensor its azimuth and elevation on its own radius."""

    start: Layout
    move_sensors: bool
    ball_radius_m: float

    @property
    def size(self) -> int:
        return 6 * self.start.magnet_count + (
            2 * len(self.start.sensor_position_m) if self.move_sensors else 0
        )

    def bounds(self) -> list[tuple[float, float]]:
        r = self.ball_radius_m * 1e3
        per_magnet = [(-r, r)] * 3 + [(-180.0, 180.0), (-90.0, 90.0), (-180.0, 180.0)]
        out = per_magnet * self.start.magnet_count
        if self.move_sensors:
            e = SENSOR_ELEVATION_DEG
            out += [(-360.0, 360.0), (-e, e)] * len(self.start.sensor_position_m)
        return out

    def encode(self, layout: Layout) -> np.ndarray:
        mags = np.concatenate(
            [layout.magnet_position_m * 1e3, _wrap_euler(layout.magnet_euler_deg)], axis=1
        )
        x = [mags.ravel()]
        if self.move_sensors:
            p = layout.sensor_position_m
            az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
            el = np.degrees(np.arcsin(np.clip(p[:, 2] / np.linalg.norm(p, axis=1), -1, 1)))
            x.append(np.stack([az, el], axis=1).ravel())
        out = np.concatenate(x)
        lo, hi = np.array(self.bounds()).T
        return np.clip(out, lo, hi)

    def decode(self, x: np.ndarray) -> Layout:
        m = self.start.magnet_count
        mags = np.asarray(x[: 6 * m], dtype=float).reshape(m, 6)
        layout = replace(
            self.start, magnet_position_m=mags[:, :3] * 1e-3, magnet_euler_deg=mags[:, 3:]
        )
        if self.move_sensors:
            s0 = self.start.sensor_position_m
            ang = np.radians(np.asarray(x[6 * m :], dtype=float).reshape(-1, 2))
            r = np.linalg.norm(s0, axis=1)
            az, el = ang[:, 0], ang[:, 1]
            pos = np.stack(
                [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1
            )
            # a sensor keeps its mounting relative to the ring: turned with its azimuth
            turn = np.degrees(az - np.arctan2(s0[:, 1], s0[:, 0]))
            rot = Rotation.from_euler("z", turn[:, None], degrees=True) * Rotation.from_euler(
                "xyz", self.start.sensor_euler_deg, degrees=True
            )
            layout = replace(
                layout, sensor_position_m=pos, sensor_euler_deg=rot.as_euler("xyz", degrees=True)
            )
        return layout


# ---- the build constraints that need no field -------------------------------------------------


_CORNERS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)


def box_gap_m(
    c1: np.ndarray, r1: np.ndarray, h1: np.ndarray, c2: np.ndarray, r2: np.ndarray, h2: np.ndarray
) -> float:
    """A lower bound on the gap between two oriented boxes (centre, rotation box→frame, half
    edges), negative when they overlap: the largest separation over the 15 axes of the
    separating-axis test (Gottschalk et al., "OBBTree", SIGGRAPH 1996). Two boxes overlap exactly
    when it is negative."""
    a1, a2 = r1.T, r2.T  # rows: each box's axes in the frame
    cross = np.cross(a1[:, None, :], a2[None, :, :]).reshape(-1, 3)
    norms = np.linalg.norm(cross, axis=1)
    axes = np.concatenate([a1, a2, cross[norms > 1e-9] / norms[norms > 1e-9, None]])
    d = np.abs(axes @ (c2 - c1))
    e1 = np.abs(axes @ a1.T) @ h1
    e2 = np.abs(axes @ a2.T) @ h2
    return float(np.max(d - e1 - e2))


def geometric_violations(layout: Layout, c: Constraints) -> dict[str, float]:
    """How far (m) a layout breaks each geometric constraint; 0 where it keeps it."""
    pos, rot = layout.magnet_position_m, _rot(layout.magnet_euler_deg)
    half = layout.magnet_dimension_m / 2
    corners = pos[:, None, :] + np.einsum("mij,mkj->mki", rot, _CORNERS[None] * half[:, None])
    outside = np.linalg.norm(corners, axis=-1).max() - (c.ball_radius_m - c.clearance_m)
    spacing = c.spacing_m if c.spacing_m is not None else default_spacing_m(layout, c)
    overlap = close = 0.0
    m = len(pos)
    for i in range(m):
        for j in range(i + 1, m):
            gap = box_gap_m(pos[i], rot[i], half[i], pos[j], rot[j], half[j])
            overlap = max(overlap, c.clearance_m - gap)
            close = max(close, spacing - float(np.linalg.norm(pos[i] - pos[j])))
    spos = layout.sensor_position_m
    inside = (c.ball_radius_m + c.clearance_m) - np.linalg.norm(spos, axis=1).min()
    apart = 0.0
    if len(spos) > 1:
        dist = np.linalg.norm(spos[:, None] - spos[None], axis=-1) + np.eye(len(spos)) * 1e9
        apart = SENSOR_SPACING_M - float(dist.min())
    return {
        "outside_ball_m": max(0.0, float(outside)),
        "overlap_m": max(0.0, overlap),
        "spacing_m": max(0.0, close),
        "sensor_in_ball_m": max(0.0, float(inside)),
        "sensor_spacing_m": max(0.0, apart),
    }


def default_spacing_m(layout: Layout, c: Constraints) -> float:
    return float(layout.magnet_dimension_m.max()) + c.clearance_m


# ---- the tolerance draws and the batched bound ------------------------------------------------


@dataclass(frozen=True)
class Builds:
    """``K`` drawn builds' errors; build 0 is the nominal one (no error)."""

    magnet_shift_m: np.ndarray  # (K, M, 3)
    magnet_turn: np.ndarray  # (K, M, 3, 3) applied in the magnet's frame
    remanence: np.ndarray  # (K, M) factor
    sensor_shift_m: np.ndarray  # (K, S, 3)
    sensor_turn: np.ndarray  # (K, S, 3, 3)

    def __len__(self) -> int:
        return len(self.remanence)


def _turns(rng: np.random.Generator, shape: tuple[int, ...], angle_deg: float) -> np.ndarray:
    axis = rng.normal(size=shape + (3,))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(-1, 1, size=shape + (1,)) * math.radians(angle_deg)
    return Rotation.from_rotvec((axis * angle).reshape(-1, 3)).as_matrix().reshape(shape + (3, 3))


def draw_builds(tol: Tolerance, magnets: int, sensors: int, count: int, seed: int) -> Builds:
    """The nominal build and ``count`` drawn ones (uniform within ± each tolerance)."""
    rng = np.random.default_rng(seed)
    k = count
    shift = lambda n: rng.uniform(-1, 1, size=(k, n, 3)) * tol.position_m  # noqa: E731
    ms, mt = shift(magnets), _turns(rng, (k, magnets), tol.angle_deg)
    rem = 1 + rng.uniform(-1, 1, size=(k, magnets)) * tol.remanence
    ss, st = shift(sensors), _turns(rng, (k, sensors), tol.angle_deg)
    eye = lambda n: np.broadcast_to(np.eye(3), (1, n, 3, 3))  # noqa: E731
    return Builds(
        np.concatenate([np.zeros((1, magnets, 3)), ms]),
        np.concatenate([eye(magnets), mt]),
        np.concatenate([np.ones((1, magnets)), rem]),
        np.concatenate([np.zeros((1, sensors, 3)), ss]),
        np.concatenate([eye(sensors), st]),
    )


def built_geometries(layout: Layout, builds: Builds) -> list[Geometry]:
    """Each drawn build of ``layout`` as a :class:`Geometry` (what ``bound`` would score)."""
    g = layout.geometry()
    return [
        g.replace(
            magnet_position_m=g.magnet_position_m + builds.magnet_shift_m[k],
            magnet_rotation=g.magnet_rotation @ builds.magnet_turn[k],
            magnet_polarization_T=g.magnet_polarization_T * builds.remanence[k][:, None],
            sensor_position_m=g.sensor_position_m + builds.sensor_shift_m[k],
            sensor_rotation=g.sensor_rotation @ builds.sensor_turn[k],
        )
        for k in range(len(builds))
    ]


def batched_field_jacobian(
    layout: Layout, builds: Builds, rotation: np.ndarray, *, step_m: float = GRADIENT_STEP_M
) -> tuple[np.ndarray, np.ndarray]:
    """Readings ``(K, N, S, 3)`` mT and their rotation Jacobians ``(K, N, S, 3, 3)`` mT/rad for
    every build of ``layout`` at joint rotations ``(N, 3, 3)``: :func:`joint_calib.field.
    field_jacobian` for ``K`` geometries in one magpylib call (forward-difference gradient)."""
    rm = _rot(layout.magnet_euler_deg)[None] @ builds.magnet_turn  # (K, M, 3, 3)
    pm = layout.magnet_position_m[None] + builds.magnet_shift_m  # (K, M, 3)
    pol = layout.magnet_polarization_T[None] * builds.remanence[..., None]  # (K, M, 3)
    rs = _rot(layout.sensor_euler_deg)[None] @ builds.sensor_turn  # (K, S, 3, 3)
    xs = layout.sensor_position_m[None] + builds.sensor_shift_m  # (K, S, 3)
    k, m, s, n = len(builds), layout.magnet_count, xs.shape[1], len(rotation)
    y = np.einsum("nji,ksj->knsi", rotation, xs)  # sensors in the ball frame (K, N, S, 3)
    rel = y[:, :, None] - pm[:, None, :, None]  # (K, N, M, S, 3)
    u = np.einsum("kmji,knmsj->knmsi", rm, rel)
    probes = (
        u[None]
        + np.concatenate([np.zeros((1, 3)), step_m * np.eye(3)])[:, None, None, None, None, :]
    )  # (4, K, N, M, S, 3)
    dims = np.broadcast_to(layout.magnet_dimension_m[None, None, None, :, None], probes.shape)
    pols = np.broadcast_to(pol[None, :, None, :, None], probes.shape)
    b = magnet_cuboid_Bfield(
        observers=probes.reshape(-1, 3),
        dimensions=np.ascontiguousarray(dims).reshape(-1, 3),
        polarizations=np.ascontiguousarray(pols).reshape(-1, 3),
    )
    b = np.asarray(b, dtype=float).reshape(probes.shape) * 1e3
    grad = np.moveaxis((b[1:] - b[:1]) / step_m, 0, -1)  # (K, N, M, S, 3 [i], 3 [j]) db_i/du_j
    rm5 = rm[:, None, :, None]  # (K, 1, M, 1, 3, 3)
    v = (rm5 @ b[0][..., None])[..., 0]  # each magnet's field in the ball frame
    # R_m G R_mᵀ [y]×, as products of 3 × 3 blocks (einsum over four operands is far slower)
    g_y = rm5 @ (grad @ (np.swapaxes(rm5, -1, -2) @ skew(y)[:, :, None]))
    d_ball = (g_y - skew(v)).sum(axis=2)  # (K, N, S, 3, 3)
    ball = v.sum(axis=2)  # (K, N, S, 3)
    # into the socket frame (R) then each sensor's (R_sᵀ): one 3 × 3 per build, pose and sensor
    to_sensor = np.swapaxes(rs, -1, -2)[:, None] @ rotation[None, :, None]  # (K, N, S, 3, 3)
    reading = (to_sensor @ ball[..., None])[..., 0]
    jac = to_sensor @ d_ball
    assert reading.shape == (k, n, s, 3) and jac.shape == (k, n, s, 3, 3) and m > 0
    return reading, jac


def bound_rms_rad(jac: np.ndarray, sigma_mT: np.ndarray) -> np.ndarray:
    """``sqrt(trace F⁻¹)`` per pose from Jacobians ``(..., S, 3, 3)``: the 3 × 3 inverse's trace
    in closed form (sum of the principal 2 × 2 minors over the determinant), inf if singular."""
    w = 1.0 / np.asarray(sigma_mT) ** 2
    f = np.einsum("...sak,sa,...sal->...kl", jac, w, jac)
    a, b, c = f[..., 0, 0], f[..., 1, 1], f[..., 2, 2]
    d, e, g = f[..., 0, 1], f[..., 1, 2], f[..., 0, 2]
    minors = (b * c - e * e) + (a * c - g * g) + (a * b - d * d)
    det = a * (b * c - e * e) - d * (d * c - e * g) + g * (d * e - b * g)
    scale = (a + b + c) ** 3
    with np.errstate(divide="ignore", invalid="ignore"):
        tr = np.where(det > 1e-12 * scale, minors / det, np.inf)
    return np.sqrt(tr)


def figure_of(rms_rad: np.ndarray, figure: str, bad_factor: float) -> np.ndarray:
    """The chosen figure over the last axis (poses): deg, or the badly observable share."""
    deg = np.degrees(rms_rad)
    finite = np.isfinite(deg)
    if figure == "bad-share":
        med = np.nanmedian(np.where(finite, deg, np.nan), axis=-1, keepdims=True)
        return np.mean(~finite | (deg > bad_factor * med), axis=-1)
    # a pose that is not observable counts as very bad, not as missing
    capped = np.where(finite, deg, 1e3)
    if figure == "worst":
        return capped.max(axis=-1)
    if figure == "median":
        return np.median(capped, axis=-1)
    return np.percentile(capped, 95, axis=-1)


# ---- the objective -----------------------------------------------------------------------------


@dataclass
class Objective:
    """The search's objective: the tolerance-averaged figure on the coarse grid, penalised."""

    space: Space
    rotation: np.ndarray  # (N, 3, 3) coarse grid
    builds: Builds
    sigma_mT: np.ndarray
    options: DesignOptions
    range_mT: float
    evaluations: int = 0
    saturation_mT: float = math.nan  # the search's ceiling (set from range_mT, then learned)
    floor_mT: float = math.nan  # the search's floor (the constraint's, then learned)
    best: float = math.inf
    best_x: np.ndarray | None = None
    history: list[tuple[float, np.ndarray]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if math.isnan(self.saturation_mT):
            self.saturation_mT = self.range_mT * (1 - SATURATION_MARGIN)
        if math.isnan(self.floor_mT):
            self.floor_mT = self.options.constraints.floor_mT

    def restart(self) -> None:
        """Forget the best so far (after the search's ceiling or floor changed)."""
        self.best, self.best_x, self.history = math.inf, None, []

    def violation(self, layout: Layout) -> tuple[float, np.ndarray | None]:
        """Summed geometric violation (mm); when there is none, also the figure per build."""
        c = self.options.constraints
        geo = geometric_violations(layout, c)
        v = sum(geo.values()) * 1e3
        if v > 0:
            return v, None
        reading, jac = batched_field_jacobian(layout, self.builds, self.rotation)
        over = max(0.0, float(np.abs(reading).max()) - self.saturation_mT) / self.range_mT
        under = max(0.0, self.floor_mT - float(np.linalg.norm(reading, axis=-1).min()))
        under /= max(c.floor_mT, 1e-9)
        figs = figure_of(
            bound_rms_rad(jac, self.sigma_mT), self.options.figure, self.options.bad_factor
        )
        return over + under, figs

    def __call__(self, x: np.ndarray) -> float:
        self.evaluations += 1
        layout = self.space.decode(x)
        v, figs = self.violation(layout)
        if v > 0 or figs is None:
            value = PENALTY + v
        else:
            # the drawn builds' mean (build 0, the nominal one, is checked but not averaged)
            value = float(figs[1:].mean()) if len(figs) > 1 else float(figs[0])
        if value < self.best:
            self.best, self.best_x = value, np.array(x, dtype=float)
            self.history.append((value, self.best_x))
        return value


# ---- scoring a layout on the fine grid ----------------------------------------------------------


FIGURE_KEYS = {"median": "median_deg", "p95": "p95_deg", "worst": "max_deg"}


@dataclass
class Score:
    """A layout's figures on the fine grid, nominal and over the drawn builds."""

    nominal: dict[str, Any]  # bound_map(...).report() of the rig as written
    tolerance: dict[str, float]  # mean over the drawn builds of median/p95/worst/bad share
    tolerance_spread: dict[str, float]  # the builds' 90th percentile of each figure
    max_field_mT: float  # the largest |axis| over poses and builds
    min_field_mT: float  # the smallest |B| over sensors, poses and builds
    geometric: dict[str, float]

    def figure(self, name: str, *, tolerance: bool) -> float:
        src = self.tolerance if tolerance else _four(self.nominal)
        return float(src[name])

    def passes(self, c: Constraints, range_mT: float) -> bool:
        return (
            not any(v > 0 for v in self.geometric.values())
            and self.max_field_mT <= range_mT
            and self.min_field_mT >= c.floor_mT
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "nominal": _four(self.nominal),
            "tolerance": self.tolerance,
            "tolerance_p90_of_builds": self.tolerance_spread,
            "max_field_mT": self.max_field_mT,
            "min_field_mT": self.min_field_mT,
            "geometric_violations_m": self.geometric,
        }


def _four(report: dict[str, Any]) -> dict[str, float]:
    out = {k: float(report.get(v, math.inf)) for k, v in FIGURE_KEYS.items()}
    out["bad-share"] = float(report.get("bad_fraction", 1.0))
    return out


def score_layout(
    rig: Rig, layout: Layout, noise: ReadingNoise, opts: DesignOptions, builds: Builds
) -> Score:
    """``rig`` with ``layout`` on the fine grid: ``bound``'s report, and every drawn build's
    figures (build 0 nominal, the rest averaged), fields and geometry checked."""
    step = math.radians(opts.fine_deg)
    nominal = bound_map(rig, layout.geometry(), noise, step).report(bad_factor=opts.bad_factor)
    q = limits_grid(rig, step)
    rotation = euler_to_matrix(q, rig.joint.euler)
    per_build: list[dict[str, float]] = []
    max_f, min_f = 0.0, math.inf
    for k in range(len(builds)):
        one = _select(builds, k)
        rms, peak, low = _chunked_bound(layout, one, rotation, noise.sigma_mT)
        max_f, min_f = max(max_f, peak), min(min_f, low)
        if k > 0 or len(builds) == 1:
            per_build.append({f: float(figure_of(rms, f, opts.bad_factor)) for f in FIGURES})
    tol = {f: float(np.mean([b[f] for b in per_build])) for f in FIGURES}
    spread = {f: float(np.percentile([b[f] for b in per_build], 90)) for f in FIGURES}
    geo = geometric_violations(layout, opts.constraints)
    return Score(nominal, tol, spread, max_f, min_f, geo)


def _select(builds: Builds, k: int) -> Builds:
    sl = slice(k, k + 1)
    return Builds(
        builds.magnet_shift_m[sl],
        builds.magnet_turn[sl],
        builds.remanence[sl],
        builds.sensor_shift_m[sl],
        builds.sensor_turn[sl],
    )


def _chunked_bound(
    layout: Layout, one: Builds, rotation: np.ndarray, sigma: np.ndarray, chunk: int = 2048
) -> tuple[np.ndarray, float, float]:
    """One build's bound per pose, its largest |axis| field and its smallest |B| (mT)."""
    rms, peak, low = [], 0.0, math.inf
    for a in range(0, len(rotation), chunk):
        reading, jac = batched_field_jacobian(layout, one, rotation[a : a + chunk])
        rms.append(bound_rms_rad(jac, sigma)[0])
        peak = max(peak, float(np.abs(reading).max()))
        low = min(low, float(np.linalg.norm(reading, axis=-1).min()))
    return np.concatenate(rms), peak, low


# ---- the search ---------------------------------------------------------------------------------

Progress = Callable[[str], None]

INIT_SPREAD_MM = 3.0
INIT_SPREAD_DEG = 40.0
"""The first population: the start layout and candidates around it, each centre moved by up to
this many mm and each angle by up to this many degrees (random ones across the whole ball are
nearly all overlapping or outside it, and teach the search nothing)."""

POPULATION_PER_PARAMETER = 3
"""scipy's ``popsize``: members per searched parameter (18 for three magnets: 54 members)."""

DE_SHARE = 0.85
"""Share of ``--evaluations`` spent by differential evolution; the rest polishes its best
candidate by Nelder–Mead (and, where the fine grid finds a peak the coarse one missed, repairs
it: :data:`REPAIR_ROUNDS`)."""

REPAIR_ROUNDS = 3
"""Where the winner saturates (or drops below the floor) on the fine grid, the search's ceiling
(floor) is moved by the overshoot the fine grid found and the polish resumes from the winner, at
most this many times; the ceiling and floor so learned are reported."""

REPAIR_SHARE = 0.08
"""Share of ``--evaluations`` each repair round may spend."""


def _quiet(_: str) -> None:
    pass


@dataclass
class SearchRun:
    """One count's search: its space, the objective's record and the candidates to check."""

    space: Space
    objective: Objective
    candidates: list[np.ndarray]  # best first
    seconds: float


def _initial_population(
    space: Space, x0: np.ndarray, size: int, rng: np.random.Generator
) -> np.ndarray:
    lo, hi = np.array(space.bounds()).T
    spread = np.zeros_like(x0)
    m = space.start.magnet_count
    per = np.array([INIT_SPREAD_MM] * 3 + [INIT_SPREAD_DEG] * 3)
    spread[: 6 * m] = np.tile(per, m)
    spread[6 * m :] = INIT_SPREAD_DEG / 2
    pop = x0 + rng.uniform(-1, 1, size=(size, len(x0))) * spread
    pop[0] = x0
    return np.clip(pop, lo, hi)


def search(
    rig: Rig,
    start: Layout,
    noise: ReadingNoise,
    opts: DesignOptions,
    *,
    evaluations: int,
    progress: Progress = _quiet,
) -> SearchRun:
    """Differential evolution from ``start`` then a Nelder–Mead polish, on the coarse grid."""
    t0 = time.process_time()
    seeds = np.random.SeedSequence(opts.seed).spawn(3)
    space = Space(start, opts.move_sensors, opts.constraints.ball_radius_m)
    builds = draw_builds(
        opts.tolerance,
        start.magnet_count,
        len(start.sensor_position_m),
        opts.tolerance.search_builds,
        int(seeds[0].generate_state(1)[0]),
    )
    rotation = euler_to_matrix(limits_grid(rig, math.radians(opts.coarse_deg)), rig.joint.euler)
    if len(rotation) == 0:
        raise UserError(f"--coarse-deg {opts.coarse_deg}: no grid pose inside the limits; use less")
    objective = Objective(
        space, rotation, builds, noise.sigma_mT, opts, _range_mT(rig, opts.constraints)
    )
    x0 = space.encode(start)
    start_value = objective(x0)
    progress(
        f"{start.magnet_count} magnets: start layout {_value_text(start_value, opts.figure)} "
        f"({len(rotation)} coarse poses × {len(builds) - 1} drawn builds)"
    )
    pop_size = POPULATION_PER_PARAMETER * space.size
    de_budget = int(evaluations * DE_SHARE)
    generations = max(0, de_budget // pop_size - 1)
    if generations > 0:
        rng = np.random.default_rng(seeds[1])
        init = _initial_population(space, x0, pop_size, rng)
        state = {"generation": 0}

        def report(intermediate_result: Any) -> None:
            state["generation"] += 1
            g = state["generation"]
            if g == 1 or g % 5 == 0 or g == generations:
                progress(
                    f"  generation {g}/{generations}: best "
                    f"{_value_text(objective.best, opts.figure)} after "
                    f"{objective.evaluations} evaluations"
                )

        differential_evolution(
            objective,
            space.bounds(),
            init=init,
            maxiter=generations,
            popsize=POPULATION_PER_PARAMETER,
            seed=np.random.default_rng(seeds[2]),
            polish=False,
            tol=0.0,
            mutation=(0.3, 0.8),
            recombination=0.7,
            callback=report,
        )
    left = evaluations - objective.evaluations
    if left > 10 and objective.best_x is not None:
        polish(objective, objective.best_x, left, progress)
    candidates = [x for _, x in reversed(objective.history)]
    return SearchRun(space, objective, candidates, time.process_time() - t0)


def polish(objective: Objective, x0: np.ndarray, evaluations: int, progress: Progress) -> None:
    """Nelder–Mead (adaptive to the dimension) from ``x0`` for at most ``evaluations``."""
    minimize(
        objective,
        x0,
        method="Nelder-Mead",
        bounds=objective.space.bounds(),
        options={"maxfev": evaluations, "adaptive": True, "xatol": 1e-3, "fatol": 1e-6},
    )
    progress(
        f"  polished: best {_value_text(objective.best, objective.options.figure)} after "
        f"{objective.evaluations} evaluations"
    )


def _value_text(value: float, figure: str) -> str:
    if value >= PENALTY:
        return "infeasible (breaks a constraint)"
    if figure == "bad-share":
        return f"bad share {100 * value:.2f} % under tolerance"
    return f"{figure} {value:.4f}° under tolerance"


def _range_mT(rig: Rig, c: Constraints) -> float:
    return float(c.range_mT if c.range_mT is not None else rig.magnetic.range_mT)


# ---- the rig file written -----------------------------------------------------------------------


def layout_rig(rig: Rig, layout: Layout) -> Rig:
    """``rig`` with ``layout``'s ``[[sim.magnets]]`` and ``[[sim.sensors]]``."""
    data = rig.to_dict()
    lay = layout.rounded()
    data["sim"]["magnets"] = [
        {
            "position_m": p.tolist(),
            "orientation_deg": e.tolist(),
            "dimension_m": d.tolist(),
            "polarization_T": pol.tolist(),
        }
        for p, e, d, pol in zip(
            lay.magnet_position_m,
            lay.magnet_euler_deg,
            lay.magnet_dimension_m,
            lay.magnet_polarization_T,
            strict=True,
        )
    ]
    data["sim"]["sensors"] = [
        {"position_m": p.tolist(), "orientation_deg": e.tolist()}
        for p, e in zip(lay.sensor_position_m, lay.sensor_euler_deg, strict=True)
    ]
    return rig_from_dict(data, source="the designed layout")


def rig_file_text(rig: Rig, header: list[str]) -> str:
    """The rig as a file: ``joint-calib rig``'s commented form, or plain TOML where the rig has
    hardware tables (their documentation lives with the hardware layer, which train does not
    import)."""
    hardware = any(getattr(rig, k).tables() for k in ("magnetic", "trackers", "robot"))
    comments = "".join(f"# {h}\n" for h in header)
    if hardware:
        import tomli_w

        return comments + "\n" + tomli_w.dumps(rig.to_dict())
    title = "A layout found by joint-calib design (see the lines above)"
    return comments + rig_toml(rig, title=title)


# ---- the whole command --------------------------------------------------------------------------


@dataclass
class DesignResult:
    """What ``design`` found, its figures beside the start layout's, and how long it took."""

    rig: str
    out: Path | None
    figure: str
    start: Layout
    found: Layout
    start_score: Score
    found_score: Score
    evaluations: int
    cpu_seconds: float
    counts: dict[int, float]  # magnet count -> its best coarse objective
    settings: dict[str, Any]
    notes: list[str]

    def ratio(self, name: str | None = None, *, tolerance: bool = True) -> float:
        name = name or self.figure
        a = self.start_score.figure(name, tolerance=tolerance)
        b = self.found_score.figure(name, tolerance=tolerance)
        return b / a if a > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        return {
            "rig": self.rig,
            "output": str(self.out) if self.out else None,
            "figure": self.figure,
            "start": self.start_score.to_dict() | {"magnets": self.start.magnet_count},
            "found": self.found_score.to_dict() | {"magnets": self.found.magnet_count},
            "ratio_under_tolerance": self.ratio(),
            "evaluations": self.evaluations,
            "cpu_seconds": self.cpu_seconds,
            "counts": {str(k): v for k, v in self.counts.items()},
            "settings": self.settings,
            "notes": self.notes,
        }


def design(
    rig_path: str | Path | None,
    opts: DesignOptions,
    *,
    out: Path | None = None,
    force: bool = False,
    counts: tuple[int, ...] | None = None,
    progress: Progress = _quiet,
) -> DesignResult:
    """Search layouts from ``rig_path``'s, re-score the best on the fine grid, write it to
    ``out`` as a rig file, and compare it with the start (both under the same drawn builds)."""
    from joint_calib.files import output_path

    t0 = time.process_time()
    opts.check()
    if out is not None:
        if out.suffix != ".toml":
            raise UserError("-o: expected a .toml rig file", path=out)
        output_path(out, force=force)
    rig = load_rig(rig_path)
    start = Layout.from_rig(rig)
    noise = ReadingNoise.from_rig(rig, len(start.sensor_position_m))
    if not (noise.sigma_mT > 0).all():
        raise UserError(
            "the rig's noise is 0 mT (sim.magnetic.noise_mT and magnetic.lsb_mT), so every pose "
            "is known exactly; give the rig a noise to design against",
            path=resolve_rig_path(rig_path),
        )
    c = opts.constraints
    range_mT = _range_mT(rig, c)
    counts = counts or ((opts.magnets,) if opts.magnets else (start.magnet_count,))
    notes: list[str] = []
    start_geo = geometric_violations(start, c)
    if any(v > 0 for v in start_geo.values()):
        broken = ", ".join(f"{k} {1e3 * v:.2f} mm" for k, v in start_geo.items() if v > 0)
        notes.append(f"the start layout breaks the geometric constraints ({broken})")
    per_count = max(1, opts.evaluations // len(counts))
    runs: dict[int, SearchRun] = {}
    for n in counts:
        runs[n] = search(
            rig, start.with_count(n), noise, opts, evaluations=per_count, progress=progress
        )
    order = sorted(runs, key=lambda n: runs[n].objective.best)
    progress(f"re-scoring on the {opts.fine_deg:g}° grid with {opts.tolerance.final_builds} builds")
    final_seed = int(np.random.SeedSequence(opts.seed).spawn(4)[3].generate_state(1)[0])
    found: Layout | None = None
    found_score: Score | None = None
    for n in order:
        builds = draw_builds(
            opts.tolerance, n, len(start.sensor_position_m), opts.tolerance.final_builds, final_seed
        )
        checked = fine_checked(rig, runs[n], noise, opts, builds, range_mT, notes, progress)
        if checked is not None:
            found, found_score = checked
            break
    start_builds = draw_builds(
        opts.tolerance,
        start.magnet_count,
        len(start.sensor_position_m),
        opts.tolerance.final_builds,
        final_seed,
    )
    start_score = score_layout(rig, start, noise, opts, start_builds)
    if not start_score.passes(c, range_mT):
        notes.append(
            f"the start layout itself breaks a constraint on the fine grid under tolerance "
            f"(field {start_score.min_field_mT:.2f}–{start_score.max_field_mT:.1f} mT against "
            f"a floor of {c.floor_mT:g} mT and a range of ±{range_mT:g} mT)"
        )
    if found is None or found_score is None:
        if not start_score.passes(c, range_mT):
            raise UserError(
                "no layout found that keeps every constraint (not even the start); relax "
                "--floor-mT, --clearance-mm, --spacing-mm or the tolerances, or give more "
                "--evaluations",
                path=resolve_rig_path(rig_path),
            )
        notes.append("no candidate beat the start layout and kept every constraint: kept it")
        found, found_score = start, start_score
    new_rig = layout_rig(rig, found)
    evaluations = sum(r.objective.evaluations for r in runs.values())
    result = DesignResult(
        rig=str(rig_path) if rig_path is not None else "the built-in rig",
        out=out,
        figure=opts.figure,
        start=start,
        found=found,
        start_score=start_score,
        found_score=found_score,
        evaluations=evaluations,
        cpu_seconds=0.0,
        counts={n: runs[n].objective.best for n in runs},
        settings=_settings(opts, range_mT)
        | {
            "search_ceiling_mT": {n: r.objective.saturation_mT for n, r in runs.items()},
            "search_floor_mT": {n: r.objective.floor_mT for n, r in runs.items()},
        },
        notes=notes,
    )
    if out is not None:
        write_text_atomic(out, rig_file_text(new_rig, _header(result)), force=force)
        # scored from the file as written, so the figures are `bound --rig OUT`'s
        written = load_rig(out)
        result.found_score = replace(
            found_score,
            nominal=bound_map(
                written, Layout.from_rig(written).geometry(), noise, math.radians(opts.fine_deg)
            ).report(bad_factor=opts.bad_factor),
        )
    result.cpu_seconds = time.process_time() - t0
    return result


def fine_fields(rig: Rig, layout: Layout, builds: Builds, step_rad: float) -> tuple[float, float]:
    """The largest |axis| and the smallest |B| (mT) over the fine grid and every build."""
    rotation = euler_to_matrix(limits_grid(rig, step_rad), rig.joint.euler)
    peak, low = 0.0, math.inf
    for geom in built_geometries(layout, builds):
        f = field_mT(geom, rotation)
        peak = max(peak, float(np.abs(f).max()))
        low = min(low, float(np.linalg.norm(f, axis=-1).min()))
    return peak, low


def fine_checked(
    rig: Rig,
    run: SearchRun,
    noise: ReadingNoise,
    opts: DesignOptions,
    builds: Builds,
    range_mT: float,
    notes: list[str],
    progress: Progress,
) -> tuple[Layout, Score] | None:
    """The search's best, as written, if it keeps every constraint on the fine grid for every
    drawn build; else the search's ceiling (floor) is moved by what the fine grid found beyond
    the coarse one and the polish resumes from it (:data:`REPAIR_ROUNDS`). None: nothing kept."""
    c, obj = opts.constraints, run.objective
    n = run.space.start.magnet_count
    step = math.radians(opts.fine_deg)
    for round_ in range(REPAIR_ROUNDS + 1):
        if obj.best_x is None or obj.best >= PENALTY:
            break
        x = obj.best_x
        cand = Layout.from_rig(layout_rig(rig, run.space.decode(x)))
        if any(v > 0 for v in geometric_violations(cand, c).values()):
            break  # rounding to the file's digits broke a wall: nothing to repair by fields
        peak, low = fine_fields(rig, cand, builds, step)
        if peak <= range_mT and low >= c.floor_mT:
            if round_:
                notes.append(
                    f"the coarse grid missed field peaks: the search's ceiling was learned as "
                    f"{obj.saturation_mT:.1f} mT and its floor as {obj.floor_mT:.2f} mT "
                    f"({round_} repair round{'s' if round_ > 1 else ''})"
                )
            return cand, score_layout(rig, cand, noise, opts, builds)
        if round_ == REPAIR_ROUNDS:
            break
        if peak > range_mT:
            obj.saturation_mT *= range_mT / peak * (1 - 0.005)
        if low < c.floor_mT:
            obj.floor_mT *= min(4.0, c.floor_mT / max(low, 1e-9)) * 1.005
        progress(
            f"  the fine grid finds {low:.2f}–{peak:.1f} mT: search ceiling now "
            f"{obj.saturation_mT:.1f} mT, floor {obj.floor_mT:.2f} mT; polishing again"
        )
        # the search's record under the new ceiling and floor: the best of it that keeps them
        # (an earlier, less daring candidate) is where the polish resumes
        past = [xp for _, xp in reversed(obj.history)]
        obj.restart()
        for xp in past:
            obj(xp)
        start_x = obj.best_x if obj.best_x is not None and obj.best < PENALTY else x
        polish(obj, start_x, max(50, int(opts.evaluations * REPAIR_SHARE)), progress)
    notes.append(f"no {n}-magnet candidate kept every constraint on the fine grid")
    return None


def _settings(opts: DesignOptions, range_mT: float) -> dict[str, Any]:
    c, t = opts.constraints, opts.tolerance
    return {
        "figure": opts.figure,
        "move_sensors": opts.move_sensors,
        "coarse_grid_deg": opts.coarse_deg,
        "fine_grid_deg": opts.fine_deg,
        "evaluations": opts.evaluations,
        "seed": opts.seed,
        "bad_factor": opts.bad_factor,
        "ball_radius_mm": c.ball_radius_m * 1e3,
        "clearance_mm": c.clearance_m * 1e3,
        "spacing_mm": None if c.spacing_m is None else c.spacing_m * 1e3,
        "floor_mT": c.floor_mT,
        "range_mT": range_mT,
        "tolerance": {
            "position_mm": t.position_m * 1e3,
            "angle_deg": t.angle_deg,
            "remanence": t.remanence,
            "search_builds": t.search_builds,
            "final_builds": t.final_builds,
        },
    }


def _header(r: DesignResult) -> list[str]:
    s, f = r.start_score, r.found_score
    t = r.settings["tolerance"]
    return [
        f"Magnet layout found by `joint-calib design` from {r.rig} (seed {r.settings['seed']}),",
        f"minimising the {r.figure} Cramér–Rao bound over the limits under manufacturing",
        f"tolerance (±{t['position_mm']:g} mm, ±{t['angle_deg']:g}°, ±{100 * t['remanence']:g} % "
        f"remanence; {t['final_builds']} drawn builds).",
        f"p95 under tolerance: {s.tolerance['p95']:.4f}° (start) -> {f.tolerance['p95']:.4f}° "
        f"(this layout); nominal {_four(s.nominal)['p95']:.4f}° -> {_four(f.nominal)['p95']:.4f}°.",
        f"Field at the sensors over the limits and builds: {f.min_field_mT:.2f} to "
        f"{f.max_field_mT:.1f} mT per axis (range ±{r.settings['range_mT']:g} mT).",
        "Score it again with: joint-calib bound --rig THIS-FILE",
        "",
    ]
