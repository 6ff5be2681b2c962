"""A start for the physics model's geometry fit when nobody wrote the joint's layout down.

Multi-start: each start draws a magnet count, magnet positions and orientations (cuboids inside a
ball) and sensor positions (on a sphere around it); everything a sensor adds that is linear in
the field — its rotation, per-axis gains, cross-axis coupling and offset, a general 3 × 3 matrix
and a vector — is then solved exactly by linear least squares against the readings, so the
nonlinear search only ever guesses positions. The starts whose residual is lowest are fitted
(:func:`joint_calib.train.physics.fit_geometry`, with the loose prior
:data:`~joint_calib.train.physics.LOOSE_SIGMA`) on a sample of the train readings, and the
caller picks among the fitted ones on val.

Length scale: a magnet's field far from it is a dipole's, unchanged when every length grows by
``λ`` and every moment by ``λ³``, so the absolute size is a gauge the data barely fix; the starts
put the sensors on a sphere of :data:`SENSOR_RADIUS_M` and vary the magnets' radius relative to
it (:data:`MAGNET_RADIUS_FRACTION`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.field import Geometry, field_mT

from .physics import LOOSE_SIGMA, GeometryFit, Layout, fit_geometry

SENSOR_RADIUS_M = 0.025
"""Where the starts put the sensors: 25 mm from the ball's centre (a hand-sized joint; the length
scale is nearly a gauge, see the module's note)."""
MAGNET_RADIUS_FRACTION = (0.3, 0.7)
"""The magnets' distance from the centre, as a fraction of the sensors' (drawn per start)."""
MAGNET_SIDE_FRACTION = 0.3
"""A start's magnets are cubes of this fraction of the sensors' radius (7.5 mm)."""
MAGNET_COUNTS = (1, 2, 3)
"""The magnet counts the starts cycle through."""
POLARIZATION_T = 1.3
"""NdFeB N42–N45 remanence; the fitted strength and the gains absorb the difference."""


@dataclass
class Start:
    geometry: Geometry
    cost: float  # Σ whitened squared residual after the linear sensor solve
    magnets: int
    label: str = ""


def shipped_starts(sensor_count: int) -> list[tuple[Geometry, str]]:
    """The shipped rigs' layouts as starts: each rig's magnets with every choice of
    ``sensor_count`` of its sensors (a joint of a known design with some sensors left off)."""
    from itertools import combinations

    from joint_calib.rig import load_rig, preset_names

    out: list[tuple[Geometry, str]] = []
    seen: set[bytes] = set()
    for name in preset_names():
        try:
            rig = load_rig(name)
        except Exception:  # noqa: BLE001 - a shipped rig that does not load is no start
            continue
        if rig.sim is None:
            continue
        geom = Geometry.from_rig(rig)
        for chosen in combinations(range(geom.sensor_count), sensor_count):
            pick = list(chosen)
            g = geom.replace(
                sensor_position_m=geom.sensor_position_m[pick],
                sensor_rotation=geom.sensor_rotation[pick],
                sensor_gain=geom.sensor_gain[pick],
                sensor_offset_mT=geom.sensor_offset_mT[pick],
            )
            key = np.round(np.r_[g.magnet_position_m.ravel(), g.sensor_position_m.ravel()], 6)
            if key.tobytes() in seen:
                continue
            seen.add(key.tobytes())
            out.append((g, f"{name}'s layout, sensors {pick}"))
    return out


