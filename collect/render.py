"""What ``collect`` and ``import`` say about the log they wrote (shared by both commands)."""

from __future__ import annotations

from pathlib import Path


def wrote_line(path: Path, duration_s: float, joint: str, how: str) -> str:
    """``wrote PATH (1.23 MB): 60.0 s of JOINT HOW``."""
    return f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB): {duration_s:.1f} s of {joint} {how}"


def messages_line(counts: dict[str, int]) -> str:
    """``messages: /magnetic 3900, /target 3000, ...`` (topics in name order)."""
    return "messages: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
