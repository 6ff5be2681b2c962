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

from joint_calib.errors import DatasetError, LogError

from .model_config import JointName, ModelConfig, RigIdentity


def _table(value: object) -> dict[str, object]:
    return value if isinstance(value, dict) else {}


def rig_identity(rig: object, joint: object, euler: str) -> RigIdentity:
    """The identity of a rig (``Rig.to_dict()`` or None, as a dataset's info holds it) with its
    joint entry (None: the rig's) and Euler order."""
    table = _table(rig)
    entry = _table(joint) if isinstance(joint, dict) else _table(table.get("joint"))
    magnets = _table(table.get("sim")).get("magnets")
    layout = (
        hashlib.sha256(json.dumps(magnets, sort_keys=True).encode()).hexdigest()[:16]
        if magnets
        else None
    )
    ids = _table(table.get("magnetic")).get("sensor_ids")
    return RigIdentity(
        joint=JointName.model_validate({"name": entry.get("name"), "id": entry.get("id")}),
        euler=euler,
        sensor_ids=list(ids) if isinstance(ids, list) else None,
        magnet_layout=layout,
    )


def _fmt_joint(j: JointName) -> str:
    return f"joint {j.name!r} id {j.id}"


def check_compatible(
    config: ModelConfig,
    identity: RigIdentity,
    sensor_count: int,
    *,
    where: str | Path,
    what: str,
) -> list[str]:
    """Refuse a source the model cannot read; return the warnings to print beside the figures.

    ``what`` is "dataset" or "log" (the error's class and wording follow it).
    """
    err = DatasetError if what == "dataset" else LogError
    expected = config.sensor_count
    if sensor_count != expected:
        raise err(
            f"{what} has {sensor_count} magnetic sensors but the model was trained on {expected}; "
            "use a model trained on this joint",
            path=where,
        )
    trained = config.rig
    if identity.euler and config.euler != identity.euler:
        raise err(
            f"{what} uses Euler convention {identity.euler!r} but the model was trained with "
            f"{config.euler!r}; its angles would mean something else, use a model trained "
            "on this joint",
            path=where,
        )
    ids_model, ids_here = trained.sensor_ids, identity.sensor_ids
    if ids_model is not None and ids_here is not None and ids_model != ids_here:
        raise err(
            f"{what} has sensor ids {ids_here} but the model was trained on {ids_model}; the "
            "inputs would be other sensors, use a model trained on this joint",
            path=where,
        )
    notes = []
    j_model, j_here = trained.joint, identity.joint
    if (j_model.name, j_model.id) != (j_here.name, j_here.id):
        notes.append(
            f"trained on another rig: {_fmt_joint(j_model)}, this {what} is "
            f"{_fmt_joint(j_here)}; the errors are not this joint's"
        )
    lay_model, lay_here = trained.magnet_layout, identity.magnet_layout
    if lay_model and lay_here and lay_model != lay_here:
        notes.append(
            f"trained on another magnet layout than this {what}'s; the model reads a field it "
            "never saw"
        )
    return notes
