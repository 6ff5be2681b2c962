"""Which joint a model was trained for, and whether it may be used on another log or dataset.

A model directory records its rig's identity: the joint (name, id), the Euler convention, the
sensor ids, and a digest of the magnet layout where the rig describes one (a simulated rig's
``[[sim.magnets]]``). Before a model reads another source:

* a different sensor count, Euler convention or sensor ids is refused (one line): the inputs or the
  angles would mean something else;
* another joint (name or id) or another magnet layout is said in words beside the figures, since
  the model then reads a field it never saw and its errors are not the joint's.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from joint_calib.errors import DatasetError, LogError


def rig_identity(rig: dict[str, Any] | None, joint: dict[str, Any] | None, euler: str) -> dict:
    """The identity of a rig (``Rig.to_dict()`` or None) with its joint entry and Euler order."""
    rig = rig if isinstance(rig, dict) else {}
    joint = joint if isinstance(joint, dict) else (rig.get("joint") or {})
    magnetic = rig.get("magnetic") if isinstance(rig.get("magnetic"), dict) else {}
    sim = rig.get("sim") if isinstance(rig.get("sim"), dict) else {}
    magnets = sim.get("magnets")
    layout = (
        hashlib.sha256(json.dumps(magnets, sort_keys=True).encode()).hexdigest()[:16]
        if magnets
        else None
    )
    ids = magnetic.get("sensor_ids")
    return {
        "joint": {"name": joint.get("name"), "id": joint.get("id")},
        "euler": euler,
        "sensor_ids": list(ids) if isinstance(ids, list) else None,
        "magnet_layout": layout,
    }


def _fmt_joint(j: Any) -> str:
    if not isinstance(j, dict):
        return "an unnamed joint"
    return f"joint {j.get('name')!r} id {j.get('id')}"


def check_compatible(
    config: dict[str, Any],
    identity: dict[str, Any],
    sensor_count: int,
    *,
    where: str | Path,
    what: str,
) -> list[str]:
    """Refuse a source the model cannot read; return the warnings to print beside the figures.

    ``what`` is "dataset" or "log" (the error's class and wording follow it).
    """
    err = DatasetError if what == "dataset" else LogError
    expected = int(config["sensor_count"])
    if sensor_count != expected:
        raise err(
            f"{what} has {sensor_count} magnetic sensors but the model was trained on {expected}; "
            "use a model trained on this joint",
            path=where,
        )
    trained = config.get("rig") if isinstance(config.get("rig"), dict) else {}
    if identity.get("euler") and config.get("euler") != identity["euler"]:
        raise err(
            f"{what} uses Euler convention {identity['euler']!r} but the model was trained with "
            f"{config.get('euler')!r}; its angles would mean something else, use a model trained "
            "on this joint",
            path=where,
        )
    ids_model, ids_here = trained.get("sensor_ids"), identity.get("sensor_ids")
    known = isinstance(ids_model, list) and isinstance(ids_here, list)
    if known and list(ids_model) != list(ids_here):
        raise err(
            f"{what} has sensor ids {ids_here} but the model was trained on {ids_model}; the "
            "inputs would be other sensors, use a model trained on this joint",
            path=where,
        )
    notes = []
    j_model, j_here = trained.get("joint"), identity.get("joint")
    if isinstance(j_model, dict) and isinstance(j_here, dict):
        if (j_model.get("name"), j_model.get("id")) != (j_here.get("name"), j_here.get("id")):
            notes.append(
                f"trained on another rig: {_fmt_joint(j_model)}, this {what} is "
                f"{_fmt_joint(j_here)}; the errors are not this joint's"
            )
    lay_model, lay_here = trained.get("magnet_layout"), identity.get("magnet_layout")
    if lay_model and lay_here and lay_model != lay_here:
        notes.append(
            f"trained on another magnet layout than this {what}'s; the model reads a field it "
            "never saw"
        )
    return notes
