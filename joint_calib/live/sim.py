"""A simulated rig in real time, for ``joint-calib estimate``: the joint on a random walk.

The world is simulated in lock-step blocks on a simulated clock a little ahead of the wall clock
(as ``--speed max`` does, so magpylib computes whole blocks at once instead of one reading at a
time), and every sample is released when the wall clock reaches its receive time (``log_time``).
So a consumer sees readings arrive one by one at the rig's rate, as from the robot, while the
simulation costs a few per cent of a core per joint.

The simulation runs in a child process per joint, as the robot runs outside the estimating
process: in the same interpreter its block computations hold the GIL for milliseconds at a time,
which the estimates of every joint waited for (a 30 ms p99 latency with five joints).
"""

from __future__ import annotations

import bisect
import contextlib
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from joint_calib.collect.devices import SimClock
from joint_calib.collect.log_format import MagneticBatch, TargetBatch, TrackerBatch
from joint_calib.collect.sim import concat_batches, make_sim_devices
from joint_calib.collect.trajectory import make_trajectory
from joint_calib.rig import Rig

BLOCK_S = 0.25
"""Simulated time per lock-step block."""
LEAD_S = 0.3
"""How far ahead of the wall clock the simulation runs (more than a block, so a block is always
ready before its first reading is due, with room for a busy machine)."""
START_DELAY_S = 0.2
"""The simulated session starts this long after its process is ready: time to connect the rest."""
YIELD_S = 3e-4
"""The last part of the wait for a reading, spent in ``sched_yield`` instead of a sleep: a sleep
of a few milliseconds wakes 0.15–0.3 ms late on a virtual machine (0.22 ms p50 measured on a
2-core cloud VM; 1 µs p50 with the yields), lateness that would count as the estimator's latency
although a device's reading is stamped when it arrives. Costs 2 % of a core. For a joint alone
in its process only: several joints' threads yielding take the GIL from each other's estimates
and 2 % of a core each (five simulated joints in one process measured no better with them: p99
3.5–6.7 ms either way, in two rounds)."""
_yield = getattr(os, "sched_yield", None) or (lambda: time.sleep(0))  # (not on Windows)
START_TIMEOUT_S = 60.0
"""How long ``connect()`` waits for the simulation process to be ready (imports, magpylib)."""


@dataclass
class Due:
    """What came due since the last call: readings (with their truth), polls, targets, events."""

    magnetic: MagneticBatch | None = None
    trackers: TrackerBatch | None = None
    targets: TargetBatch | None = None
    events: list[tuple[int, str, str]] | None = None


def _row_fields(batch: Any) -> list[str]:
    """The fields of a batch that hold one entry per row."""
    n = len(batch.log_time_ns)
    return [
        f.name
        for f in fields(batch)
        if isinstance(getattr(batch, f.name), np.ndarray)
        and getattr(batch, f.name).shape[:1] == (n,)
    ]


def _slice(batch: Any, rows: list[str], a: int, b: int, **also: Any) -> Any:
    """Rows ``a:b`` of a batch (views, no copy); ``rows`` its per-row fields."""
    values = dict(vars(batch))  # (a dataclass's fields, all of them init fields)
    for name in rows:
        values[name] = values[name][a:b]
    values.update(also)
    return type(batch)(**values)


class _Pending:
    """A time-ordered queue of one stream's batches, released by receive time (``log_time``).

    A batch's truth rows are released by their own receive times (a dropped reading has a truth
    row but no reading), so the truth of a reading comes out with the reading. The receive
    times are kept as lists (bisected in Python: a reading is due every 15 ms, and each release
    is of a row or two, where numpy's per-call cost would dominate)."""

    def __init__(self) -> None:
        # [batch, its per-row fields, log times, next row, truth, its fields, its times, next]
        self._batches: list[list[Any]] = []

    def add(self, batch: Any) -> None:
        truth = getattr(batch, "truth", None) if batch is not None else None
        if batch is None or (len(batch) == 0 and (truth is None or len(truth) == 0)):
            return
        self._batches.append(
            [batch, _row_fields(batch), batch.log_time_ns.tolist(), 0]
            + (
                [truth, _row_fields(truth), truth.log_time_ns.tolist(), 0]
                if truth is not None
                else [None, [], [], 0]
            )
        )

    def next_ns(self) -> int | None:
        for entry in self._batches:
            times, i = entry[2], entry[3]
            if i < len(times):
                return int(times[i])
        return None

    def release(self, t_ns: int) -> Any:
        """Rows with ``log_time <= t_ns``, oldest first (``None`` if there are none)."""
        parts = []
        while self._batches:
            entry = self._batches[0]
            batch, rows, times, i, truth, truth_rows, truth_times, ti = entry
            j = bisect.bisect_right(times, t_ns, lo=i)
            tj = bisect.bisect_right(truth_times, t_ns, lo=ti)
            if j > i or tj > ti:
                if truth is None:
                    parts.append(_slice(batch, rows, i, j))
                else:
                    parts.append(_slice(batch, rows, i, j, truth=_slice(truth, truth_rows, ti, tj)))
            entry[3], entry[7] = j, tj
            if j >= len(times) and tj >= len(truth_times):
                self._batches.pop(0)
                continue
            break
        if not parts:
            return None
        return parts[0] if len(parts) == 1 else concat_batches(parts)


