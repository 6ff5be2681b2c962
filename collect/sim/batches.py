"""Batches of the simulated sources joined along time (the sources and :func:`~.simulate` both)."""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

import numpy as np


def concat_batches(batches: list[Any]) -> Any:
    """Concatenate batches of one dataclass type along time (their ``truth`` too)."""
    if not batches:
        raise ValueError("nothing to concatenate")
    first = batches[0]
    changes: dict[str, Any] = {}
    for f in fields(first):
        v = getattr(first, f.name)
        if isinstance(v, np.ndarray):
            changes[f.name] = np.concatenate([getattr(b, f.name) for b in batches])
        elif f.name == "truth" and v is not None:
            changes[f.name] = concat_batches([b.truth for b in batches])
    return replace(first, **changes)
