"""Where a log may be written: the checks every command that writes one makes first."""

from __future__ import annotations

from pathlib import Path

from joint_calib.errors import LogError
from joint_calib.files import output_path


def check_log_name(out: Path) -> None:
    """A log is written as ``*.mcap``: Foxglove, Rerun and ``joint-calib info``
    go by the extension."""
    if out.suffix.lower() != ".mcap":
        example = out.with_suffix(".mcap").name if out.name else "session.mcap"
        raise LogError(f"expected a .mcap file name for the log (e.g. -o {example})", path=out)


def check_log_output(out: Path, *, force: bool) -> None:
    """``out`` names a file a new log may take (an existing one only with ``force``)."""
    if out.is_dir():
        raise LogError(
            "is a folder; give the log's file name, e.g. -o FOLDER/session.mcap", path=out
        )
    output_path(out, force=force)