class _SimWorld:
    """What the estimating process needs of the child's world: its ``sim_truth`` metadata."""

    def __init__(self, metadata: dict[str, Any]):
        self._metadata = metadata

    def sim_truth_metadata(self) -> dict[str, Any]:
        return self._metadata


class _Simulation:
    """The joint's world, devices and trajectory, generating blocks ahead of the wall clock (in
    the child process)."""

    def __init__(self, rig: Rig, seed: int, block_s: float, with_trackers: bool, start_ns: int):
        self.rig, self.start_ns, self.with_trackers = rig, start_ns, with_trackers
        self.block_ns = int(round(block_s * 1e9))
        self.magnetic, self.trackers, self.sink = make_sim_devices(
            rig, seed, SimClock(start_ns), block_s, start_ns=start_ns
        )
        self.trajectory = make_trajectory(rig, seed)
        self.devices = [self.magnetic, self.sink] + ([self.trackers] if with_trackers else [])
        self._k = 0
        self.generated_ns = start_ns

    def block(self) -> tuple[Any, ...]:
        """One block: (targets sent, tracker polls, magnetic readings, events)."""
        period_ns = 1e9 / self.rig.trajectory.target_rate_hz
        t_next = self.generated_ns + self.block_ns
        k_next = int(np.ceil((t_next - self.start_ns) / period_ns - 1e-9))
        tk = self.start_ns + np.round(np.arange(self._k, k_next) * period_ns).astype(np.int64)
        targets = TargetBatch(tk, tk.copy(), self.trajectory.targets((tk - self.start_ns) / 1e9))
        self._k = k_next
        sent = self.sink.send(targets)
        trackers = self.trackers.read() if self.with_trackers else None
        magnetic = self.magnetic.read()
        events = [
            e for dev in (self.magnetic, self.trackers, self.sink) for e in dev.drain_events()
        ]
        self.generated_ns = t_next
        return sent, trackers, magnetic, events


