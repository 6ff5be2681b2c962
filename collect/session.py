"""One recording session from a rig file to a log: what ``joint-calib collect`` runs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from joint_calib.files import exclusive_lock
from joint_calib.rig import Rig, load_rig

from .log_paths import check_log_name, check_log_output

if TYPE_CHECKING:
    from .recorder import RecordResult, Speed

SPEEDS: dict[str, Speed] = {"realtime": "realtime", "max": "max"}
"""``--speed`` choices: the wall clock, or a simulated rig's simulated clock run flat out."""


def collect_session(
    rig_path: Path | None,
    out: Path,
    *,
    duration_s: float | None,
    seed: int,
    speed: str,
    force: bool = False,
    dry_run: bool = False,
    command_line: str | None = None,
    display: Callable[[Any], Any] | None = None,
) -> tuple[Rig, RecordResult]:
    """Check the rig (its hardware tables too) and the log's path, then record one session.

    The checks come before the recorder's heavy imports, so a bad rig or path fails fast.
    """
    check_log_name(out)
    from .backends.configs import check_rig

    rig, _ = check_rig(load_rig(rig_path), source=rig_path or None)
    check_log_output(out, force=force)

    from .recorder import record

    # The log is written in place, chunk by chunk, so that a crash loses at most the last second;
    # the lock keeps a second writer of the same file out for the whole session.
    with exclusive_lock(out):
        result = record(
            rig,
            out,
            duration_s=duration_s,
            seed=seed,
            speed=SPEEDS[speed],
            rig_path=rig_path,
            force=force,
            dry_run=dry_run,
            command_line=command_line,
            display=display,
        )
    return rig, result
