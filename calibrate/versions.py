"""One migration path for the formats calibrate owns (the calibration file, a dataset's
``meta/info.json``): the raw JSON object is stepped from its version to the current one before
its typed model reads it, and a version with no step is refused in one line."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TypeAlias

from pydantic import JsonValue

Raw: TypeAlias = dict[str, JsonValue]
"""A format's JSON object as read, before its model checks it."""
Step: TypeAlias = Callable[[Raw], Raw]


def step_to(version: str, note: str) -> Step:
    """A step that only renames the version: the older files hold a subset of the newer fields
    (``note`` says what they lack, for the reader of the code); ``migrated_from`` records it."""

    def step(raw: Raw) -> Raw:
        return {**raw, "format_version": version, "migrated_from": raw.get("format_version")}

    step.__doc__ = note
    return step


def migrate(
    raw: Raw,
    *,
    current: str,
    steps: Mapping[str, Step],
    refuse: Callable[[str, JsonValue], Exception],
) -> Raw:
    """``raw`` stepped to version ``current``; ``refuse(version, software_version)`` is raised
    for a version there is no step from (newer, or unknown)."""
    version = str(raw.get("format_version") or "")
    while version != current:
        step = steps.get(version)
        if step is None:
            raise refuse(version, raw.get("software_version"))
        raw = step(raw)
        version = str(raw["format_version"])
    return raw
