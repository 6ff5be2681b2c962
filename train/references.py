"""Where a model stands: the baselines and the Cramér–Rao bound on the rows it is scored on.

``evaluate`` adds these to every table and ``--json``; ``train`` closes with one line from them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from joint_calib.calibrate.dataset import Dataset
from joint_calib.field import Geometry

from .baselines import Baseline, Features, fit_baselines, label
from .bound import ReadingNoise, bound_at, noise_for_dataset, rig_geometry, summary
from .data import Rows
from .metrics import EVAL_WARMUP, accuracy, eval_rows


def scored_rows(rows: Rows, split: str) -> tuple[Rows, np.ndarray]:
    """The split's rows and, within them, the rows every model is scored on."""
    sub = rows.take(np.flatnonzero(rows.split == split))
    return sub, eval_rows(sub, split, EVAL_WARMUP + 1)


def bound_reference(
    ds: Dataset,
    sub: Rows,
    idx: np.ndarray,
    noise: ReadingNoise | None = None,
    geometry: tuple[Geometry, str, ReadingNoise] | None = None,
) -> dict[str, Any]:
    """The one-reading bound at the scored rows' ground-truth poses (flagged sensors left out),
    for ``geometry`` (a fitted one, what it is and the noise it was fitted with), else the
    dataset's rig's layout."""
    from joint_calib.errors import UserError

    try:
        if geometry is not None:
            geom, note, fitted_noise = geometry
            noise = noise or fitted_noise
        else:
            geom, note = rig_geometry(ds.rig, ds.sensor_count)
        noise = noise or noise_for_dataset(ds)
    except (UserError, ValueError) as exc:
        return {"available": False, "reason": str(exc)}
    b = bound_at(geom, sub.rotation[idx].astype(np.float64), noise, sub.ok[idx])
    return {
        "available": True,
        **summary(b.rms_rad),
        "noise": noise.describe(),
        "sigma_mT": float(np.sqrt(np.mean(noise.sigma_mT**2))),
        "geometry": note,
    }


def references(
    ds: Dataset,
    rows: Rows,
    split: str,
    geometry: tuple[Geometry, str, ReadingNoise] | None = None,
    *,
    scored: np.ndarray | None = None,
    fitted_baselines: tuple[Features, list[Baseline]] | None = None,
) -> dict[str, Any]:
    """Baselines (fitted on train, set on val) and the bound, on ``split``'s scored rows (the
    bound for ``geometry`` where one is given, see :func:`bound_reference`). ``scored``: only
    these of the split's rows (positions among them: a model's subsample under a time budget);
    ``fitted_baselines``: :func:`fit_baselines`'s result, where it is already at hand."""
    sub, idx = scored_rows(rows, split)
    available = len(idx)
    if scored is not None:
        idx = np.asarray(scored, dtype=np.int64)
    feats, fitted = fitted_baselines or fit_baselines(rows)
    out: dict[str, Any] = {"split": split, "frames": int(len(idx)), "baselines": []}
    if scored is not None and len(idx) < available:
        out["rows_available"] = int(available)
    if len(idx) == 0:
        return out
    x = feats(sub.field_mT[idx], sub.ok[idx])
    truth, q = sub.rotation[idx].astype(np.float64), sub.q[idx]
    for b in fitted:
        out["baselines"].append(
            {
                "name": b.name,
                "label": label(b),
                "setting": b.setting,
                "val_geodesic_rmse_deg": b.val_rmse_deg,
                **_cut(b),
                "accuracy": accuracy(b.predict(x), truth, q, ds.euler),
            }
        )
    out["bound"] = bound_reference(ds, sub, idx, geometry=geometry)
    return out


def _cut(b: Baseline) -> dict[str, int]:
    """The rows a baseline was fitted and set on, where they are part of the split's."""
    out: dict[str, int] = {}
    if b.train_rows < b.train_rows_available:
        out |= {"train_rows": b.train_rows, "train_rows_available": b.train_rows_available}
    if b.val_rows < b.val_rows_available:
        out |= {"val_rows": b.val_rows, "val_rows_available": b.val_rows_available}
    return out


def _rmse(acc: dict[str, Any]) -> float:
    return float(acc.get("geodesic_deg", {}).get("rmse", math.nan))


def standing(model_accuracy: dict[str, Any], refs: dict[str, Any]) -> dict[str, Any]:
    """A model's RMSE against each baseline and the bound (same rows)."""
    rmse = _rmse(model_accuracy)
    out: dict[str, Any] = {"geodesic_rmse_deg": rmse, "beats": {}}
    for b in refs.get("baselines", []):
        out["beats"][b["name"]] = bool(rmse < _rmse(b["accuracy"]))
    bound = refs.get("bound", {})
    if bound.get("available") and bound.get("rms_deg"):
        out["over_bound"] = rmse / bound["rms_deg"]
    return out


def standing_text(kind: str, model_accuracy: dict[str, Any], refs: dict[str, Any]) -> str:
    """One clause for ``train``'s closing line: the bound ratio and the baselines beaten."""
    rmse = _rmse(model_accuracy)
    parts = []
    bound = refs.get("bound", {})
    if bound.get("available") and bound.get("rms_deg"):
        ratio = rmse / bound["rms_deg"]
        parts.append(f"{ratio:.2f}× the one-reading bound ({bound['rms_deg']:.3f}°)")
    base = {b["name"]: b for b in refs.get("baselines", [])}
    beaten = [b for b in base.values() if rmse < _rmse(b["accuracy"])]
    unbeaten = [b for b in base.values() if not rmse < _rmse(b["accuracy"])]
    if "knn" in base and not rmse < _rmse(base["knn"]["accuracy"]):
        parts.append(
            f"does NOT beat {base['knn']['label']} ({_rmse(base['knn']['accuracy']):.3g}°) on "
            "the same rows"
        )
        unbeaten = [b for b in unbeaten if b["name"] != "knn"]
    if beaten:
        parts.append(
            "beats " + ", ".join(f"{b['label']} ({_rmse(b['accuracy']):.3g}°)" for b in beaten)
        )
    if unbeaten:
        parts.append(
            "not " + ", ".join(f"{b['label']} ({_rmse(b['accuracy']):.3g}°)" for b in unbeaten)
        )
    return "; ".join(parts)


def flags(models: list[dict[str, Any]], refs: dict[str, Any]) -> list[str]:
    """Lines in words under the table: models that do not beat kNN, models below the bound."""
    lines = []
    base = {b["name"]: b for b in refs.get("baselines", [])}
    knn = base.get("knn")
    bound = refs.get("bound", {})
    for r in models:
        acc = r.get("accuracy", {})
        if not acc.get("frames"):
            continue
        name, rmse = r.get("label") or r["model"], _rmse(acc)
        if knn is not None and not rmse < _rmse(knn["accuracy"]):
            lines.append(
                f"{name} does not beat {knn['label']} on these rows: geodesic RMSE {rmse:.3g}° "
                f"vs {_rmse(knn['accuracy']):.3g}° — it has learned less than a lookup table of "
                "its own training data"
            )
        if bound.get("available") and bound.get("rms_deg") and rmse < bound["rms_deg"]:
            lines.append(
                f"{name} is below the one-reading bound ({rmse / bound['rms_deg']:.2f}×): it "
                "uses the history of readings, which one reading's bound does not cover"
            )
    if not bound.get("available", True):
        lines.append(f"no bound: {bound.get('reason')}")
    return lines
