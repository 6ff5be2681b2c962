"""``--search N``: hyper-parameters chosen on val by a small random search within the budget.

The budget (``--max-minutes``) is shared: :data:`SEARCH_SHARE` of it goes to ``N`` short trials
(trial 0 is the given settings; the others draw the learning rate, weight decay, batch size, input
noise, the DVBF's KL weight and the family's width and dropout around them, seeded by ``--seed``),
the rest to training the best trial's settings afresh with a full schedule. The model kept is
whichever of the two has the lower validation error; every trial is recorded in ``config.json``
(``search``).

A family without those knobs (the physics model fits in closed form) trains once.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from .family import FitContext, Fitted, ModelFamily
from .fit_records import SearchRecord, SearchSetting, SearchTrial

SEARCH_SHARE = 0.5
MIN_TRIAL_S = 10.0


def _draw(
    family: ModelFamily, base: Any, arch: dict[str, Any], rng: np.random.Generator
) -> tuple[Any, dict[str, Any]]:
    """One trial's settings and architecture, around the given ones."""
    st = copy.deepcopy(base)
    st.lr = float(base.lr * np.exp(rng.uniform(np.log(0.3), np.log(3.0))))
    st.weight_decay = float(rng.choice([0.0, 1e-3, 1e-2, 1e-1]))
    st.batch_size = int(max(8, round(base.batch_size * rng.choice([0.5, 1.0, 2.0]))))
    st.input_noise = float(rng.choice([0.0, 1.0, 2.0]))
    if family.uses_kl_weight:
        st.kl_weight = float(rng.choice([0.03, 0.1, 0.3, 1.0]))
    new = dict(arch)
    bounds = family.arch_bounds
    if "hidden" in arch:
        hidden = int(round(arch["hidden"] * rng.choice([0.5, 1.0, 2.0])))
        lo, hi = (bounds["hidden"].lo, bounds["hidden"].hi) if "hidden" in bounds else (1, 4096)
        new["hidden"] = int(min(max(hidden, lo), hi))
    if "dropout" in arch:
        new["dropout"] = float(rng.choice([0.0, 0.1, 0.2]))
    return st, family.arch(new)


def _describe(family: ModelFamily, st: Any, arch: dict[str, Any]) -> SearchSetting:
    return SearchSetting(
        lr=st.lr,
        weight_decay=st.weight_decay,
        batch_size=st.batch_size,
        input_noise=st.input_noise,
        kl_weight=st.kl_weight if family.uses_kl_weight else None,
        arch=dict(arch),
    )


def fit_with_search(family: ModelFamily, ctx: FitContext) -> Fitted:
    """Trials, then the best trial's settings trained on the rest of the budget."""
    st = ctx.settings
    n = int(st.search)
    budget = st.max_minutes * 60
    tunable = getattr(family, "default_lr", None) is not None
    if not tunable or n < 1:
        ctx.progress.note(f"--search: model {family.name} has no settings to search; training once")
        return family.fit(ctx)
    per_trial = SEARCH_SHARE * budget / n
    if per_trial < MIN_TRIAL_S:
        n = max(1, int(SEARCH_SHARE * budget // MIN_TRIAL_S))
        per_trial = SEARCH_SHARE * budget / n
        ctx.progress.note(f"--search: {n} trials fit the budget ({per_trial:.0f} s each)")
    rng = np.random.default_rng([st.seed, 0x5EA2C4])
    trials: list[SearchTrial] = []
    best: tuple[float, Fitted, Any, dict[str, Any]] | None = None
    for i in range(n):
        t_st, t_arch = (
            (copy.deepcopy(st), dict(ctx.arch)) if i == 0 else _draw(family, st, ctx.arch, rng)
        )
        t_st.max_minutes = per_trial / 60
        t_st.search = 0
        start = time.monotonic()
        t_ctx = replace(ctx, settings=t_st, arch=t_arch, t0=start, deadline=start + per_trial)
        fitted = family.fit(t_ctx)
        val = fitted.best_val_rmse_deg
        trials.append(
            SearchTrial(**dict(_describe(family, t_st, t_arch)), val_geodesic_rmse_deg=val)
        )
        ctx.progress.note(f"trial {i + 1}/{n}: val {val:.3f}° ({_short(family, t_st, t_arch)})")
        if math.isfinite(val) and (best is None or val < best[0]):
            best = (val, fitted, t_st, t_arch)
    if best is None:
        return family.fit(ctx)
    val, fitted, b_st, b_arch = best
    left = ctx.deadline - time.monotonic()
    final_val = math.nan
    if left > MIN_TRIAL_S:
        f_st = copy.deepcopy(b_st)
        f_st.max_minutes = left / 60
        start = time.monotonic()
        f_ctx = replace(ctx, settings=f_st, arch=b_arch, t0=start, deadline=ctx.deadline)
        final = family.fit(f_ctx)
        final_val = final.best_val_rmse_deg
        ctx.progress.note(f"best settings trained for {left:.0f} s: val {final_val:.3f}°")
        if math.isfinite(final_val) and final_val <= val:
            fitted, val = final, final_val
    fitted.arch_searched = dict(b_arch)
    fitted.config = fitted.config.model_copy(
        update={
            "search": SearchRecord(
                trials=trials,
                best=_describe(family, b_st, b_arch),
                final_val_geodesic_rmse_deg=final_val,
                kept="final" if fitted.best_val_rmse_deg == final_val else "trial",
            ),
        }
    )
    fitted.best_val_rmse_deg = val
    return fitted


def _short(family: ModelFamily, st: Any, arch: dict[str, Any]) -> str:
    parts = [f"lr {st.lr:.2g}", f"wd {st.weight_decay:g}", f"batch {st.batch_size}"]
    parts.append(f"noise {st.input_noise:g}")
    if family.uses_kl_weight:
        parts.append(f"kl {st.kl_weight:g}")
    parts += [f"{k} {arch[k]}" for k in ("hidden", "dropout") if k in arch]
    return ", ".join(parts)
