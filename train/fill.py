"""Coverage fill: training readings at the poses a session did not reach, from the fitted layout.

Why: a learned model is only as good as the poses its train split covers. On 30 simulated minutes
of the default rig (three sessions, 5 minutes of CPU training each), the MLP's test error was
1.3–1.4× the bound at test poses within 5° of a train pose and 3.2–3.8× beyond; those 2–5 % of the
test rows took it from 1.4× to 1.62–1.67× over the split (the DVBF 1.6–1.7× → 1.9–2.0×). The
physics model fitted to the same train split held 1.1× there: a layout extrapolates where a
network cannot.

A fill window is a train window turned by one random rotation ``Δ``: poses ``Δ R_t``, readings
``y_t + f(Δ R_t) − f(R_t)`` with ``f`` the fitted layout's field, commanded targets shifted by the
angles' change. Only the layout's *difference* enters, so its absolute misfit cancels, and the
real reading's noise, quantisation, offsets and unmodelled fields carry over. What the fill does is
learned from the split itself and recorded in ``config.json`` (``coverage_fill``):

* **whether** — where the physics model, scored on val, beats kNN (the lookup of the train poses
  by their readings): a layout that does no better than the lookup within the data is no guide
  beyond it; and only in the joint's frame (the limits are joint angles);
* **how far** — the val split is a time block like test, so the farthest any val pose lies from
  every train pose is how far ``Δ`` reaches (9–15° on those sessions, as far as test went);
* **where** — at poses farther from every train pose than the median val pose is (1.4–1.5° there):
  nearer, the train rows cover; and inside the joint's limits;
* **how much** — :data:`FILL_SHARE` of the train windows.

``train --physics-fill off`` trains on the recorded rows alone; ``on`` fills even where the
physics model does not beat kNN, or the dataset's rig has no layout (then the layout is fitted from
the data first, which takes a minute or more).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any, cast, get_args

import numpy as np
from scipy.spatial import cKDTree

from joint_calib.errors import DatasetError, UserError
from joint_calib.field import field_mT
from joint_calib.rotations import euler_to_matrix, geodesic_angle_matrix, matrix_to_euler

from .data import Rows, window_ends
from .family import FitContext, SilentProgress
from .fit_records import FillMode, FillRecord
from .schedule import Budget, spread

MODES: tuple[str, ...] = get_args(FillMode)
FILL_SHARE = 0.25
"""Fill windows per train window."""
TIME_SHARE = 0.1
"""Under ``--max-minutes`` the fill (its physics fit, kNN) may take about this share of the fit's
time, or it is left out and says why: a network gains its last digits at the end of its cosine,
which a fill that eats the budget would cut. On 30 simulated minutes the whole fill took 7.8 s of a
5-minute budget's 255 s of fit; on 10^7 rows with one minute, it took most of the minute."""
MAX_WINDOWS = 50_000
"""At most this many fill windows: the draw's cost grows with them (8 candidate poses each), and a
split of that size (over 3 hours at 65 Hz) has covered more of the joint's range."""
TREE_ROWS = 200_000
"""The distances to the train poses are to at most this many of them (evenly spread; at 65 Hz
consecutive poses are a fraction of a degree apart, so a thinned hour still covers the same)."""
VAL_ROWS = 4000
"""Val rows the physics model is scored on (evenly spread) to decide whether it fills."""
CANDIDATES = 8
DRAW_ROUNDS = 4
"""Poses drawn within the limits per fill window wanted, and rounds of drawing (a joint that
covered most of its range leaves little room beyond its poses: its fill stays short)."""


def _chordal_to_deg(d: np.ndarray) -> np.ndarray:
    """Frobenius distance between rotation matrices → their geodesic angle (°)."""
    return np.degrees(2.0 * np.arcsin(np.clip(d / (2.0 * math.sqrt(2.0)), 0.0, 1.0)))


def _physics_val(model: Any, rows: Rows) -> tuple[float, float]:
    """The physics model's val geodesic RMSE and median (°) on evenly spread val rows. Its own
    scorer: train's sizes its val pieces and its per-row time on the models it scores, and a
    physics model scores far slower than the network that follows."""
    from .physics_family import PHYSICS

    val = np.flatnonzero((rows.split == "val") & rows.gt_valid)
    if len(val) == 0:
        return math.nan, math.nan
    pick = val[spread(len(val), VAL_ROWS)]
    pred = PHYSICS.predict(model, rows, rows.segment, pick, with_std=False)
    ang = np.degrees(geodesic_angle_matrix(pred.rotation[pick], rows.rotation[pick]))
    return float(np.sqrt(np.mean(ang**2))), float(np.median(ang))


def _mode(ctx: FitContext) -> FillMode:
    mode = str(getattr(ctx.settings, "physics_fill", "off"))
    if mode not in MODES:
        raise UserError(f"--physics-fill {mode}: expected {', '.join(MODES)}")
    return cast(FillMode, mode)


def _off(mode: FillMode, why: str) -> FillRecord:
    return FillRecord(mode=mode, used=False, reason=why)