def _simulate(
    conn: Any, rig: Rig, seed: int, block_s: float, lead_s: float, with_trackers: bool
) -> None:
    """The child process: build the world, say hello (its sim_truth metadata, which holds the
    start time), then send blocks ``lead_s`` ahead of the wall clock until told to stop or the
    parent is gone.

    The terminal's Ctrl-C reaches the whole process group; the parent stops this process (its
    "stop"), so the child ignores SIGINT instead of dying under the parent's feet."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        start_ns = time.time_ns() + int(START_DELAY_S * 1e9)
        sim = _Simulation(rig, seed, block_s, with_trackers, start_ns)
        for dev in sim.devices:
            dev.connect()
        conn.send(("hello", sim.magnetic.world.sim_truth_metadata()))
        lead_ns = int(round(lead_s * 1e9))
        while True:
            while sim.generated_ns < time.time_ns() + lead_ns:
                conn.send(("block", *sim.block()))
            wait = (sim.generated_ns - lead_ns - time.time_ns()) / 1e9
            if conn.poll(max(0.005, min(wait, block_s))):
                break  # "stop" (or the parent closed its end)
    except (BrokenPipeError, EOFError, KeyboardInterrupt):
        return  # the parent is gone or interrupted: nothing to report to
    except BaseException as exc:  # noqa: BLE001 - surfaced by the parent's read()
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except (BrokenPipeError, OSError):
            pass
    finally:
        conn.close()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while a child process starts, so that it inherits the disposition from its
    first instruction (a Ctrl-C during its imports would otherwise kill it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class PacedSimRig:
    """One simulated joint (its world, magnetic source, trackers and robot) on the wall clock.

    ``read()`` blocks until the next reading is due (or ``timeout_s``) and returns everything due
    by then; readings are stamped as the simulated devices stamp them (``log_time`` = receive time
    on the host clock, ``publish_time`` = the sensor clock), so a log of them is a log as
    ``joint-calib collect`` writes it. The simulation itself runs in a child process (started on
    construction, so that several joints start at once); ``connect()`` waits until it is ready.
    """

    def __init__(
        self,
        rig: Rig,
        seed: int = 0,
        *,
        block_s: float = BLOCK_S,
        lead_s: float = LEAD_S,
        with_trackers: bool = True,
        yield_s: float = 0.0,
    ):
        if rig.sim is None:
            raise ValueError("a simulated rig needs a [sim] table")
        self.rig, self.seed = rig, int(seed)
        self.with_trackers = with_trackers
        self._yield_ns = int(yield_s * 1e9)  # the wait's last part in yields (:data:`YIELD_S`)
        self.world: _SimWorld | None = None
        self._mag, self._trk, self._tgt = _Pending(), _Pending(), _Pending()
        self._events: list[tuple[int, str, str]] = []
        self._cv = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        # spawn: a fork of a process with threads (rosbridge, other joints) can inherit held locks
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_simulate,
            args=(child, rig, self.seed, block_s, lead_s, with_trackers),
            name=f"sim-{rig.joint.name}",
            daemon=True,
        )
        with _sigint_ignored():
            self._proc.start()
        child.close()

    # -- lifecycle
    def connect(self) -> None:
        if not self._conn.poll(START_TIMEOUT_S):
            self.disconnect()
            raise RuntimeError(f"the simulated {self.rig.joint.name} did not start")
        kind, *rest = self._receive()
        if kind != "hello":
            self.disconnect()
            raise RuntimeError(f"the simulated {self.rig.joint.name} failed: {rest[0]}")
        self.world = _SimWorld(rest[0])  # its metadata holds the session's start_ns
        self._thread = threading.Thread(target=self._pump, name="sim-rig", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        self._stopping = True
        try:
            self._conn.send("stop")
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5)
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._conn.close()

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

    # -- the simulation's blocks, as they come
    def _receive(self) -> tuple[Any, ...]:
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            return ("error", "its process ended")

    def _pump(self) -> None:
        while not self._stopping:
            message = self._receive()
            if message[0] == "block":
                sent, trackers, magnetic, events = message[1:]
                with self._cv:
                    self._tgt.add(sent)
                    self._trk.add(trackers)
                    self._mag.add(magnetic)
                    self._events.extend(events)
                    self._cv.notify_all()
                continue
            if not self._stopping:
                self.error = RuntimeError(
                    f"the simulated {self.rig.joint.name} failed: {message[-1]}"
                )
            with self._cv:
                self._cv.notify_all()
            return

    # -- the consumer
    def read(self, timeout_s: float = 0.1) -> Due:
        """Block until a reading is due (at most ``timeout_s``); return everything due.

        The tracker polls and events due when the call begins are released then, before the
        wait: they feed no estimate, so the reading's own release is all that lies between its
        receive time and its estimate. The wait's last ``yield_s`` (:data:`YIELD_S`) are yields,
        not a sleep, so that the reading is delivered at its receive time."""
        deadline = time.time_ns() + int(timeout_s * 1e9)
        with self._cv:
            polls, events = self._release_polls(time.time_ns())
        while True:
            if self.error is not None:
                raise self.error
            now = time.time_ns()
            with self._cv:
                due = self._mag.next_ns()
                if due is not None and due <= now:
                    return self._release(now, polls, events)
                if due is None and now < deadline:
                    self._cv.wait(min(0.05, (deadline - now) / 1e9))
                    continue
            if due is None or now >= deadline:  # (no reading due: only past the deadline)
                with self._cv:
                    return self._release(now, polls, events)
            wait_ns = min(due, deadline) - now
            if wait_ns > self._yield_ns:
                time.sleep((wait_ns - self._yield_ns) / 1e9)
            else:
                _yield()  # (releases the GIL: other joints' threads run meanwhile)

    def _release_polls(self, now_ns: int) -> tuple[Any, list[tuple[int, str, str]]]:
        """The tracker polls and events due by ``now_ns`` (under the condition's lock)."""
        events = [e for e in self._events if e[0] <= now_ns]
        if events:
            self._events = [e for e in self._events if e[0] > now_ns]
        return self._trk.release(now_ns), events

    def _release(self, now_ns: int, polls: Any, events: list[tuple[int, str, str]]) -> Due:
        return Due(
            magnetic=self._mag.release(now_ns),
            trackers=polls,
            targets=self._tgt.release(now_ns),
            events=events or None,
        )
