"""``evaluate``'s work: one or more model directories on one dataset split, beside the baselines
and the bound, with what the table must say about each model in words."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.calibrate.dataset import Dataset, load_dataset
from joint_calib.calibrate.dataset_info import dataset_frame
from joint_calib.errors import DatasetError, UserError

from . import model_dir as md
from .compat import check_compatible
from .data import Rows, rows_from_dataset
from .evaluate import evaluate, peak_ratio
from .model_dir import ModelConfig, load_model
from .physics_family import bound_layout
from .predict import dataset_identity
from .progress import StepProgress
from .references import references, standing


@dataclass(frozen=True)
class EvaluateOptions:
    """What to measure beside accuracy (``evaluate``'s options)."""

    events: int = 20  # injected events per fault kind; 0 = no robustness
    spike_mT: float = 20.0
    seed: int = 0
    with_speed: bool = True
    speed_readings: int = 3000

    def check(self) -> None:
        """numpy/torch would crash on these far into the run, or quietly skip what was asked."""
        if self.events < 0:
            raise UserError(f"--events {self.events}: expected 0 (skip robustness) or more")
        if not self.spike_mT > 0 or not math.isfinite(self.spike_mT):
            raise UserError(f"--spike-mT {self.spike_mT}: expected a jump size above 0 mT")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: expected a non-negative integer")
        if self.speed_readings < 1 and self.with_speed:
            raise UserError(
                f"--speed-readings {self.speed_readings}: expected at least 1 (or pass --no-speed)"
            )


def evaluate_models(
    model_dirs: list[Path],
    dataset: Path,
    split: str,
    options: EvaluateOptions,
    *,
    progress: bool = True,
) -> dict[str, Any]:
    """Every figure of every model on ``split`` of ``dataset`` (what ``--json`` prints)."""
    options.check()
    loaded = [(d, *load_model(d)) for d in model_dirs]  # fail on a bad model before any work
    ds = load_dataset(dataset)
    rows = rows_from_dataset(ds)
    if not np.any((rows.split == split) & rows.gt_valid):
        raise DatasetError(
            f"the {split} split holds no rows with valid ground truth; choose another --split "
            "or re-split the dataset with joint-calib align --fractions",
            path=ds.path,
        )
    with_robustness = options.events > 0
    results = []
    stages = 1 + 3 * with_robustness + options.with_speed
    for d, model, config in loaded:
        notes, facts = model_notes(d, config, ds, rows, split)
        with StepProgress(f"evaluate {Path(d).name}", stages, enabled=progress) as bar:
            r = evaluate(
                model,
                config,
                rows,
                split,
                ds.euler,
                step=bar.step,
                with_robustness=with_robustness,
                with_speed=options.with_speed,
                events_per_kind=options.events,
                seed=options.seed,
                spike_mT=options.spike_mT,
                speed_readings=options.speed_readings,
            )
        r["model_dir"] = str(d)
        r.update(facts)
        r["notes"] = notes
        results.append(r)
    out: dict[str, Any] = {
        "dataset": str(ds.path),
        "fingerprint": ds.fingerprint,
        "ground_truth_frame": dataset_frame(ds.info),
        "split": split,
        "models": results,
    }
    # the bound for the geometry the first physics model fitted (a nominal layout is only a start)
    layout = next(
        (g for d, model, _ in loaded if (g := bound_layout(model, str(d))) is not None), None
    )
    out["references"] = references(ds, rows, split, layout)
    for r in results:
        r["standing"] = standing(r.get("accuracy", {}), out["references"])
    by_kind = {r["model"]: r for r in results}
    if "dvbf" in by_kind and "lstm" in by_kind and with_robustness:
        out["dvbf_over_lstm_peak_deviation"] = {
            k: peak_ratio(by_kind["dvbf"], by_kind["lstm"], k)
            for k in ("spike", "frozen", "error_value")
        }
    return out


def model_notes(
    model_dir: Path, config: ModelConfig, ds: Dataset, rows: Rows, split: str
) -> tuple[list[str], dict[str, Any]]:
    """What the table must say about this model on this dataset (refusing what cannot be read)."""
    notes = check_compatible(
        config, dataset_identity(ds), ds.sensor_count, where=ds.path, what="dataset"
    )
    same = config.dataset_fingerprint == ds.fingerprint
    if not same:
        notes.append("not trained on this dataset")
    ids = md.row_ids(rows.take(np.flatnonzero(rows.split == split)))
    sketches = md.read_sketches(model_dir, config)
    own = {"test": ("train", "val"), "val": ("train",), "train": ()}[split]
    overlap = {}
    for s in own:
        total = config.trained_row_count(s)
        total = total if total is not None else len(sketches.get(s, ()))
        overlap[s] = md.overlap(ids, sketches.get(s, np.zeros(0, np.uint64)), total)
        if overlap[s] > 0:
            notes.append(
                f"{100 * overlap[s]:.1f} % of these {split} rows were the model's {s} rows (row "
                f"fingerprints): not a {split} score"
            )
    return notes, {"trained_on_this_dataset": same, "overlap_with_trained_rows": overlap}
