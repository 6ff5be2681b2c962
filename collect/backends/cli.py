"""``joint-calib devices``: what hardware this computer sees, to fill in and check a rig file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from joint_calib.errors import DeviceError


def _trackers(rig: Any) -> tuple[list[dict[str, Any]] | None, str | None]:
    from . import openvr_trackers as ovr

    try:
        system = ovr.connect_system()
    except DeviceError as exc:
        return None, str(exc)
    try:
        devices = ovr.list_devices(system)
    finally:
        ovr.vr_shutdown()
    roles = {}
    if rig is not None:
        roles = {rig.trackers.base_serial: "base", rig.trackers.moving_serial: "moving"}
    return [
        {
            "index": d.index,
            "class": d.class_name,
            "serial": d.serial,
            "connected": d.connected,
            "pose_valid": d.pose_valid,
            "tracking_result": d.result_name,
            "rig_role": roles.get(d.serial, ""),
        }
        for d in devices
    ], None


def _i2c(rig: Any) -> dict[str, Any]:
    from . import tle493d

    cfg = rig.magnetic.i2c
    channels = 4 if cfg.switch == "tca9546a" else 8
    try:
        tle493d.open_bus_checked(cfg.bus).close()
    except DeviceError as exc:
        return {"bus": cfg.bus, "error": str(exc)}
    found = tle493d.scan_bus(tle493d.open_bus, cfg.bus, cfg.switch_address, channels)
    wanted = [(s.channel, s.address) for s in cfg.sensors]
    return {
        "bus": cfg.bus,
        "switch": cfg.switch,
        "switch_address": f"{cfg.switch_address:#04x}",
        "found": [{"channel": c, "address": f"{a:#04x}"} for c, a in found],
        "configured": [
            {"sensor_id": sid, "channel": c, "address": f"{a:#04x}", "found": (c, a) in found}
            for sid, (c, a) in zip(rig.magnetic.sensor_ids, wanted, strict=True)
        ],
    }


@click.command()
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Rig file: mark its trackers, and check its I2C sensors and rosbridge links.",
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
      joint-calib devices --rig my-robot.toml
      joint-calib devices --rig my-robot.toml --json
    """
    from joint_calib.rig import load_rig

    rig = load_rig(rig_path) if rig_path is not None else None
    report: dict[str, Any] = {}
    problems: list[str] = []

    wants_trackers = rig is None or rig.trackers.source == "openvr"
    if wants_trackers:
        trackers, err = _trackers(rig)
        report["trackers"] = trackers if trackers is not None else {"error": err}
        if err:
            problems.append(err)
        elif rig is not None:
            for role, serial in (
                ("base", rig.trackers.base_serial),
                ("moving", rig.trackers.moving_serial),
            ):
                if not any(t["serial"] == serial and t["connected"] for t in trackers or []):
                    problems.append(f"trackers.{role}_serial: tracker {serial} is not connected")

    if rig is not None and rig.magnetic.source == "tle493d-i2c":
        i2c = _i2c(rig)
        report["i2c"] = i2c
        if "error" in i2c:
            problems.append(i2c["error"])
        for s in i2c.get("configured", []):
            if not s["found"]:
                problems.append(
                    f"magnetic.i2c.sensors: sensor {s['sensor_id']} (channel {s['channel']}, "
                    f"address {s['address']}) does not answer"
                )

    if rig is not None:
        from ..devices import WallClock
        from .rosbridge import check_rosbridge

        links = {}
        if rig.magnetic.source == "rosbridge":
            links["magnetic"] = check_rosbridge(rig.magnetic.rosbridge, WallClock(), "magnetic")
        if rig.robot.sink == "rosbridge":
            links["robot"] = check_rosbridge(rig.robot.rosbridge, WallClock(), "robot")
        if links:
            report["rosbridge"] = links
            problems.extend(v for v in links.values() if v != "reachable")

    if as_json:
        click.echo(json.dumps(report, indent=2))
    elif not report:
        click.echo(
            f"{rig_path}: every source and sink of this rig is simulated or off; "
            "no hardware to check"
        )
    else:
        _print(report)
    if problems:
        raise DeviceError(
            problems[0] + (f" (+{len(problems) - 1} more, see above)" if len(problems) > 1 else "")
        )


def _print(report: dict[str, Any]) -> None:
    trackers = report.get("trackers")
    if isinstance(trackers, list):
        click.echo("Tracked devices (SteamVR):")
        head = (
            f"  {'index':>5}  {'class':<18} {'serial':<20} {'connected':<9}  {'tracking':<24} rig"
        )
        click.echo(head)
        for t in trackers:
            click.echo(
                f"  {t['index']:>5}  {t['class']:<18} {t['serial']:<20} "
                f"{'yes' if t['connected'] else 'no':<9}  "
                f"{t['tracking_result']:<24} {t['rig_role']}"
            )
        if not trackers:
            click.echo("  (none: switch the trackers on and pair them in SteamVR)")
    elif isinstance(trackers, dict):
        click.echo(f"Tracked devices: {trackers['error']}")
    if "i2c" in report and "error" in report["i2c"]:
        click.echo(f"I2C: {report['i2c']['error']}")
    elif "i2c" in report:
        i2c = report["i2c"]
        found = ", ".join(f"channel {f['channel']}: {f['address']}" for f in i2c["found"]) or "none"
        click.echo(
            f"I2C bus {i2c['bus']}, {i2c['switch']} at {i2c['switch_address']}: "
            f"TLE493D found on {found}"
        )
        for s in i2c["configured"]:
            click.echo(
                f"  sensor {s['sensor_id']}: channel {s['channel']} address {s['address']}: "
                f"{'ok' if s['found'] else 'MISSING'}"
            )
    for what, state in report.get("rosbridge", {}).items():
        click.echo(f"rosbridge ({what}): {state}")
