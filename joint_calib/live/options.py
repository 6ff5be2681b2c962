"""How one estimate session runs, besides its joints: the command line's settings as one record.

Its own module, so that the session (library) and the command (``live.cli``, which fills it) both
import it and neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Options:
    """Everything of the command line but the joints (also used by tests and benchmarks)."""

    out: Path | None = None
    force: bool = False
    duration_s: float | None = None
    seed: int = 0
    watchdog_s: float | None = None
    publish: bool = True
    rosbridge: str | None = None
    topics: dict[str, str] = field(default_factory=dict)
    trackers: bool | None = None  # None: the simulated rig's, not hardware's
    report: bool = False
    as_json: bool = False
    quiet: bool = False
    viewer: str | None = None  # "serve" | "spawn"
    host: str | None = None
    grpc_port: int = 9876
    web_port: int = 9877
    frame: str = "joint"  # "tracker": publish a model trained in a tracker's frame anyway
    together: bool = True  # the joints of one subscription on one thread, batched (loop.py)
