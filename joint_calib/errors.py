"""User-facing errors.

Every error a user can cause (a bad rig file, a log that is not MCAP, a missing channel) is raised
as a :class:`UserError`. The CLI turns it into one line on stderr and exit code 2; anything else is
a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """A problem with the user's input or environment: one line, exit code 2.

    The message should name the file, the field and the fix, e.g.
    ``rig.toml: limits.q0: min 1.2 > max 0.4; expected min <= max``.
    """

    exit_code = 2

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = str(path) if path is not None else None
        text = f"{self.path}: {message}" if self.path else message
        super().__init__(text)


class RigError(UserError):
    """The rig file is invalid."""


class LogError(UserError):
    """A log is unreadable, truncated beyond recovery, or lacks a needed channel."""


class DatasetError(UserError):
    """A dataset directory is missing, malformed or of an unknown version."""


class ModelError(UserError):
    """A model directory is corrupted or foreign."""


class DeviceError(UserError):
    """Hardware (trackers, sensors, robot) is missing or unreachable."""
