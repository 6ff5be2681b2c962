"""``joint-calib bound``: the attainable accuracy of a magnet/sensor layout, before building it."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import click

from joint_calib.options import output_option, rig_option


@click.command()
@click.argument("dataset", type=click.Path(path_type=Path), required=False)
@rig_option(
    "Rig file whose [[sim.magnets]], [[sim.sensors]], limits and noise to use. Default: "
    "DATASET's rig, or the built-in rig without DATASET.",
)
@click.option(
    "--split",
    type=click.Choice(["train", "val", "test"]),
    default="test",
    show_default=True,
    help="With DATASET: the split whose ground-truth poses to bound.",
)
@click.option(
    "--noise-mT",
    "noise_mT",
    type=float,
    default=None,
    help="White noise std per axis (mT) instead of the rig's or the dataset's.",
)
@click.option(
    "--step-mT",
    "step_mT",
    type=float,
    default=None,
    help="Quantisation step (mT) instead of the rig's magnetic.lsb_mT.",
)
@click.option(
    "--grid-deg",
    type=float,
    default=4.0,
    show_default=True,
    help="Spacing of the pose grid over the limits, in joint-angle degrees.",
)
@click.option(
    "--bad-factor",
    type=float,
    default=2.0,
    show_default=True,
    help="A pose is badly observable when its bound exceeds this multiple of the median.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object with every figure.")
@output_option(
    "Also write the map, one row per grid pose (.parquet or .csv).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing -o file.")
def bound(
    dataset: Path | None,
    rig_path: Path | None,
    split: str,
    noise_mT: float | None,
    step_mT: float | None,
    grid_deg: float,
    bad_factor: float,
    as_json: bool,
    out: Path | None,
    force: bool,
) -> None:
    """The Cramér–Rao bound of the joint's orientation from one reading.

    From the rig's magnet and sensor layout (magpylib field, analytic Jacobian) and the noise per
    axis (sensor noise ⊕ quantisation step/√12), the smallest geodesic RMS error any unbiased
    estimator can reach from a single reading. Printed over the joint's limits as a map: median,
    p95 and worst, the direction that is hardest to observe, the regions where it is worst and
    the share of the limits that is badly observable. With DATASET, also at the ground-truth
    poses of one split (the figure `joint-calib evaluate` compares models with).

    Change the layout in a copy of the rig ([[sim.magnets]], [[sim.sensors]]) and run this again
    to see the attainable accuracy before building the joint.

    \b
    Examples:
      joint-calib bound                                  # the built-in rig's layout
      joint-calib rig > MY-RIG.toml                      # then edit its [[sim.magnets]] ...
      joint-calib bound --rig MY-RIG.toml                # ... and see what that layout allows
      joint-calib bound --rig sim-roboy-legacy           # 1.56 mT steps, three sensors
      joint-calib bound demo/dataset                     # plus the test split's poses
      joint-calib bound --noise-mT 0.2 --json            # twice the noise, machine-readable
      joint-calib bound --rig MY-RIG.toml -o MAP.parquet
    """
    from joint_calib.errors import UserError
    from joint_calib.files import output_path

    for name, value in (("--grid-deg", grid_deg), ("--bad-factor", bad_factor)):
        if not value > 0 or not math.isfinite(value):
            raise UserError(f"{name} {value}: expected a positive number")
    for name, value in (("--noise-mT", noise_mT), ("--step-mT", step_mT)):
        if value is not None and (not value >= 0 or not math.isfinite(value)):
            raise UserError(f"{name} {value}: expected a number >= 0")
    if out is not None:
        if out.suffix not in (".parquet", ".csv"):
            raise UserError("-o: expected a .parquet or .csv file", path=out)
        output_path(out, force=force)

    import numpy as np

    from joint_calib.rig import load_rig

    from .bound import ReadingNoise, bound_map, noise_for_dataset, rig_geometry

    ds = None
    if dataset is not None:
        from joint_calib.calibrate.dataset import load_dataset

        ds = load_dataset(dataset)
    rig = load_rig(rig_path) if (rig_path is not None or ds is None) else ds.rig
    geom, note = rig_geometry(rig, ds.sensor_count if ds is not None else None)
    if ds is not None and rig_path is None:
        noise = noise_for_dataset(ds)
    else:
        noise = ReadingNoise.from_rig(rig, geom.sensor_count)
    if noise_mT is not None or step_mT is not None:
        noise = ReadingNoise(
            np.full_like(noise.noise_mT, noise_mT) if noise_mT is not None else noise.noise_mT,
            np.full_like(noise.step_mT, step_mT) if step_mT is not None else noise.step_mT,
            "from the command line" if noise_mT is not None else noise.source,
        )
    if not (noise.sigma_mT > 0).all():
        raise UserError(
            "the noise is 0 mT, so every pose is known exactly; give --noise-mT or --step-mT"
        )
    result: dict[str, Any] = {
        "rig": str(rig_path) if rig_path else (f"{dataset} (its rig)" if ds else "built-in"),
        "layout": note,
        "magnets": geom.magnet_count,
        "sensors": geom.sensor_count,
        "noise": noise.to_dict() | {"text": noise.describe()},
    }
    bmap = bound_map(rig, geom, noise, math.radians(grid_deg))
    if len(bmap.q) == 0:
        raise UserError(f"--grid-deg {grid_deg}: no grid pose falls inside the limits; use less")
    result["limits"] = bmap.report(bad_factor=bad_factor)
    if ds is not None:
        from .data import rows_from_dataset
        from .references import bound_reference, scored_rows

        sub, idx = scored_rows(rows_from_dataset(ds), split)
        if len(idx) == 0:
            raise UserError(
                f"the {split} split holds no rows with valid ground truth; choose another --split",
                path=ds.path,
            )
        result["dataset"] = {"path": str(ds.path), "split": split} | bound_reference(
            ds, sub, idx, noise
        )
    if out is not None:
        from joint_calib.files import atomic_output

        frame = bmap.frame()
        with atomic_output(out, force=force) as tmp:
            if out.suffix == ".csv":
                frame.to_csv(tmp, index=False)
            else:
                frame.to_parquet(tmp, index=False)
        result["map_file"] = str(out)
    if as_json:
        from joint_calib.files import dumps_json

        click.echo(dumps_json(result))
    else:
        _print(result)


def _deg(v: float) -> str:
    return f"{v:.3f}°" if math.isfinite(v) else "∞"


def _pose(q: list[float]) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in q) + ") rad"


def _print(r: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 160)
    lim = r["limits"]
    say = lambda s: console.print(escape(s))  # noqa: E731
    say(
        f"Cramér–Rao bound of the joint's orientation from one reading — {r['magnets']} magnets, "
        f"{r['sensors']} sensors; layout: {r['layout']}"
    )
    say(f"noise: {r['noise']['text']}")
    say(
        f"over the limits ({lim['poses']} poses on a {lim['grid_step_deg']:.3g}° "
        f"grid in joint-angle space): geodesic RMS bound median {_deg(lim['median_deg'])}, "
        f"p95 {_deg(lim['p95_deg'])}, worst {_deg(lim['max_deg'])} at q = "
        f"{_pose(lim['worst_pose_rad'])}; RMS over the limits {_deg(lim['rms_deg'])}"
    )
    share = lim["weakest_axis_share"]
    top = max(share, key=share.get)
    say(
        "hardest direction to observe: a turn about the ball's "
        + ", ".join(
            f"{a} in {100 * share[a]:.0f} %" for a in sorted(share, key=lambda a: -share[a])
        )
        + f" of the poses (mostly {top})"
    )
    say(
        f"badly observable (bound > {lim['bad_factor']:g} × median = "
        f"{_deg(lim['bad_threshold_deg'])}): {100 * lim['bad_fraction']:.1f} % of the limits"
        + (f", {lim['unobservable']} poses not observable at all" if lim["unobservable"] else "")
    )
    table = Table(
        title="regions (a 3×3×3 partition of the limits), worst first", title_justify="left"
    )
    for col in ("q0 (rad)", "q1 (rad)", "q2 (rad)", "poses", "median (°)", "p95 (°)", "bad"):
        table.add_column(col, justify="right")
    regions = lim["regions"]
    for reg in regions[:5] + ([None] + regions[-1:] if len(regions) > 6 else regions[5:]):
        if reg is None:
            table.add_row("…", "", "", "", "", "", "")
            continue
        lo, hi = reg["q_min_rad"], reg["q_max_rad"]
        table.add_row(
            *(f"{a:+.2f} … {b:+.2f}" for a, b in zip(lo, hi, strict=True)),
            str(reg["poses"]),
            f"{reg['median_deg']:.3f}",
            f"{reg['p95_deg']:.3f}",
            f"{100 * reg['bad_fraction']:.0f} %",
        )
    console.print(table)
    d = r.get("dataset")
    if d:
        if d.get("available"):
            say(
                f"at {d['path']}'s {d['split']} poses ({d['poses']} rows): RMS "
                f"{_deg(d['rms_deg'])}, median {_deg(d['median_deg'])}, "
                f"p95 {_deg(d['p95_deg'])}, worst "
                f"{_deg(d['max_deg'])}"
                + (
                    f"; {d['unobservable']} rows with fewer than 2 usable sensors left out"
                    if d["unobservable"]
                    else ""
                )
            )
        else:
            say(f"at the dataset's poses: no bound ({d['reason']})")
    if r.get("map_file"):
        say(f"wrote {r['map_file']}: {lim['poses']} poses")
