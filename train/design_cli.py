"""``joint-calib design``: search a magnet layout for the smallest bound that survives a build."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import TYPE_CHECKING

import click

from joint_calib.options import output_option, rig_option, seed_option

if TYPE_CHECKING:
    from .design import DesignResult


def _counts(value: str | None) -> tuple[int, ...] | None:
    if value is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", value)
    if m is None or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
        raise click.BadParameter(f"{value!r}: expected a count (3) or a range (2-4)")
    lo = int(m.group(1))
    hi = int(m.group(2)) if m.group(2) is not None else lo
    return tuple(range(lo, hi + 1))


@click.command()
@rig_option("Rig whose magnets, sensors, limits, noise and range to start from. Default: built-in.")
@output_option("The rig file (.toml) to write with the layout found.", required=True)
@click.option(
    "--figure",
    type=click.Choice(["p95", "worst", "median", "bad-share"]),
    default="p95",
    show_default=True,
    help="The bound's figure over the limits to minimise (bad-share: the badly observable share).",
)
@click.option(
    "--magnets",
    default=None,
    help="Magnet count to search: N, or a range (2-4) searched count by count. Default: the rig's.",
)
@click.option(
    "--move-sensors", is_flag=True, help="Also move the sensors on the socket (azimuth, ±30° up)."
)
@click.option(
    "--evaluations",
    type=int,
    default=6000,
    show_default=True,
    help="Candidate layouts to score in all (the search's effort; ~20 ms each on one core).",
)
@seed_option("Seeds the search and the drawn builds: the same seed finds the same layout.")
@click.option("--tol-position-mm", type=float, default=0.3, show_default=True, help="± per axis.")
@click.option("--tol-angle-deg", type=float, default=2.0, show_default=True, help="± turn.")
@click.option(
    "--tol-remanence", type=float, default=0.05, show_default=True, help="± fraction per magnet."
)
@click.option(
    "--builds", type=int, default=4, show_default=True, help="Drawn builds per candidate."
)
@click.option(
    "--final-builds",
    type=int,
    default=24,
    show_default=True,
    help="Drawn builds the start and the found layout are re-scored with.",
)
@click.option(
    "--ball-radius-mm",
    type=float,
    default=20.0,
    show_default=True,
    help="The ball's radius: every magnet stays inside it, every sensor outside.",
)
@click.option(
    "--clearance-mm",
    type=float,
    default=0.5,
    show_default=True,
    help="Wall between magnets, to the ball's surface and to the sensors.",
)
@click.option(
    "--spacing-mm",
    type=float,
    default=None,
    help="Least distance between magnet centres. Default: largest magnet edge + clearance.",
)
@click.option(
    "--floor-mT",
    "floor_mT",
    type=float,
    default=0.5,
    show_default=True,
    help="Least field magnitude every sensor must see at every pose (10× the earth's field).",
)
@click.option(
    "--range-mT",
    "range_mT",
    type=float,
    default=None,
    help="Sensor range ± per axis. Default: the rig's magnetic.range_mT.",
)
@click.option(
    "--coarse-deg",
    type=float,
    default=16.0,
    show_default=True,
    help="Pose grid spacing during the search (joint-angle degrees).",
)
@click.option(
    "--grid-deg",
    type=float,
    default=4.0,
    show_default=True,
    help="Pose grid spacing of the final scores (bound's default).",
)
@click.option(
    "--bad-factor",
    type=float,
    default=2.0,
    show_default=True,
    help="A pose is badly observable when its bound exceeds this multiple of the median.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object with every figure.")
@click.option("--force", is_flag=True, help="Overwrite an existing -o file.")
def design(
    rig_path: Path | None,
    out: Path,
    figure: str,
    magnets: str | None,
    move_sensors: bool,
    evaluations: int,
    seed: int,
    tol_position_mm: float,
    tol_angle_deg: float,
    tol_remanence: float,
    builds: int,
    final_builds: int,
    ball_radius_mm: float,
    clearance_mm: float,
    spacing_mm: float | None,
    floor_mT: float,
    range_mT: float | None,
    coarse_deg: float,
    grid_deg: float,
    bad_factor: float,
    as_json: bool,
    force: bool,
) -> None:
    """Search magnet positions and orientations for the smallest Cramér–Rao bound.

    Starting from the rig's [[sim.magnets]] (shape and remanence kept), moves every magnet
    inside the ball (and, with --move-sensors, the sensors on the socket) to minimise a figure of
    `joint-calib bound`'s map over the joint's limits, averaged over drawn builds within the
    manufacturing tolerances, so the layout found is no knife-edge. A layout must keep the
    magnets inside the ball and apart, every sensor axis inside its range (no saturation) and
    every sensor's field above --floor-mT at every pose of every drawn build.

    Progress goes to stderr. Writes the rig with the layout found (every other key as in
    --rig), which `bound`, `collect` and every other command take as it is, and prints start
    against found: median, p95, worst and badly observable share, nominal and under tolerance.

    \b
    Examples:
      joint-calib design -o LAYOUT-RIG.toml                  # from the built-in rig
      joint-calib bound --rig LAYOUT-RIG.toml                # the same figures, from the file
      joint-calib viz LAYOUT-RIG.toml -o LAYOUT.rrd          # layout and bound map, then: rerun
      joint-calib design --rig MY-RIG.toml --figure worst --move-sensors -o LAYOUT-RIG.toml
      joint-calib design --magnets 2-4 --tol-angle-deg 5 --seed 1 -o LAYOUT-RIG.toml
    """
    from .design import Constraints, DesignOptions, Tolerance
    from .design import design as run_design

    opts = DesignOptions(
        figure=figure,
        magnets=None,
        move_sensors=move_sensors,
        coarse_deg=coarse_deg,
        fine_deg=grid_deg,
        evaluations=evaluations,
        seed=seed,
        bad_factor=bad_factor,
        tolerance=Tolerance(
            tol_position_mm * 1e-3, tol_angle_deg, tol_remanence, builds, final_builds
        ),
        constraints=Constraints(
            ball_radius_mm * 1e-3,
            clearance_mm * 1e-3,
            None if spacing_mm is None else spacing_mm * 1e-3,
            floor_mT,
            range_mT,
        ),
    )
    t0 = time.perf_counter()
    result = run_design(
        rig_path,
        opts,
        out=out,
        force=force,
        counts=_counts(magnets),
        progress=lambda s: click.echo(f"[{time.perf_counter() - t0:6.1f} s] {s}", err=True),
    )
    if as_json:
        from joint_calib.files import dumps_json

        click.echo(dumps_json(result.to_dict()))
    else:
        _print(result)


def _print(r: DesignResult) -> None:
    from rich.markup import escape
    from rich.table import Table

    from .render import console, figure

    con = console()
    t = r.settings["tolerance"]
    table = Table(
        title=(
            f"bound over the limits ({r.settings['fine_grid_deg']:g}° grid), nominal and mean of "
            f"{t['final_builds']} builds within ±{t['position_mm']:g} mm, ±{t['angle_deg']:g}°, "
            f"±{100 * t['remanence']:g} % remanence"
        ),
        title_justify="left",
    )
    for col in ("", "start", "start (tol.)", "found", "found (tol.)", "found / start (tol.)"):
        table.add_column(col, justify="right" if col else "left")
    names = {"median": "median °", "p95": "p95 °", "worst": "worst °", "bad-share": "bad share %"}
    for key, label in names.items():
        scale = 100.0 if key == "bad-share" else 1.0
        a, b = r.start_score, r.found_score
        cells = [
            a.figure(key, tolerance=False),
            a.figure(key, tolerance=True),
            b.figure(key, tolerance=False),
            b.figure(key, tolerance=True),
        ]
        ratio = cells[3] / cells[1] if cells[1] > 0 else float("inf")
        mark = " ←" if key == r.figure else ""
        table.add_row(label + mark, *(figure(scale * v) for v in cells), figure(ratio, 2) + mark)
    con.print(table)
    say = lambda s: con.print(escape(s))  # noqa: E731
    s, f = r.start_score, r.found_score
    say(
        f"field at the sensors, over poses and builds: start {s.min_field_mT:.2f}–"
        f"{s.max_field_mT:.1f} mT, found {f.min_field_mT:.2f}–{f.max_field_mT:.1f} mT "
        f"(floor {r.settings['floor_mT']:g} mT, range ±{r.settings['range_mT']:g} mT)"
    )
    say(
        f"{r.found.magnet_count} magnets; {r.evaluations} candidates scored, "
        f"{r.cpu_seconds:.0f} CPU s"
    )
    for note in r.notes:
        say(f"note: {note}")
    if r.out is not None:
        say(f"wrote {r.out}; check it with: joint-calib bound --rig {r.out}")
