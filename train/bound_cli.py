"""``joint-calib bound``: the attainable accuracy of a magnet/sensor layout, before building it."""

from __future__ import annotations

from pathlib import Path

import click

from joint_calib.options import output_option, rig_option


@click.command()
@click.argument("dataset", type=click.Path(path_type=Path), required=False)
@rig_option(
    "Rig file whose [[sim.magnets]], [[sim.sensors]], limits and noise to use. Default: "
    "DATASET's rig, or the built-in rig without DATASET.",
)
@click.option(
    "--model",
    "model_dir",
    type=click.Path(path_type=Path),
    default=None,
    help="A physics model directory: bound the geometry its fit found (and its noise) instead "
    "of the rig's nominal layout.",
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
    model_dir: Path | None,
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
      joint-calib bound demo/dataset --model PHYSICS_MODEL   # the layout a physics fit found
    """
    from .bound_report import BoundOptions, bound_report

    opts = BoundOptions(split, noise_mT, step_mT, grid_deg, bad_factor)
    result = bound_report(dataset, rig_path, opts, out=out, force=force, model_dir=model_dir)
    if as_json:
        from joint_calib.files import dumps_json

        click.echo(dumps_json(result))
    else:
        from .render import print_bound

        print_bound(result)