def _dataset(ctx: FitContext) -> Any:
    """The dataset being trained on (its info, rig and limits)."""
    from joint_calib.calibrate.dataset import load_dataset

    return ctx.dataset if ctx.dataset is not None else load_dataset(ctx.dataset_path)


def plan(ctx: FitContext, ds: Any = None) -> tuple[Any, FillRecord, Any]:
    """The physics model to fill with (or ``None``), the record of why, and the baselines fitted
    to decide (``None`` where none were). ``ds``: the dataset, where the caller has it."""
    from joint_calib.calibrate.dataset_info import dataset_frame

    from .baselines import fit_baselines
    from .physics_family import PHYSICS, nominal_layout

    mode = _mode(ctx)
    if mode == "off":
        return None, _off(mode, "--physics-fill off"), None
    ds = ds if ds is not None else _dataset(ctx)
    frame = dataset_frame(ds.info)
    if frame != "joint" or ds.info.rig is None:
        why = (
            f"the ground truth is in the tracker's frame ({frame})"
            if frame != "joint"
            else "the dataset names no rig, so no joint limits"
        )
        if mode == "on":
            raise UserError(f"--physics-fill on: {why}; the fill needs joint angles and limits")
        return None, _off(mode, why), None
    if mode == "auto" and nominal_layout(ds, None, ctx.sensor_count).geometry is None:
        return None, _off(mode, "the dataset's rig has no magnet/sensor layout"), None
    fit_ctx = replace(
        ctx,
        arch=PHYSICS.arch({}),
        settings=replace(ctx.settings, rig=None),
        score_val=lambda m: _physics_val(m, ctx.rows),
        progress=SilentProgress(),
    )
    start = time.monotonic()
    allowance = TIME_SHARE * (ctx.deadline - ctx.t0)  # inf without a budget
    try:
        phys = PHYSICS.fit(fit_ctx)
    except DatasetError as exc:
        if mode == "on":
            raise
        return None, _off(mode, f"no physics model: {exc}"), None
    took = time.monotonic() - start
    if mode == "auto" and took > allowance:
        why = (
            f"its physics fit took {took:.0f} s, more than the {allowance:.0f} s (a tenth of the "
            "fit's time) the fill may take; a longer --max-minutes leaves it room"
        )
        return None, _off(mode, why), None
    bounded = math.isfinite(allowance)
    now = time.monotonic()
    baselines = fit_baselines(
        ctx.rows, Budget(now, start + max(allowance, took + 1.0)) if bounded else None
    )
    knn = next((b.val_rmse_deg for b in baselines[1] if b.name == "knn"), math.nan)
    record = FillRecord(
        mode=mode,
        used=True,
        reason="",
        physics_val_rmse_deg=phys.best_val_rmse_deg,
        knn_val_rmse_deg=knn if math.isfinite(knn) else None,
    )
    if mode == "auto" and not phys.best_val_rmse_deg < knn:
        return (
            None,
            record.model_copy(
                update={
                    "used": False,
                    "reason": f"the physics model's val error {phys.best_val_rmse_deg:.3g}° does "
                    f"not beat kNN's {knn:.3g}°",
                }
            ),
            baselines,
        )
    return phys.model, record, baselines


