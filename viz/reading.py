"""Reading a log for the review while the viewer's libraries load.

Importing ``rerun``, pandas and pydantic takes most of a second, and reading a log is mostly zstd
and numpy, which run outside the interpreter; so the viz command starts the read in a thread and
imports them meanwhile (a 10-minute log: the read is about a quarter of the whole command).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from joint_calib.collect.log_format import (
    TOPIC_EVENTS,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    Log,
    read_log,
)

VIEWED_TOPICS = (
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_EVENTS,
    TOPIC_SIM_TRUTH,
)
"""The channels the review decodes; others (/sim/tracker_truth) are listed in the session page
but not decoded, which saves a seventh of the reading time of a simulated log."""


def read_viewed(path: str | Path) -> Log:
    """The log at ``path`` with the channels the review shows decoded."""
    return read_log(path, topics=VIEWED_TOPICS)


class LogPrefetch:
    """:func:`read_viewed` in a daemon thread; :meth:`result` waits for it and raises what it
    raised (a bad log is the same one-line error as without the thread)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._out: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            self._out["log"] = read_viewed(self.path)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller by result()
            self._out["error"] = exc

    def result(self) -> Log:
        self._thread.join()
        if "error" in self._out:
            raise self._out["error"]
        return self._out["log"]
