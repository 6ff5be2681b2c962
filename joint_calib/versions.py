"""One migration path for every versioned file format: the raw JSON object is stepped from its
version to the current one before its typed model reads it, and a version with no step is refused
in one line. Each format's owner keeps its steps beside its model (the calibration file and a
dataset's ``meta/info.json`` in calibrate, a model directory's ``config.json`` in train, an
import's metadata record in collect); this is the loop they share."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TypeAlias, TypeVar

from pydantic import JsonValue

Raw: TypeAlias = dict[str, JsonValue]
"""A format's JSON object as read, before its model checks it."""
Step: TypeAlias = Callable[[Raw], Raw]
R = TypeVar("R", bound=Mapping[str, object])
"""The JSON object's type as its owner reads it (``Raw``, or ``dict[str, object]``)."""


def step_to(version: str, note: str) -> Step:
    """A step that only renames the version: the older files hold a subset of the newer fields
    (``note`` says what they lack, for the reader of the code); ``migrated_from`` records the
    version the file was written in (the first step's, through a chain of them)."""

    def step(raw: Raw) -> Raw:
        written = raw.get("migrated_from") or raw.get("format_version")
        return {**raw, "format_version": version, "migrated_from": written}

    step.__doc__ = note
    return step


def migrate(
    raw: R,
    *,
    current: str,
    steps: Mapping[str, Callable[[R], R]],
    refuse: Callable[[str, object], Exception],
    key: str = "format_version",
    absent: str = "",
) -> R:
    """``raw`` stepped to version ``current`` (its ``key``; ``absent`` where a file has none);
    ``refuse(version, software_version)`` is raised for a version there is no step from (newer,
    or unknown). Versions compare as text, so ``2`` and ``"2"`` are the same version."""
    version = str(raw.get(key) or absent)
    while version != current:
        step = steps.get(version)
        if step is None:
            raise refuse(version, raw.get("software_version"))
        raw = step(raw)
        version = str(raw[key])
    return raw
