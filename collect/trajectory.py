"""Joint trajectories: where the recorder commands the joint, as a function of time.

A trajectory is a piecewise-linear path through waypoints drawn inside the rig's limits. Between
two waypoints every joint moves linearly; the segment lasts as long as the joint with the farthest
to go needs at ``max_speed``, so no joint ever exceeds the bound. At each waypoint the joint may
dwell (a pause drawn uniformly from the ``dwell`` range). Two ways of choosing the next waypoint:

* :class:`RandomWalk` — the paper's open-loop random walk: a target drawn uniformly inside the
  limits (rejection sampling inside a polygon limit).
* :class:`Coverage` — the robot's own generator preferred targets far from where the joint had
  already been. Here: draw ``coverage_candidates`` feasible targets and take the one whose path
  crosses the least-visited part of the workspace, per second of travel (a visit-time grid over
  the limit box, in units normalised by each angle's range).

Waypoints are generated lazily in fixed-size batches from one seeded generator, so
``targets(t)`` is deterministic per seed whatever order or chunking the times are asked in, and a
query an hour ahead costs only the waypoints up to that hour (about one per second).

Time ``t_s`` is seconds since the trajectory started (the recorder's session start); negative
times give the start pose.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from joint_calib.rig import BoxLimits, PolygonLimits, Range, Rig, points_in_polygon

Limits = BoxLimits | PolygonLimits

_STREAM_TRAJECTORY = 0x7A1  # seed-sequence key: the trajectory's own random stream
_BATCH = 32  # waypoints generated per extension (fixed: results do not depend on query pattern)


# ---- sampling inside the limits -----------------------------------------------------------------


def sample_inside(
    limits: Limits, rng: np.random.Generator, n: int, *, max_rounds: int = 10_000
) -> np.ndarray:
    """``n`` joint angles ``(n, 3)`` uniform inside ``limits`` (rejection sampling for polygons)."""
    lo, hi = limits.bounds()[:, 0], limits.bounds()[:, 1]
    if isinstance(limits, BoxLimits):
        return lo + (hi - lo) * rng.random((n, 3))
    poly = np.asarray(limits.q0q1, dtype=float)
    out: list[np.ndarray] = []
    have = 0
    for _ in range(max_rounds):
        # the polygon's share of its bounding box bounds how many draws a round needs
        cand = lo + (hi - lo) * rng.random((max(2 * (n - have), 16), 3))
        keep = cand[points_in_polygon(cand[:, :2], poly)]
        out.append(keep)
        have += len(keep)
        if have >= n:
            return np.concatenate(out)[:n]
    raise ValueError("polygon limits are too thin to sample inside; widen limits.q0q1")


def polygon_is_convex(polygon: np.ndarray) -> bool:
    """True if the (q0, q1) polygon is convex (either winding)."""
    p = np.asarray(polygon, dtype=float)
    e = np.roll(p, -1, axis=0) - p
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    cross = cross[np.abs(cross) > 1e-12]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def segments_inside(
    start: np.ndarray, ends: np.ndarray, limits: Limits, *, convex: bool | None = None
) -> np.ndarray:
    """For each row of ``ends`` ``(K, 3)``: does the straight segment from ``start`` stay inside?

    Box and convex polygon limits contain every segment between inside points; a concave polygon
    is checked exactly: the segment must not properly cross any edge, and its midpoint must lie
    inside (that rules out segments running through a notch between two vertices).
    """
    ends = np.atleast_2d(ends)
    inside = limits.contains(ends)
    if convex is None:
        convex = isinstance(limits, BoxLimits) or polygon_is_convex(np.asarray(limits.q0q1))
    if convex:
        return inside
    assert isinstance(limits, PolygonLimits), "a box is convex"
    poly = np.asarray(limits.q0q1, dtype=float)
    a = np.asarray(start, dtype=float)[:2]
    b = ends[:, :2]
    c, d = poly, np.roll(poly, -1, axis=0)

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    A, B = a[None, None, :], b[:, None, :]
    C, D = c[None, :, :], d[None, :, :]
    o1, o2 = orient(A, B, C), orient(A, B, D)
    o3, o4 = orient(C, D, A), orient(C, D, B)
    eps = 1e-12
    crosses = ((o1 > eps) & (o2 < -eps) | (o1 < -eps) & (o2 > eps)) & (
        (o3 > eps) & (o4 < -eps) | (o3 < -eps) & (o4 > eps)
    )
    mid = 0.5 * (a[None, :] + b)
    return inside & ~crosses.any(axis=1) & points_in_polygon(mid, poly, 1e-9)


# ---- trajectories ---------------------------------------------------------------------------


class Trajectory(ABC):
    """A piecewise-linear joint trajectory with lazily generated waypoints.

    Knots ``(time_s, q)``: each waypoint contributes an arrival knot and, if it dwells, a
    departure knot at the same angles. ``targets`` interpolates linearly between knots.
    """

    kind: str = "trajectory"

    def __init__(self, limits: Limits, *, max_speed: float, dwell: Range, seed: int):
        if max_speed <= 0:
            raise ValueError("max_speed must be > 0")
        self.limits = limits
        self.max_speed = float(max_speed)
        self.dwell = dwell
        self.seed = int(seed)
        self._rng = np.random.default_rng(
            np.random.SeedSequence([_seed_key(seed), _STREAM_TRAJECTORY])
        )
        self._lock = threading.Lock()
        self._convex = isinstance(limits, BoxLimits) or polygon_is_convex(np.asarray(limits.q0q1))
        self._pool = np.empty((0, 3))
        start = self._first_point()
        self._t = np.zeros(1)
        self._q = start[None, :].copy()
        self._n = 1  # knots in use (arrays grow by doubling)
        self._cur = start
        self._waypoints = 1

    def start_at(self, q: np.ndarray) -> bool:
        """Start from ``q`` (the robot's measured joint state) instead of the seed's first point,
        so a session on hardware begins where the joint is. Only before any target was asked
        for, and only from inside the limits; returns whether it did."""
        q = np.asarray(q, dtype=float).reshape(3)
        with self._lock:
            if self._n != 1 or not np.isfinite(q).all() or not self.limits.contains(q[None])[0]:
                return False
            self._q[0] = q
            self._cur = q.copy()
        return True

    # -- subclasses choose the next target
    def _first_point(self) -> np.ndarray:
        return self._inside(1)[0]

    def _inside(self, n: int) -> np.ndarray:
        """The next ``n`` uniform points inside the limits (drawn ahead in pools: fewer calls)."""
        if len(self._pool) < n:
            self._pool = np.concatenate(
                [self._pool, sample_inside(self.limits, self._rng, max(256, n))]
            )
        out, self._pool = self._pool[:n], self._pool[n:]
        return out

    def _reachable(self, current: np.ndarray, cand: np.ndarray) -> np.ndarray:
        return segments_inside(current, cand, self.limits, convex=self._convex)

    @abstractmethod
    def _next_target(self, current: np.ndarray) -> np.ndarray: ...

    def _visited(self, path: np.ndarray, seconds: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Hook: the joint will spend ``seconds[i]`` around ``path[i]`` (Coverage keeps counts)."""

    # -- knots
    def _push(self, t: float, q: np.ndarray) -> None:
        if self._n == len(self._t):
            self._t = np.concatenate([self._t, np.empty_like(self._t)])
            self._q = np.concatenate([self._q, np.empty_like(self._q)])
        self._t[self._n] = t
        self._q[self._n] = q
        self._n += 1

    def _extend(self, t_until: float) -> None:
        with self._lock:
            while self._t[self._n - 1] < t_until:
                for _ in range(_BATCH):
                    self._add_waypoint()

    def _add_waypoint(self) -> None:
        cur = self._cur
        target = self._next_target(cur)
        duration = float(np.max(np.abs(target - cur))) / self.max_speed
        t0 = self._t[self._n - 1]
        self._push(t0 + duration, target)
        dwell = (
            float(self._rng.uniform(self.dwell.min, self.dwell.max)) if self.dwell.max > 0 else 0.0
        )
        if dwell > 0:
            self._push(t0 + duration + dwell, target)
        steps = max(2, int(np.ceil(duration * 20)))
        s = (np.arange(steps) + 0.5) / steps
        self._visited(
            np.concatenate([cur + s[:, None] * (target - cur), target[None, :]]),
            np.concatenate([np.full(steps, duration / steps), [dwell]]),
        )
        self._cur = target
        self._waypoints += 1

    # -- public API
    def targets(self, t_s: np.ndarray) -> np.ndarray:
        """Commanded joint angles ``(N, 3)`` (rad) at times ``t_s`` (s since the start)."""
        t = np.asarray(t_s, dtype=float).reshape(-1)
        if len(t) == 0:
            return np.zeros((0, 3))
        if not np.all(np.isfinite(t)):
            raise ValueError("trajectory times must be finite")
        self._extend(float(t.max()))
        kt, kq = self._t[: self._n], self._q[: self._n]
        # searchsorted + linear blend (np.interp per joint would do the search three times)
        i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, self._n - 2)
        span = kt[i + 1] - kt[i]
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(span > 0, (t - kt[i]) / span, 1.0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        return kq[i] + w * (kq[i + 1] - kq[i])

    def waypoints(self, until_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Knot times ``(K,)`` and angles ``(K, 3)`` covering ``[0, until_s]``."""
        self._extend(until_s)
        k = int(np.searchsorted(self._t[: self._n], until_s, side="right")) + 1
        k = min(k, self._n)
        return self._t[:k].copy(), self._q[:k].copy()

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "seed": self.seed,
            "max_speed": self.max_speed,
            "dwell": [self.dwell.min, self.dwell.max],
        }


class RandomWalk(Trajectory):
    """The paper's random walk: uniform targets inside the limits, linear moves, optional dwell."""

    kind = "random-walk"

    def _next_target(self, current: np.ndarray) -> np.ndarray:
        if self._convex:  # every segment between inside points stays inside
            return self._inside(1)[0]
        for _ in range(10_000):
            cand = self._inside(8)
            ok = self._reachable(current, cand)
            if ok.any():
                return cand[int(np.argmax(ok))]
        raise ValueError("no reachable target found inside the limits")


class Coverage(Trajectory):
    """Coverage-seeking walk: of ``candidates`` feasible targets, take the path through the
    least-visited cells per second of travel.

    The workspace box is normalised to the unit cube and split into ``grid``³ cells; the grid
    accumulates the seconds the planned path spends in each cell. A candidate path's score is the
    mean of ``1 / (1 + visit_s / cell_s)`` along it (``cell_s`` = time to cross one cell at
    ``max_speed``), so paths into fresh territory win, whatever their length; ties between equally
    fresh paths go to the longer one (it explores more per segment).
    """

    kind = "coverage"

    def __init__(
        self,
        limits: Limits,
        *,
        max_speed: float,
        dwell: Range,
        seed: int,
        candidates: int = 64,
        grid: int = 8,
    ):
        self.candidates = int(candidates)
        self.grid = int(grid)
        b = limits.bounds()
        self._lo = b[:, 0]
        self._span = np.maximum(b[:, 1] - b[:, 0], 1e-9)
        self._visits = np.zeros(self.grid**3)
        self._cell_s = float(np.min(self._span) / self.grid / max_speed)
        super().__init__(limits, max_speed=max_speed, dwell=dwell, seed=seed)

    def _cells(self, q: np.ndarray) -> np.ndarray:
        g = self.grid
        u = np.clip(((q - self._lo) / self._span * g).astype(int), 0, g - 1)
        return (u[..., 0] * g + u[..., 1]) * g + u[..., 2]

    def _visited(self, path: np.ndarray, seconds: np.ndarray) -> None:
        np.add.at(self._visits, self._cells(path), seconds)

    def _next_target(self, current: np.ndarray) -> np.ndarray:
        cand = np.empty((0, 3))
        for _ in range(10_000):
            more = self._inside(self.candidates)
            cand = np.concatenate(
                [cand, more if self._convex else more[self._reachable(current, more)]]
            )
            if len(cand) >= self.candidates:
                break
        if len(cand) == 0:
            raise ValueError("no reachable target found inside the limits")
        cand = cand[: self.candidates]
        m = 2 * self.grid  # samples per path: about two per cell crossed along the longest axis
        s = (np.arange(m) + 0.5) / m
        pts = current[None, None, :] + s[None, :, None] * (cand - current)[:, None, :]
        fresh = 1.0 / (1.0 + self._visits[self._cells(pts)] / self._cell_s)
        length = np.max(np.abs((cand - current) / self._span), axis=1)
        score = fresh.mean(axis=1) + 1e-3 * length
        return cand[int(np.argmax(score))]

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"candidates": self.candidates, "grid": self.grid}


def make_trajectory(rig: Rig, seed: int) -> Trajectory:
    """The trajectory the rig asks for (``trajectory.kind``), seeded."""
    cfg = rig.trajectory
    if cfg.kind == "coverage":
        return Coverage(
            rig.limits,
            max_speed=cfg.max_speed,
            dwell=cfg.dwell,
            seed=seed,
            candidates=cfg.coverage_candidates,
            grid=cfg.coverage_grid,
        )
    return RandomWalk(rig.limits, max_speed=cfg.max_speed, dwell=cfg.dwell, seed=seed)


def _seed_key(seed: int) -> int:
    # SeedSequence wants non-negative entropy; keep negative seeds distinct from positive ones.
    seed = int(seed)
    return seed if seed >= 0 else (1 << 64) + seed
