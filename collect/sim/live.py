"""A simulated rig in real time, for ``joint-calib estimate``: the joint on a random walk.

The world is simulated in lock-step blocks on a simulated clock a little ahead of the wall clock
(as ``--speed max`` does, so magpylib computes whole blocks at once instead of one reading at a
time), and every sample is released when the wall clock reaches its receive time (``log_time``).
So a consumer sees readings arrive one by one at the rig's rate, as from the robot, while the
simulation costs a few per cent of a core per joint.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from joint_calib.rig import Rig

from ..devices import SimClock
from ..log_format import MagneticBatch, TargetBatch, TrackerBatch
from ..trajectory import make_trajectory
from . import concat_batches, make_sim_devices

BLOCK_S = 0.25
"""Simulated time per lock-step block."""
LEAD_S = 0.3
"""How far ahead of the wall clock the simulation runs (more than a block, so a block is always
ready before its first reading is due, with room for a busy machine)."""
START_DELAY_S = 0.2
"""The simulated session starts this long after the rig is built: time to connect the rest."""


@dataclass
class Due:
    """What came due since the last call: readings (with their truth), polls, targets, events."""

    magnetic: MagneticBatch | None = None
    trackers: TrackerBatch | None = None
    targets: TargetBatch | None = None
    events: list[tuple[int, str, str]] | None = None


def _slice(batch: Any, a: int, b: int) -> Any:
    """Rows ``a:b`` of a batch (views, no copy)."""
    n = len(batch.log_time_ns)
    changes = {
        f.name: getattr(batch, f.name)[a:b]
        for f in fields(batch)
        if isinstance(getattr(batch, f.name), np.ndarray)
        and getattr(batch, f.name).shape[:1] == (n,)
    }
    return replace(batch, **changes)


class _Pending:
    """A time-ordered queue of one stream's batches, released by receive time (``log_time``).

    A batch's truth rows are released by their own receive times (a dropped reading has a truth
    row but no reading), so the truth of a reading comes out with the reading."""

    def __init__(self) -> None:
        self._batches: list[list[Any]] = []  # [batch, next row, next truth row]

    def add(self, batch: Any) -> None:
        truth = getattr(batch, "truth", None) if batch is not None else None
        if batch is None or (len(batch) == 0 and (truth is None or len(truth) == 0)):
            return
        self._batches.append([batch, 0, 0])

    def next_ns(self) -> int | None:
        for batch, i, _ in self._batches:
            if i < len(batch):
                return int(batch.log_time_ns[i])
        return None

    def release(self, t_ns: int) -> Any:
        """Rows with ``log_time <= t_ns``, oldest first (``None`` if there are none)."""
        parts = []
        while self._batches:
            entry = self._batches[0]
            batch, i, ti = entry
            j = int(np.searchsorted(batch.log_time_ns, t_ns, side="right"))
            truth = getattr(batch, "truth", None)
            tj = (
                int(np.searchsorted(truth.log_time_ns, t_ns, side="right"))
                if truth is not None
                else 0
            )
            if j > i or tj > ti:
                part = _slice(batch, i, j)
                if truth is not None:
                    part = replace(part, truth=_slice(truth, ti, tj))
                parts.append(part)
            entry[1], entry[2] = j, tj
            if j >= len(batch) and (truth is None or tj >= len(truth)):
                self._batches.pop(0)
                continue
            break
        if not parts:
            return None
        return parts[0] if len(parts) == 1 else concat_batches(parts)


class PacedSimRig:
    """One simulated joint (its world, magnetic source, trackers and robot) on the wall clock.

    ``read()`` blocks until the next reading is due (or ``timeout_s``) and returns everything due
    by then; readings are stamped as the simulated devices stamp them (``log_time`` = receive time
    on the host clock, ``publish_time`` = the sensor clock), so a log of them is a log as
    ``joint-calib collect`` writes it.
    """

    def __init__(
        self,
        rig: Rig,
        seed: int = 0,
        *,
        start_ns: int | None = None,
        block_s: float = BLOCK_S,
        lead_s: float = LEAD_S,
        with_trackers: bool = True,
    ):
        if rig.sim is None:
            raise ValueError("a simulated rig needs a [sim] table")
        self.rig, self.seed = rig, int(seed)
        self.block_ns = int(round(block_s * 1e9))
        self.lead_ns = int(round(lead_s * 1e9))
        # start a little later, so the first blocks are ready when the first reading is due
        self.start_ns = int(
            start_ns if start_ns is not None else time.time_ns() + START_DELAY_S * 1e9
        )
        self.clock = SimClock(self.start_ns)
        self.magnetic, self.trackers, self.sink = make_sim_devices(
            rig, self.seed, self.clock, block_s, start_ns=self.start_ns
        )
        self.world = self.magnetic.world
        self.with_trackers = with_trackers
        self.trajectory = make_trajectory(rig, self.seed)
        self._k = 0
        self._generated_ns = self.start_ns
        self._mag, self._trk, self._tgt = _Pending(), _Pending(), _Pending()
        self._events: list[tuple[int, str, str]] = []
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # -- lifecycle
    def connect(self) -> None:
        devices = [self.magnetic, self.sink] + ([self.trackers] if self.with_trackers else [])
        for dev in devices:
            dev.connect()
        self._generate_until(self.start_ns + self.lead_ns)  # the first blocks, before any wait
        self._thread = threading.Thread(target=self._run, name="sim-rig", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for dev in (self.magnetic, self.trackers, self.sink):
            dev.disconnect()

    def __enter__(self) -> PacedSimRig:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "sim (real time)",
            "seed": self.seed,
            "trajectory": self.rig.trajectory.kind,
            "trackers": self.with_trackers,
        }

    # -- the simulation, ahead of the wall clock
    def _generate_until(self, t_ns: int) -> None:
        rate = self.rig.trajectory.target_rate_hz
        period_ns = 1e9 / rate
        while self._generated_ns < t_ns and not self._stop.is_set():
            t_next = self._generated_ns + self.block_ns
            k_next = int(np.ceil((t_next - self.start_ns) / period_ns - 1e-9))
            tk = self.start_ns + np.round(np.arange(self._k, k_next) * period_ns).astype(np.int64)
            targets = TargetBatch(
                tk, tk.copy(), self.trajectory.targets((tk - self.start_ns) / 1e9)
            )
            self._k = k_next
            sent = self.sink.send(targets)
            trackers = self.trackers.read() if self.with_trackers else None
            magnetic = self.magnetic.read()
            events = [
                e for dev in (self.magnetic, self.trackers, self.sink) for e in dev.drain_events()
            ]
            with self._cv:
                self._tgt.add(sent)
                self._trk.add(trackers)
                self._mag.add(magnetic)
                self._events.extend(events)
                self._generated_ns = t_next
                self._cv.notify_all()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._generate_until(time.time_ns() + self.lead_ns)
                wait = (self._generated_ns - self.lead_ns - time.time_ns()) / 1e9
                self._stop.wait(max(0.005, min(wait, self.block_ns / 1e9)))
        except BaseException as exc:  # noqa: BLE001 - surfaced by read()
            self.error = exc
            with self._cv:
                self._cv.notify_all()

    # -- the consumer
    def read(self, timeout_s: float = 0.1) -> Due:
        """Block until a reading is due (at most ``timeout_s``); return everything due."""
        deadline = time.time_ns() + int(timeout_s * 1e9)
        while True:
            if self.error is not None:
                raise self.error
            now = time.time_ns()
            with self._cv:
                due = self._mag.next_ns()
                if due is not None and due <= now:
                    return self._release(now)
                if due is None and now < deadline:
                    self._cv.wait(min(0.05, (deadline - now) / 1e9))
                    continue
            if now >= deadline:
                with self._cv:
                    return self._release(now)
            # sleep to the next reading's receive time; short sleeps are precise to ~0.1 ms
            time.sleep(max(0.0, (min(due, deadline) - now) / 1e9))

    def _release(self, now_ns: int) -> Due:
        events, self._events = self._events, []
        due_events = [e for e in events if e[0] <= now_ns]
        self._events = [e for e in events if e[0] > now_ns]
        return Due(
            magnetic=self._mag.release(now_ns),
            trackers=self._trk.release(now_ns),
            targets=self._tgt.release(now_ns),
            events=due_events or None,
        )
