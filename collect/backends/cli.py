"""``joint-calib devices``: what hardware this computer sees, to fill in and check a rig file."""

from __future__ import annotations

import json
from pathlib import Path

import click

from joint_calib.errors import DeviceError, UserError
from joint_calib.options import rig_option


@click.command()
@rig_option(
    "Rig file: mark its trackers, and check its I2C sensors and rosbridge links.",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of tables.")
def devices(rig_path: Path | None, as_json: bool) -> None:
    """List the hardware this computer sees: Vive trackers, TLE493D sensors, rosbridge.

    Trackers (through SteamVR): index, device class, serial, connected, tracking result. Copy
    the two GenericTracker serials into the rig's [trackers] base_serial / moving_serial. With
    --rig, the I2C bus of a "tle493d-i2c" rig is scanned channel by channel (read-only probes)
    and each rosbridge link of the rig is tried. Exit code 2 if something the rig needs is
    missing.

    \b
    Examples:
      joint-calib devices
      joint-calib devices --rig joint_calib/rigs/robot-shoulder-left.toml
      joint-calib devices --rig MY-ROBOT.toml --json     # your copy, serials filled in
    """
    from .probing import probe_devices

    try:
        found = probe_devices(rig_path)
    except UserError as err:
        if as_json:  # --json is always JSON on stdout, a failure too (an optional package missing)
            click.echo(json.dumps({"error": str(err)}, indent=2))
        raise
    if as_json:
        click.echo(json.dumps(found.report, indent=2))
    elif not found.report:
        click.echo(
            f"{rig_path}: every source and sink of this rig is simulated or off; "
            "no hardware to check"
        )
    else:
        for line in found.lines:
            click.echo(line)
    problems = found.problems
    if problems:
        raise DeviceError(
            problems[0] + (f" (+{len(problems) - 1} more, see above)" if len(problems) > 1 else "")
        )
