"""A start for the physics model's geometry fit when nobody wrote the joint's layout down.

Dipole pursuit (:func:`dipole_starts`): one magnet first — the best of many random draws of its
place and the sensors' (each draw's moment and every sensor's linear part solved by least
squares), searched locally — then one more magnet at a time, its place screened with the others
kept, all searched together; every stage (1, 2, 3 magnets) is a start. Everything a sensor adds
that is linear in the field — its rotation, per-axis gains, cross-axis coupling and offset, a
general 3 × 3 matrix and a vector — is solved exactly at every step, so the nonlinear search only
ever guesses positions and moments. The starts are turned into cubes and fitted
(:func:`joint_calib.train.physics.fit_geometry`, with the loose prior
:data:`~joint_calib.train.physics.LOOSE_SIGMA`) on a sample of the train readings, and the
caller picks among the fitted ones on val.

The frame is whatever the ground truth's is: a tracker's pose with the mounting rotations still
in it is fitted as well as the joint's own (the layout absorbs them: magnets turned by ``Y⁻¹``,
sensors by ``X``), which is why nothing here assumes where the magnets sit.

Length scale: a magnet's field far from it is a dipole's, unchanged when every length grows by
``λ`` and every moment by ``λ³``, so the absolute size is a gauge the data barely fix; the starts
put the sensors on a sphere of :data:`SENSOR_RADIUS_M` and the magnets inside it
(:data:`MAGNET_RADIUS_FRACTION`).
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
MAGNET_COUNTS = (1, 2, 3)
"""The magnet counts the pursuit stops at to give a start."""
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


# ---- dipole search: positions and moments, each sensor's linear part solved exactly ---------
#
# Far enough from a magnet its field is a dipole's, linear in the moment: a reading of sensor k is
# ``A_k Σ_m D(s_k − R p_m) R w_m + o_k`` (``D`` the dipole kernel, ``w_m`` the moment in the ball
# frame, ``A_k`` the sensor's matrix: its rotation, gains and coupling, ``o_k`` its offset). For
# guessed positions the moments follow by alternating least squares (``A`` given ``w``, ``w``
# given ``A``: both linear), which screens a draw; the best draws are then searched locally over
# positions and moments with ``A_k``, ``o_k`` solved exactly at every step (variable
# projection), and the cubes' exact field takes over from there.

DIPOLE_MT = 1e3 / (4 * math.pi)
"""``B = DIPOLE_MT · (3 r̂ r̂ᵀ − I) w / |r|³`` in mT, for a moment ``w = J·V`` in T·m³."""
MOMENT_UNIT = 1e-6
"""The search's moment unit, T·m³ (a 10 mm NdFeB cube holds 1.3e-6)."""
SCREEN_PER_START = 60
"""Random position draws screened (their moments by alternating least squares) per search."""
SCREEN_ROUNDS = 6
STARTS_PER_PURSUIT = 3
"""``fit_from_data``'s ``draws`` (``train``'s ``init_starts``, 24 by default) buys one dipole
pursuit per this many (8 by default: a pursuit lands in the field's basin about half the time,
and the caller chooses on val)."""
SEARCH_EVALUATIONS = 40
"""Evaluations of one local search (a finite-difference Jacobian each)."""
SEARCH_READINGS = 300
"""Readings the screening and the search use (the fit then uses the caller's sample)."""


