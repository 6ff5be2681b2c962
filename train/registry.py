"""The estimator families, by name: one line each.

A new estimator is one module holding a :class:`~joint_calib.train.family.ModelFamily` instance
plus one line here (``name: "module:attribute"``). ``joint-calib train --model``'s choices, its
help, the defaults and every dispatch (training, inference, streaming, export, evaluation, the
model directory) come from this table; an unknown name is an error everywhere.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Any

from joint_calib.errors import ModelError

from .family import ModelFamily

FAMILIES: dict[str, str] = {
    "mlp": "joint_calib.train.window_models:MLP",
    "lstm": "joint_calib.train.window_models:LSTM",
    "dvbf": "joint_calib.train.dvbf:DVBF",
    "physics": "joint_calib.train.physics_family:PHYSICS",
    "mlp+physics": "joint_calib.train.prior:MLP_PHYSICS",
    "lstm+physics": "joint_calib.train.prior:LSTM_PHYSICS",
    "dvbf+physics": "joint_calib.train.prior:DVBF_PHYSICS",
}

DEFAULT = "lstm"
"""The paper's estimator: ``joint-calib train`` without ``--model``."""


def names() -> list[str]:
    """Every registered family name, in table order."""
    return list(FAMILIES)


def get(name: object, *, error: type[Exception] = ModelError, where: str = "") -> ModelFamily:
    """The family called ``name``; an unknown name is one line (``error``) with the known ones."""
    if not isinstance(name, str) or name not in FAMILIES:
        close = difflib.get_close_matches(str(name), names(), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        prefix = f"{where}: " if where else ""
        raise error(
            f"{prefix}model {name!r} is unknown{hint}; expected one of {', '.join(names())}"
        )
    module, _, attr = FAMILIES[name].partition(":")
    family = getattr(importlib.import_module(module), attr)
    if not isinstance(family, ModelFamily) or family.name != name:
        raise TypeError(f"registry entry {name!r} -> {FAMILIES[name]} is not that ModelFamily")
    return family


def family_of(model: Any) -> ModelFamily:
    """The family of a model object (its ``kind``)."""
    return get(getattr(model, "kind", None))


def build(kind: str, sensor_count: int, norm: Any = None, **arch: Any) -> Any:
    """A fresh model of family ``kind`` with its default architecture overridden by ``arch``."""
    family = get(kind)
    return family.build(sensor_count, norm, family.arch(arch))
