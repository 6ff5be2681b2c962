"""``joint-calib devices``: what hardware this computer sees, to fill in and check a rig file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from joint_calib.errors import DeviceError
from joint_calib.options import rig_option

from ..devices import ProbeReport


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
    from joint_calib.rig import load_rig

    from . import backend
    from .configs import backend_of, device_configs

    probes: list[ProbeReport] = []
    if rig_path is None:
        # Without a rig, only what can be discovered safely: SteamVR's list of devices.
        openvr = backend("trackers", "openvr")
        assert openvr is not None
        probes.append(openvr.device_class().probe(None))
    else:
        configs = device_configs(load_rig(rig_path), source=rig_path)
        probes += [backend_of(c).device_class().probe(c) for c in configs.in_use()]

    report: dict[str, Any] = {}
    problems: list[str] = []
    for p in probes:
        for key, value in p.report.items():
            if isinstance(value, dict) and isinstance(report.get(key), dict):
                report[key] |= value
            else:
                report[key] = value
        problems += p.problems

    if as_json:
        click.echo(json.dumps(report, indent=2))
    elif not report:
        click.echo(
            f"{rig_path}: every source and sink of this rig is simulated or off; "
            "no hardware to check"
        )
    else:
        for p in probes:
            for line in p.lines:
                click.echo(line)
    if problems:
        raise DeviceError(
            problems[0] + (f" (+{len(problems) - 1} more, see above)" if len(problems) > 1 else "")
        )