def dipole_features(magnet_m: np.ndarray, sensor_m: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``F (n, S, M, 3, 3)``: ``F[i, k, m] · w`` is the socket-frame field at sensor ``k`` of a
    dipole ``w`` (ball frame) at ``magnet_m[m]``, the ball turned by ``rotation[i]``."""
    q = np.einsum("nij,mj->nmi", rotation, magnet_m)
    r = sensor_m[None, :, None, :] - q[:, None, :, :]
    d = np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-4)
    u = r / d
    kernel = (3 * u[..., :, None] * u[..., None, :] - np.eye(3)) * (DIPOLE_MT / d[..., None] ** 3)
    return np.einsum("nkmij,njl->nkmil", kernel, rotation)


def _sensor_fit(b: np.ndarray, y: np.ndarray, ok: np.ndarray, sigma: np.ndarray) -> tuple:
    """Per sensor ``y ≈ A b + o`` by least squares: the coefficients ``(S, 4, 3)`` and the
    whitened residuals ``(n, S, 3)`` (unused readings 0)."""
    n, s = b.shape[:2]
    coef = np.zeros((s, 4, 3))
    res = np.zeros((n, s, 3))
    for k in range(s):
        x = np.c_[b[:, k], np.ones(n)]
        rows = ok[:, k]
        coef[k] = np.linalg.lstsq(x[rows], y[rows, k], rcond=None)[0]
        res[:, k] = np.where(rows[:, None], (x @ coef[k] - y[:, k]) / sigma[k], 0.0)
    return coef, res


def _moments_als(
    feats: np.ndarray, y: np.ndarray, ok: np.ndarray, sigma: np.ndarray, w: np.ndarray, rounds: int
) -> tuple[np.ndarray, float]:
    """Alternating least squares for the moments ``w (M, 3)`` at fixed positions."""
    n, s, m = feats.shape[:3]
    cost = math.inf
    for _ in range(rounds):
        coef, res = _sensor_fit(np.einsum("nkmij,mj->nki", feats, w), y, ok, sigma)
        cost = float(np.sum(res**2))
        a = np.swapaxes(coef[:, :3], 1, 2)  # (S, 3, 3): reading ← field
        # y − o = Σ_m A_k F_km w_m: linear in w
        design = np.einsum("kci,nkmij->nkcmj", a, feats) / sigma[None, :, :, None, None]
        target = (y - coef[None, :, 3]) / sigma[None]
        use = np.repeat(ok[:, :, None], 3, axis=2).ravel()
        sol = np.linalg.lstsq(design.reshape(-1, 3 * m)[use], target.ravel()[use], rcond=None)[0]
        w = sol.reshape(m, 3)
        w = w / max(float(np.linalg.norm(w, axis=1).mean()), 1e-30)  # the scale is the gains'
    return w, cost


def _unpack(theta: np.ndarray, magnets: int, sensors: int) -> tuple[np.ndarray, ...]:
    """Positions (from mm) and moments from the search vector."""
    p = 1e-3 * theta[: 3 * magnets].reshape(magnets, 3)
    s = 1e-3 * theta[3 * magnets : 3 * (magnets + sensors)].reshape(sensors, 3)
    w = theta[3 * (magnets + sensors) :].reshape(magnets, 3)
    return p, s, w


def search_dipoles(
    theta: np.ndarray,
    magnets: int,
    rotation: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    sigma: np.ndarray,
    evaluations: int = SEARCH_EVALUATIONS,
) -> tuple[np.ndarray, float]:
    """Local search of positions (mm) and moments with each sensor's ``A``, ``o`` solved exactly;
    the mean sensor radius is held near :data:`SENSOR_RADIUS_M` and the mean moment near 1
    (a dipole's length scale and the moments' against the gains are gauges)."""
    from scipy.optimize import least_squares

    weight = math.sqrt(ok.sum())
    sensors = y.shape[1]

    def fun(t: np.ndarray) -> np.ndarray:
        p, s, w = _unpack(t, magnets, sensors)
        b = np.einsum("nkmij,mj->nki", dipole_features(p, s, rotation), w)
        _, res = _sensor_fit(b, y, ok, sigma)
        radius = np.linalg.norm(s, axis=1).mean() / SENSOR_RADIUS_M - 1
        scale = np.linalg.norm(w, axis=1).mean() - 1
        return np.r_[res.ravel(), weight * radius, weight * scale]

    sol = least_squares(fun, theta, method="trf", diff_step=1e-4, max_nfev=evaluations)
    return sol.x, float(np.sum(sol.fun[:-2] ** 2))


def _draw_positions(magnets: int, sensors: int, rng: np.random.Generator) -> np.ndarray:
    def directions(k: int) -> np.ndarray:
        v = rng.normal(size=(k, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    r_m = SENSOR_RADIUS_M * rng.uniform(*MAGNET_RADIUS_FRACTION, (magnets, 1))
    return np.r_[
        (directions(magnets) * r_m).ravel(), (directions(sensors) * SENSOR_RADIUS_M).ravel()
    ]


def dipole_layout(
    theta: np.ndarray, magnets: int, sensor_count: int, live: np.ndarray, rng: np.random.Generator
) -> Geometry:
    """Cubes of :data:`POLARIZATION_T` holding the searched moments (smaller where a sensor
    comes close) at the searched positions; sensors unturned (their matrices are solved next)."""
    p, s_live, w = _unpack(theta, magnets, len(live))
    w = w * MOMENT_UNIT
    sensor_m = np.empty((sensor_count, 3))
    v = rng.normal(size=(sensor_count, 3))
    sensor_m[:] = v / np.linalg.norm(v, axis=1, keepdims=True) * SENSOR_RADIUS_M
    sensor_m[live] = s_live
    strength = np.maximum(np.linalg.norm(w, axis=1), 1e-15)
    closest = np.linalg.norm(s_live, axis=1).min() - np.linalg.norm(p, axis=1)
    side = np.minimum(np.cbrt(strength / POLARIZATION_T), 0.8 * np.maximum(closest, 1e-3))
    turns = np.stack(
        [
            Rotation.align_vectors(w[k][None], [[0.0, 0.0, 1.0]])[0].as_matrix()
            for k in range(magnets)
        ]
    )
    return Geometry(
        magnet_position_m=p,
        magnet_rotation=turns,
        magnet_dimension_m=np.repeat(side[:, None], 3, axis=1),
        magnet_polarization_T=np.c_[np.zeros((magnets, 2)), strength / side**3],
        sensor_position_m=sensor_m,
        sensor_rotation=np.tile(np.eye(3), (sensor_count, 1, 1)),
    )


def _screen_magnet(
    theta: np.ndarray,
    magnets: int,
    rot: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    sigma: np.ndarray,
    draws: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, float]:
    """One more magnet for a searched layout of ``magnets``: ``draws`` random places for it
    (the others and the sensors kept), every moment by alternating least squares, the best."""
    p, s, w = _unpack(theta, magnets, y.shape[1])
    best = None
    for _ in range(draws):
        v = rng.normal(size=3)
        new = v / np.linalg.norm(v) * SENSOR_RADIUS_M * rng.uniform(*MAGNET_RADIUS_FRACTION)
        pm = np.r_[p, new[None]]
        w0 = np.r_[w, rng.normal(size=(1, 3))]
        w1, c = _moments_als(dipole_features(pm, s, rot), y, ok, sigma, w0, SCREEN_ROUNDS)
        if best is None or c < best[0]:
            best = (c, np.r_[1e3 * pm.ravel(), 1e3 * s.ravel(), w1.ravel()])
    assert best is not None
    return best[1], best[0]


def dipole_starts(
    rotation: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    sigma: np.ndarray,
    searches: int,
    rng: np.random.Generator,
    say: Callable[[str], None] | None = None,
) -> list[Start]:
    """Dipole pursuit, ``searches`` times over: one magnet (the best of
    :data:`SCREEN_PER_START` random draws of it and the sensors, searched locally), then one more
    magnet at a time up to the largest of :data:`MAGNET_COUNTS` (its place screened with the
    others kept, then all searched together); every stage is a start, as cube geometries with
    their sensors solved, best (lowest cost) first."""
    sigma = np.asarray(sigma)
    live = np.flatnonzero(ok.mean(axis=0) >= 0.2)
    if len(live) == 0:
        return []
    pick = np.unique(np.linspace(0, len(rotation) - 1, min(len(rotation), SEARCH_READINGS)).round()
                     .astype(int))  # fmt: skip
    rot_s, y_s, ok_s, sig = rotation[pick], y[pick][:, live], ok[pick][:, live], sigma[live]
    few = slice(None, None, 2)  # screening on every other reading
    dof = max(int(ok_s.sum()) * 3, 1)
    out = []
    for i in range(searches):
        best = None
        for _ in range(SCREEN_PER_START):
            pos = _draw_positions(1, len(live), rng)
            p, s, _ = _unpack(np.r_[pos, np.zeros(3)], 1, len(live))
            feats = dipole_features(p, s, rot_s[few])
            w, c = _moments_als(feats, y_s[few], ok_s[few], sig, rng.normal(size=(1, 3)),
                                SCREEN_ROUNDS)  # fmt: skip
            if best is None or c < best[0]:
                best = (c, np.r_[pos, w.ravel()])
        assert best is not None
        th = best[1]
        for m in range(1, max(MAGNET_COUNTS) + 1):
            if m > 1:
                th, _ = _screen_magnet(th, m - 1, rot_s[few], y_s[few], ok_s[few], sig,
                                       SCREEN_PER_START, rng)  # fmt: skip
            th, cost = search_dipoles(th, m, rot_s, y_s, ok_s, sig)
            if m not in MAGNET_COUNTS:
                continue
            geom = dipole_layout(th, m, y.shape[1], live, rng)
            solved, cube_cost = solve_sensors(geom, rotation, y, ok, sigma)
            if not math.isfinite(cube_cost):
                continue
            label = f"dipole pursuit {i + 1}, {m} magnet(s)"
            if say is not None:
                cubes = math.sqrt(cube_cost / max(int(ok[:, live].sum()) * 3, 1))
                say(f"  {label}: searched {math.sqrt(cost / dof):.3g} σ, as cubes {cubes:.3g} σ")
            out.append(Start(solved, cube_cost, m, label))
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
    """Dipole pursuits (:func:`dipole_starts`, one per :data:`STARTS_PER_PURSUIT` of
    ``draws``); fit the best start of each magnet count (a wrong count can look better before
    the fit), the ``keep`` best overall, and every ``extra`` start (a known design, its sensor
    frames solved from the data); return the fits, best cost first."""
    rng = np.random.default_rng(seed)
    sigma = np.asarray(sigma)
    starts = dipole_starts(
        rotation, y, ok, sigma, max(1, draws // STARTS_PER_PURSUIT), rng, say=say
    )
    chosen: list[Start] = []
    for m in MAGNET_COUNTS:
        chosen += [s for s in starts if s.magnets == m][:1]
    chosen += [s for s in starts[:keep] if all(s is not c for c in chosen)]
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