def random_layout(sensor_count: int, magnets: int, rng: np.random.Generator) -> Geometry:
    """Magnets inside the ball and sensors on a sphere around it, at random; sensors unturned."""

    def directions(k: int) -> np.ndarray:
        v = rng.normal(size=(k, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    r_m = SENSOR_RADIUS_M * rng.uniform(*MAGNET_RADIUS_FRACTION)
    side = MAGNET_SIDE_FRACTION * SENSOR_RADIUS_M
    return Geometry(
        magnet_position_m=directions(magnets) * r_m,
        magnet_rotation=Rotation.random(magnets, random_state=rng).as_matrix(),
        magnet_dimension_m=np.full((magnets, 3), side),
        magnet_polarization_T=np.tile([0.0, 0.0, POLARIZATION_T], (magnets, 1)),
        sensor_position_m=directions(sensor_count) * SENSOR_RADIUS_M,
        sensor_rotation=np.tile(np.eye(3), (sensor_count, 1, 1)),
    )


def solve_sensors(
    geom: Geometry, rotation: np.ndarray, y: np.ndarray, ok: np.ndarray, sigma: np.ndarray
) -> tuple[Geometry, float]:
    """Each sensor's matrix ``A`` and offset ``o`` with ``y ≈ A B + o`` (``B`` the socket-frame
    field), by least squares; returned as the geometry's gains (``A``'s row norms), its
    ``sensor_rotation`` (``(diag(1/g) A)ᵀ``) and offsets, with the whitened cost."""
    b = field_mT(geom.replace(sensor_rotation=np.tile(np.eye(3), (geom.sensor_count, 1, 1))),
                 rotation)  # fmt: skip
    s = geom.sensor_count
    rot_s, gain, offset = np.empty((s, 3, 3)), np.ones((s, 3)), np.zeros((s, 3))
    cost = 0.0
    for k in range(s):
        rows = ok[:, k]
        if rows.sum() < 8:
            rot_s[k] = np.eye(3)
            continue
        x = np.c_[b[rows, k], np.ones(rows.sum())]  # (n, 4)
        coef, *_ = np.linalg.lstsq(x, y[rows, k], rcond=None)  # (4, 3)
        a = coef[:3].T
        g = np.maximum(np.linalg.norm(a, axis=1), 1e-9)
        rot_s[k] = (a / g[:, None]).T
        gain[k], offset[k] = g, coef[3]
        cost += float(np.sum(((x @ coef - y[rows, k]) / sigma[k]) ** 2))
    return geom.replace(sensor_rotation=rot_s, sensor_gain=gain, sensor_offset_mT=offset), cost


def draw_starts(
    rotation: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    sigma: np.ndarray,
    draws: int,
    rng: np.random.Generator,
) -> list[Start]:
    """``draws`` random layouts with their sensors solved, best (lowest cost) first."""
    out = []
    for i in range(draws):
        m = MAGNET_COUNTS[i % len(MAGNET_COUNTS)]
        geom, cost = solve_sensors(
            random_layout(y.shape[1], m, rng), rotation, y, ok, np.asarray(sigma)
        )
        out.append(Start(geom, cost, m, f"random start {i + 1}, {m} magnet(s)"))
    return sorted(out, key=lambda s: s.cost)


def fit_from_data(
    rotation: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    sigma: np.ndarray,
    step: np.ndarray | None,
    *,
    draws: int,
    keep: int,
    evaluations: int,
    seed: int,
    extra: list[tuple[Geometry, str]] = (),  # type: ignore[assignment]
    say: Callable[[str], None] | None = None,
) -> list[tuple[GeometryFit, Start]]:
    """Draw ``draws`` starts; fit the ``keep`` best per magnet count (each count gets its
    chance: a wrong count can look better before the fit) and every ``extra`` start (a known
    design, its sensor frames solved from the data); return the fits, best cost first."""
    rng = np.random.default_rng(seed)
    sigma = np.asarray(sigma)
    starts = draw_starts(rotation, y, ok, sigma, draws, rng)
    chosen: list[Start] = []
    for m in MAGNET_COUNTS:
        chosen += [s for s in starts if s.magnets == m][:keep]
    for geom, label in extra:
        solved, cost = solve_sensors(geom, rotation, y, ok, sigma)
        chosen.append(Start(solved, cost, geom.magnet_count, label))
    fits = []
    for i, st in enumerate(chosen):
        layout = Layout(st.geometry.magnet_count, st.geometry.sensor_count, dict(LOOSE_SIGMA))
        fit = fit_geometry(
            st.geometry,
            rotation,
            y,
            ok,
            sigma,
            step_mT=step,
            layout=layout,
            max_evaluations=evaluations,
        )
        fits.append((fit, st))
        if say is not None:
            say(
                f"  start {i + 1}/{len(chosen)} ({st.label}): residual "
                f"{math.sqrt(np.nanmean(fit.residual_std_mT**2)):.3g} mT"
            )
    return sorted(fits, key=lambda f: f[0].cost)
