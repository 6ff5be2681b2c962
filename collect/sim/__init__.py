"""The digital twin of the joint: magpylib field, an imperfect robot, two trackers, two clocks.

Build the simulated devices of a rig with :func:`make_sim_devices`; they share one
:class:`SimWorld` (also ``magnetic_source.world``) whose :meth:`SimWorld.sim_truth_metadata`
lists everything injected. Every batch a simulated source returns carries its truth
(``batch.truth``). :func:`simulate` runs the devices in lock-step without writing a log (tests,
benchmarks, quick experiments); the recorder does the same with a writer attached.

Truth semantics (for calibrate and the tests):

* ``/sim/truth`` — one row per magnetic reading, dropped ones included (with ``[sim.delivery]
  kind = "bus-ros"``: one per message the host receives, a repeat carrying the same conversion
  again); ``true_time_ns`` is the physical instant (host clock) the reading was taken,
  ``publish_time_ns`` = that + ``magnetic_clock_offset_ns``, ``log_time_ns`` = when the host
  received it (transport delay + jitter, or the bus and ROS latency); ``q``/``quat`` the true
  joint orientation then; ``field_true_mT`` the noise-free field; ``injected`` the ``INJECT_*``
  bits actually applied to that reading per sensor (``INJECT_DEAD`` on every reading of a dead
  sensor).
* ``/sim/tracker_truth`` — one row per poll; ``true_time_ns`` = poll − tracker latency (the
  instant the poses describe); ``relative_quat`` = ``X·R(q)·Y`` noise-free; ``injected`` the
  ``TRACKER_INJECT_*`` bits (dropout while lost; jump while the decaying offset after a loss
  exceeds the orientation noise, at least 0.01°).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from joint_calib.rig import Rig

from ..devices import Clock, SimClock
from ..log_format import MagneticBatch, TargetBatch, TrackerBatch
from .batches import concat_batches
from .sources import SimMagneticSource, SimRobotSink, SimTrackerSource
from .world import RobotResponse, SimWorld

__all__ = [
    "RobotResponse",
    "SimMagneticSource",
    "SimRobotSink",
    "SimRun",
    "SimTrackerSource",
    "SimWorld",
    "concat_batches",
    "make_sim_devices",
    "simulate",
]


def make_sim_devices(
    rig: Rig,
    seed: int,
    clock: Clock,
    block_s: float,
    *,
    start_ns: int | None = None,
    command_wait_s: float = 0.5,
) -> tuple[SimMagneticSource, SimTrackerSource, SimRobotSink]:
    """The simulated magnetic source, tracker source and robot sink of ``rig``, sharing one world.

    ``start_ns`` fixes the session's time origin (default: ``clock.now_ns()`` at first use).
    ``command_wait_s``: how long (wall time) a source waits for targets it needs before the
    simulated robot holds its last target.
    """
    world = SimWorld(rig, seed, start_ns, clock=clock, command_wait_s=command_wait_s)
    magnetic = SimMagneticSource(world, clock, block_s)
    trackers = SimTrackerSource(world, clock, block_s)
    sink = SimRobotSink(world)
    return magnetic, trackers, sink


@dataclass
class SimRun:
    """What :func:`simulate` produced."""

    world: SimWorld
    magnetic: MagneticBatch
    trackers: TrackerBatch
    targets: TargetBatch
    start_ns: int
    end_ns: int
    events: list[tuple[int, str, str]]


def simulate(
    rig: Rig,
    seed: int,
    duration_s: float,
    *,
    block_s: float = 1.0,
    start_ns: int = 1_700_000_000_000_000_000,
    drive: bool = True,
) -> SimRun:
    """Run the simulated devices in lock-step on a :class:`SimClock`, as ``--speed max`` does.

    Each block: command the targets of the whole block window (``drive``; else the world follows
    the rig's trajectory itself), then read the trackers and the magnetic source. Samples at or
    after the end are dropped.
    """
    from ..trajectory import make_trajectory

    clock = SimClock(start_ns)
    magnetic, trackers, sink = make_sim_devices(rig, seed, clock, block_s, start_ns=start_ns)
    trajectory = make_trajectory(rig, seed)
    end_ns = start_ns + int(round(duration_s * 1e9))
    block_ns = int(round(block_s * 1e9))
    period_ns = 1e9 / rig.trajectory.target_rate_hz
    mags: list[MagneticBatch] = []
    trks: list[TrackerBatch] = []
    tgts: list[TargetBatch] = []
    events: list[tuple[int, str, str]] = []
    devices = [magnetic, trackers] + ([sink] if drive else [])
    for dev in devices:
        dev.connect()
    try:
        k = 0
        t = start_ns
        while t < end_ns:
            # targets for the sources' whole window, even past the end (else they wait for them)
            t_next = t + block_ns
            k_next = int(np.ceil((t_next - start_ns) / period_ns - 1e-9))
            tk = start_ns + np.round(np.arange(k, k_next) * period_ns).astype(np.int64)
            batch = TargetBatch(tk, tk.copy(), trajectory.targets((tk - start_ns) / 1e9))
            k = k_next
            if drive:
                sink.send(batch)
            tgts.append(_clip(batch, end_ns))
            trks.append(_clip(trackers.read(), end_ns))
            mags.append(_clip(magnetic.read(), end_ns))
            for dev in (magnetic, trackers, sink):
                events.extend(dev.drain_events())
            t = t_next
    finally:
        for dev in devices:
            dev.disconnect()
    return SimRun(
        magnetic.world,
        concat_batches(mags),
        concat_batches(trks),
        concat_batches(tgts),
        start_ns,
        end_ns,
        events,
    )


def _clip(batch: Any, end_ns: int) -> Any:
    keep = batch.log_time_ns < end_ns
    truth = getattr(batch, "truth", None)
    if keep.all() and (truth is None or (truth.log_time_ns < end_ns).all()):
        return batch
    changes = {
        f.name: getattr(batch, f.name)[keep]
        for f in fields(batch)
        if isinstance(getattr(batch, f.name), np.ndarray)
    }
    if truth is not None:
        changes["truth"] = _clip(truth, end_ns)
    return replace(batch, **changes)
