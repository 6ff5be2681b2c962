"""``bound``'s work: the Cramér–Rao map of a rig's layout over the joint's limits, and with a
dataset the bound at one split's ground-truth poses (what :mod:`joint_calib.train.render` prints
and ``--json`` dumps)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.calibrate.dataset import Dataset, load_dataset
from joint_calib.errors import UserError
from joint_calib.files import atomic_output, output_path
from joint_calib.rig import Rig, load_rig

from .bound import ReadingNoise, bound_map, noise_for_dataset, rig_geometry
from .data import rows_from_dataset
from .references import bound_reference, scored_rows


@dataclass(frozen=True)
class BoundOptions:
    """``bound``'s figures: the noise overrides, the grid, what counts as badly observable."""

    split: str = "test"
    noise_mT: float | None = None
    step_mT: float | None = None
    grid_deg: float = 4.0
    bad_factor: float = 2.0

    def check(self) -> None:
        for name, value in (("--grid-deg", self.grid_deg), ("--bad-factor", self.bad_factor)):
            if not value > 0 or not math.isfinite(value):
                raise UserError(f"{name} {value}: expected a positive number")
        for name, v in (("--noise-mT", self.noise_mT), ("--step-mT", self.step_mT)):
            if v is not None and (not v >= 0 or not math.isfinite(v)):
                raise UserError(f"{name} {v}: expected a number >= 0")


def _noise(
    rig: Rig, ds: Dataset | None, sensors: int, opts: BoundOptions, *, own: bool
) -> ReadingNoise:
    """The dataset's noise (with its own rig) or the rig's, overridden where the options say."""
    if ds is not None and own:
        noise = noise_for_dataset(ds)
    else:
        noise = ReadingNoise.from_rig(rig, sensors)
    if opts.noise_mT is not None or opts.step_mT is not None:
        noise_mT, step_mT = noise.noise_mT, noise.step_mT
        noise = ReadingNoise(
            np.full_like(noise_mT, opts.noise_mT) if opts.noise_mT is not None else noise_mT,
            np.full_like(step_mT, opts.step_mT) if opts.step_mT is not None else step_mT,
            "from the command line" if opts.noise_mT is not None else noise.source,
        )
    if not (noise.sigma_mT > 0).all():
        raise UserError(
            "the noise is 0 mT, so every pose is known exactly; give --noise-mT or --step-mT"
        )
    return noise


def _fitted(model_dir: Path) -> tuple[Any, str, ReadingNoise]:
    """``--model``: the geometry and noise a physics model fitted (one line for another kind)."""
    from .model_dir import load_model
    from .physics_family import bound_layout

    model, config = load_model(model_dir)
    layout = bound_layout(model, str(model_dir))
    if layout is None:
        raise UserError(
            f"--model: this is a {config.model} model, which fits no geometry; give a physics "
            "model (train --model physics) or leave --model out",
            path=model_dir,
        )
    return layout


def bound_report(
    dataset: Path | None,
    rig_path: Path | None,
    opts: BoundOptions,
    *,
    out: Path | None = None,
    force: bool = False,
    model_dir: Path | None = None,
) -> dict[str, Any]:
    """Every figure ``bound`` prints; with ``out``, the map written there (.parquet or .csv);
    with ``model_dir``, for the geometry that physics model fitted instead of a rig's layout."""
    opts.check()
    if out is not None:
        if out.suffix not in (".parquet", ".csv"):
            raise UserError("-o: expected a .parquet or .csv file", path=out)
        output_path(out, force=force)
    ds = load_dataset(dataset) if dataset is not None else None
    fitted = _fitted(model_dir) if model_dir is not None else None
    no_rig = ds is not None and ds.info.rig is None and rig_path is None
    rig = load_rig(rig_path) if (rig_path is not None or ds is None or no_rig) else ds.rig
    if fitted is not None:
        geom, note, fitted_noise = fitted
    else:
        geom, note = rig_geometry(rig, ds.sensor_count if ds is not None else None)
    noise = _noise(rig, ds, geom.sensor_count, opts, own=rig_path is None)
    if fitted is not None and opts.noise_mT is None and opts.step_mT is None:
        noise = fitted_noise
    result: dict[str, Any] = {
        "rig": str(rig_path) if rig_path else (f"{dataset} (its rig)" if ds else "built-in"),
        "layout": note,
        "magnets": geom.magnet_count,
        "sensors": geom.sensor_count,
        "noise": noise.to_dict() | {"text": noise.describe()},
    }
    bmap = bound_map(rig, geom, noise, math.radians(opts.grid_deg))
    if len(bmap.q) == 0:
        raise UserError(
            f"--grid-deg {opts.grid_deg}: no grid pose falls inside the limits; use less"
        )
    result["limits"] = bmap.report(bad_factor=opts.bad_factor)
    if ds is not None:
        sub, idx = scored_rows(rows_from_dataset(ds), opts.split)
        if len(idx) == 0:
            raise UserError(
                f"the {opts.split} split holds no rows with valid ground truth; choose another "
                "--split",
                path=ds.path,
            )
        result["dataset"] = {"path": str(ds.path), "split": opts.split} | bound_reference(
            ds, sub, idx, noise, (geom, note, noise) if fitted is not None else None
        )
    if out is not None:
        frame = bmap.frame()
        with atomic_output(out, force=force) as tmp:
            if out.suffix == ".csv":
                frame.to_csv(tmp, index=False)
            else:
                frame.to_parquet(tmp, index=False)
        result["map_file"] = str(out)
    return result
