"""What hardware this computer sees, for a rig or without one (``joint-calib devices``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from joint_calib.rig import load_rig

from ..devices import ProbeReport
from . import backend
from .configs import backend_of, device_configs


@dataclass
class DeviceProbes:
    """Every device's probe, their JSON entries merged one level deep, and what is missing."""

    probes: list[ProbeReport]
    report: dict[str, Any] = field(default_factory=dict)  # JSON-ready, as each probe reports it
    problems: list[str] = field(default_factory=list)

    @property
    def lines(self) -> list[str]:
        return [line for p in self.probes for line in p.lines]


def probe_devices(rig_path: Path | None) -> DeviceProbes:
    """Probe the devices ``rig_path``'s rig uses; without a rig, SteamVR's trackers only."""
    probes: list[ProbeReport] = []
    if rig_path is None:
        # Without a rig, only what can be discovered safely: SteamVR's list of devices.
        openvr = backend("trackers", "openvr")
        assert openvr is not None
        probes.append(openvr.device_class().probe(None))
    else:
        configs = device_configs(load_rig(rig_path), source=rig_path)
        probes += [backend_of(c).device_class().probe(c) for c in configs.in_use()]
    found = DeviceProbes(probes)
    for p in probes:
        for key, value in p.report.items():
            if isinstance(value, dict) and isinstance(found.report.get(key), dict):
                found.report[key] |= value
            else:
                found.report[key] = value
        found.problems += p.problems
    return found