def fill_rows(
    rows: Rows,
    geometry: Any,
    limits: Any,
    euler: str,
    length: int,
    rng: np.random.Generator,
    share: float = FILL_SHARE,
    items: int | None = None,
) -> tuple[Rows, dict[str, Any]]:
    """``rows`` with fill windows of ``length`` rows appended to the train split (each its own
    episode and segment), ``share`` × ``items`` of them (the family's training items: windows
    ending at every row, or chunks that do not overlap; default every full window's end), and
    what was learned: the reach, the nearest distance filled, the windows drawn and kept."""
    tr = np.flatnonzero((rows.split == "train") & rows.gt_valid)
    val = np.flatnonzero((rows.split == "val") & rows.gt_valid)
    ends = window_ends(rows, "train", length)
    if len(tr) == 0 or len(val) == 0 or len(ends) == 0:
        return rows, {"reason": "no train windows or no val rows to learn the reach from"}

    def rot64(idx: np.ndarray) -> np.ndarray:
        return rows.rotation[idx].astype(np.float64)

    tree = cKDTree(rot64(tr[spread(len(tr), TREE_ROWS)]).reshape(-1, 9))
    val = val[spread(len(val), TREE_ROWS)]
    val_deg = _chordal_to_deg(tree.query(rot64(val).reshape(-1, 9))[0])
    reach, near = float(val_deg.max()), float(np.median(val_deg))
    learned = {"reach_deg": reach, "nearest_deg": near}
    if not reach > near:
        return rows, learned | {"reason": "every val pose is as near a train pose as the median"}
    count = len(ends) if items is None else items
    want = min(max(int(round(share * count)), 1), MAX_WINDOWS)
    # poses drawn evenly over the joint's limits, kept where they lie beyond the covered poses
    # but within the reach; each is a turn of its nearest train window. (Turning train poses in
    # random directions mostly lands back among them: on 30 simulated minutes 75 % of such
    # turns fell within 3° of a train pose and 1 % beyond 7°, where the error is largest.)
    ends_tree = ends[spread(len(ends), TREE_ROWS)]
    src_tree = cKDTree(rot64(ends_tree).reshape(-1, 9))
    lo, hi = np.asarray(limits.bounds(), dtype=float).T
    cut = 2.0 * math.sqrt(2.0) * math.sin(math.radians(reach) / 2.0)
    picked: list[np.ndarray] = []
    nearest: list[np.ndarray] = []
    got = 0
    for _ in range(DRAW_ROUNDS):
        q = lo + (hi - lo) * rng.uniform(size=(CANDIDATES * want, 3))
        q = q[limits.contains(q)]
        r = euler_to_matrix(q, euler)
        d, _ = tree.query(r.reshape(-1, 9), distance_upper_bound=cut)
        dist = _chordal_to_deg(np.where(np.isfinite(d), d, 4.0))
        keep = np.flatnonzero((dist > near) & (dist <= reach))[: want - got]
        picked.append(r[keep])
        nearest.append(src_tree.query(r[keep].reshape(-1, 9))[1])
        got += len(keep)
        if got >= want:
            break
    r_far = np.concatenate(picked)
    e = ends_tree[np.concatenate(nearest).astype(np.int64)]
    learned |= {"windows_drawn": want, "windows_kept": int(len(e))}
    if len(e) == 0:
        return rows, learned | {"reason": "no pose within the limits lies beyond the train poses"}
    turns = np.einsum("nij,nkj->nik", r_far, rot64(e))  # R_far R_srcᵀ
    src = (e[:, None] + np.arange(-length + 1, 1)[None]).reshape(-1)  # (K·L,) window rows
    turn_rows = np.repeat(turns, length, axis=0)
    r_src = rot64(src)
    r_new = np.einsum("nij,njk->nik", turn_rows, r_src)
    delta = field_mT(geometry, r_new) - field_mT(geometry, r_src)
    out = rows.take(src)
    out.field_mT = (rows.field_mT[src] + delta).astype(np.float32)
    out.rotation = r_new.astype(np.float32)
    q_new = matrix_to_euler(r_new, euler)
    out.target = (rows.target[src] + (q_new - rows.q[src])).astype(np.float32)
    out.q = q_new
    out.gt_valid = rows.gt_valid[src].copy()
    k = np.repeat(np.arange(len(e)), length)
    out.episode = int(rows.episode.max()) + 1 + k
    out.segment = int(rows.segment.max()) + 1 + k
    out.frame = np.tile(np.arange(length), len(e))
    out.split = np.full(len(src), "train", dtype=object)
    return concat(rows, out), learned


def concat(a: Rows, b: Rows) -> Rows:
    """The rows of ``a`` then ``b`` (each keeps its segment ids)."""
    return Rows(
        **{
            k: np.concatenate([getattr(a, k), getattr(b, k)]).astype(getattr(a, k).dtype)
            for k in a.__dataclass_fields__
        }
    )


_LAST: list[tuple[Rows, int, str, Rows, FillRecord, Any]] = []
"""The last fill (``--search`` fits a family several times on the same rows: fill them once)."""


def filled(ctx: FitContext, length: int, items: int) -> tuple[FitContext, FillRecord, Any]:
    """``ctx`` with fill windows of ``length`` rows in its train split where the physics model
    allows (see the module's docstring), :data:`FILL_SHARE` × ``items`` of them (the family's
    training items), the record of what was done, and the baselines fitted on the recorded rows
    to decide (``None`` where none were)."""
    mode = _mode(ctx)
    for rows_in, n, m, rows_out, rec, refs in _LAST:
        if rows_in is ctx.rows and n == length and m == mode:
            return (replace(ctx, rows=rows_out) if rec.used else ctx), rec, refs
    out, record, baselines = _filled(ctx, length, items)
    _LAST[:] = [(ctx.rows, length, mode, out.rows, record, baselines)]
    return out, record, baselines


def _filled(ctx: FitContext, length: int, items: int) -> tuple[FitContext, FillRecord, Any]:
    ds = _dataset(ctx)
    model, record, baselines = plan(ctx, ds)
    if model is None:
        ctx.progress.note(record.line())
        return ctx, record, baselines
    rng = np.random.default_rng([int(getattr(ctx.settings, "seed", 0)), 0xF111])
    rows, learned = fill_rows(
        ctx.rows, model.geometry, ds.rig.limits, ctx.euler, length, rng, items=items
    )
    record = record.model_copy(
        update={
            "reach_deg": learned.get("reach_deg"),
            "nearest_deg": learned.get("nearest_deg"),
            "windows": learned.get("windows_kept", 0),
            "window_rows": length,
        }
    )
    if rows is ctx.rows:
        record = record.model_copy(update={"used": False, "reason": learned["reason"]})
    ctx.progress.note(record.line())
    if not record.used:
        return ctx, record, baselines
    return replace(ctx, rows=rows), record, baselines
