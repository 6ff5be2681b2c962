"""The recorder: drive the joint along a trajectory and log every stream into one MCAP file.

One recorder for the simulated rig and the robot. In real time (the default, and the only mode
for hardware) each source runs in its own thread, blocking on its device, and feeds one writer
through a queue; the targets are commanded on a tick of the host's clock, kept on monotonic
time (a step of the wall clock is logged, never a reason to stop or to stall). ``--speed max``
runs the very same steps in lock-step blocks on a simulated clock, as fast as the machine allows.

Crash safety comes from the writer (chunks closed and fsync-ed every second); SIGINT/SIGTERM stop
cleanly: the file is finished and a summary printed.
"""

from __future__ import annotations

import contextlib
import getpass
import inspect
import json
import math
import platform
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w

from joint_calib import __version__
from joint_calib.errors import LogError, UserError
from joint_calib.rig import Rig, default_rig_path, load_rig, rig_text
from joint_calib.signals import StopOnSignal, quick_thread_switching

from .backends.ticker import SteadyWallClock
from .devices import Clock, SimClock
from .factory import Devices, make_devices
from .log_format import TRACKING_RUNNING_OK, LogWriter, MagneticBatch, TargetBatch, TrackerBatch
from .trajectory import make_trajectory

Speed = Literal["realtime", "max"]

MAX_SPEED_BLOCK_S = 1.0
"""Block length in ``--speed max``: the window each simulated device reads at a time."""
MAX_SPEED_STEP_WINDOWS = 10
"""Windows per lock-step step in ``--speed max``: devices that can read several windows in one
pass (the simulated ones) produce this many at once, the same samples as one window at a time, for
a tenth of the per-call cost; the last step reads only the windows up to the end."""
REALTIME_BLOCK_S = 0.02
"""Block length of simulated devices in real time (they pace themselves to the host's clock)."""
WALL_CHECK_NS = 200_000_000
"""How often a real-time session looks for a step of the wall clock."""


@dataclass
class StreamStats:
    """Counters for the live display and the final summary."""

    name: str
    expected_hz: float
    count: int = 0
    last_t_ns: int | None = None
    gaps: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=4096))

    def add(self, t_ns: np.ndarray) -> None:
        if len(t_ns) == 0:
            return
        if self.last_t_ns is not None:
            dt = np.diff(np.concatenate([[self.last_t_ns], t_ns]))
        else:
            dt = np.diff(t_ns)
        self.gaps += int(np.sum(dt > 3e9 / self.expected_hz))
        self.count += len(t_ns)
        self.last_t_ns = int(t_ns[-1])
        self.recent.extend(t_ns.tolist())

    def rate(self, now_ns: int, window_s: float = 2.0) -> float:
        start = now_ns - int(window_s * 1e9)
        n = sum(1 for t in self.recent if t >= start)
        return n / window_s


@dataclass
class RecordResult:
    path: Path
    duration_s: float
    wall_s: float
    message_counts: dict[str, int]
    stopped_by: str  # "duration", "signal", "error"
    stats: dict[str, StreamStats]


def _session_metadata(
    rig: Rig, seed: int, speed: Speed, start_ns: int, command_line: str | None
) -> dict[str, Any]:
    return {
        "software_version": __version__,
        "start_time_utc": datetime.fromtimestamp(start_ns / 1e9, UTC).isoformat(),
        "start_time_ns": str(start_ns),
        "command_line": command_line or " ".join(sys.argv),
        "seed": str(seed),
        "speed": speed,
        "host": platform.node(),
        "user": _user(),
        "python": platform.python_version(),
        "joint": rig.joint.name,
    }


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001 - no passwd entry in some containers
        return ""


def record(
    rig: Rig,
    out_path: str | Path,
    *,
    duration_s: float | None = 60.0,
    seed: int = 0,
    speed: Speed = "realtime",
    rig_path: str | Path | None = None,
    force: bool = False,
    dry_run: bool = False,
    display: Callable[[Recorder], Any] | None = None,
    command_line: str | None = None,
    devices: Devices | None = None,
    stop_event: threading.Event | None = None,
) -> RecordResult:
    """Record one session. See :class:`Recorder`; this is the function the CLI calls."""
    rec = Recorder(
        rig,
        out_path,
        duration_s=duration_s,
        seed=seed,
        speed=speed,
        rig_path=rig_path,
        force=force,
        dry_run=dry_run,
        command_line=command_line,
        devices=devices,
        stop_event=stop_event,
    )
    return rec.run(display=display)


class Recorder:
    """One collection session: devices → writer, in real time or as fast as possible."""

    def __init__(
        self,
        rig: Rig,
        out_path: str | Path,
        *,
        duration_s: float | None = 60.0,
        seed: int = 0,
        speed: Speed = "realtime",
        rig_path: str | Path | None = None,
        force: bool = False,
        dry_run: bool = False,
        command_line: str | None = None,
        devices: Devices | None = None,
        stop_event: threading.Event | None = None,
    ):
        if speed not in ("realtime", "max"):
            raise UserError(f"--speed {speed!r}: expected 'realtime' or 'max'")
        if speed == "max" and not rig.is_simulated:
            raise UserError(
                '--speed max needs a simulated rig (magnetic.source and trackers.source = "sim"); '
                "hardware runs in real time"
            )
        if speed == "max" and duration_s is None:
            raise UserError(
                "--speed max needs a --duration > 0 (0 = until Ctrl-C works in real time only)"
            )
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise UserError(
                f"--duration {duration_s}: expected a positive number of seconds (0 = until "
                "Ctrl-C, real time only)"
            )
        self.rig = rig
        self.path = Path(out_path)
        if self.path.is_dir():
            raise LogError(
                "is a folder; give the log's file name, e.g. -o FOLDER/session.mcap", path=self.path
            )
        if self.path.exists() and not force:
            raise LogError(
                "log already exists; choose another -o path or pass --force to overwrite",
                path=self.path,
            )
        if not self.path.parent.exists():
            raise LogError(
                f"output folder {self.path.parent} does not exist; create it first", path=self.path
            )
        self.duration_s = duration_s
        self.seed = seed
        self.speed: Speed = speed
        self.rig_path = rig_path
        self.force = force
        self.dry_run = dry_run
        self.command_line = command_line
        # real time keeps every duration on the monotonic clock (a wall-clock step is an event)
        self.clock: Clock = SteadyWallClock() if speed == "realtime" else SimClock()
        self.block_s = REALTIME_BLOCK_S if speed == "realtime" else MAX_SPEED_BLOCK_S
        self._devices = devices
        self._external_stop = stop_event
        self.stats = {
            "magnetic": StreamStats("magnetic", rig.magnetic.rate_hz),
            "trackers": StreamStats("trackers", rig.trackers.rate_hz),
            "target": StreamStats("target", rig.trajectory.target_rate_hz),
        }
        self.start_ns = 0
        self.wall_start = 0.0
        self.devices: Devices | None = None
        self.tracker_state = "-"
        self.error: BaseException | None = None

    # -- progress for displays
    def elapsed_s(self) -> float:
        return (self.clock.now_ns() - self.start_ns) / 1e9 if self.start_ns else 0.0

    def remaining_s(self) -> float | None:
        return None if self.duration_s is None else max(0.0, self.duration_s - self.elapsed_s())

    def run(self, display: Callable[[Recorder], Any] | None = None) -> RecordResult:
        trajectory = make_trajectory(self.rig, self.seed)
        devices = self._devices or make_devices(
            self.rig, self.clock, seed=self.seed, block_s=self.block_s, dry_run=self.dry_run
        )
        self.devices = devices
        with contextlib.ExitStack() as stack, StopOnSignal(reason="duration") as stop:
            if self.speed == "realtime":
                # the network thread writes each target as soon as it is handed over, even while
                # the simulated sensors compute in another thread
                stack.enter_context(quick_thread_switching())
            # Connect everything BEFORE the log exists: a missing device leaves no partial log.
            for dev in devices.all():
                stack.enter_context(dev)
            # a robot that told its sink where the joint is: the trajectory starts there
            start_q = getattr(devices.robot, "start_q", None)
            if start_q is not None and hasattr(trajectory, "start_at"):
                trajectory.start_at(start_q)
            writer = LogWriter(
                self.path,
                joint_name=self.rig.joint.name,
                joint_id=self.rig.joint.id,
                sensor_ids=self.rig.magnetic.sensor_ids,
                joint_names=self.rig.robot.joint_names,
                tracker_serials=(self.rig.trackers.base_serial, self.rig.trackers.moving_serial),
                overwrite=self.force,
            )
            stack.callback(writer.close)
            self.start_ns = self.clock.now_ns()
            self.wall_start = time.monotonic()
            self._write_metadata(writer, devices)
            if (external := self._external_stop) is not None:

                def stop_when_asked() -> None:
                    external.wait()
                    stop.event.set()

                threading.Thread(target=stop_when_asked, daemon=True).start()
            ctx = display(self) if display else contextlib.nullcontext()
            with ctx:
                try:
                    if self.speed == "max":
                        self._run_lockstep(writer, devices, trajectory, stop)
                    else:
                        self._run_threads(writer, devices, trajectory, stop)
                except BaseException as exc:  # finish the file, then re-raise
                    stop.reason = "error"
                    self.error = exc
                    raise
            end_ns = self.clock.now_ns()
            if (planned := self._end_ns()) is not None:  # the simulated clock may stand at a
                end_ns = min(end_ns, planned)  # block's end
            writer.write_event(end_ns, f"session stopped ({stop.reason})")
        return RecordResult(
            path=self.path,
            duration_s=(end_ns - self.start_ns) / 1e9,
            wall_s=time.monotonic() - self.wall_start,
            message_counts=dict(writer.message_counts),
            stopped_by=stop.reason,
            stats=self.stats,
        )

    def _write_metadata(self, writer: LogWriter, devices: Devices) -> None:
        rig_dict = self.rig.to_dict()
        writer.add_metadata(
            "rig",
            {
                "json": json.dumps(rig_dict),
                "joint": self.rig.joint.name,
                "euler": self.rig.joint.euler,
            },
        )
        writer.add_metadata(
            "session",
            _session_metadata(self.rig, self.seed, self.speed, self.start_ns, self.command_line)
            | {"dry_run": str(self.dry_run).lower()},
        )
        writer.add_metadata(
            "devices",
            {
                "magnetic": json.dumps(devices.magnetic.describe()),
                "trackers": json.dumps(devices.trackers.describe()),
                "robot": json.dumps(devices.robot.describe()),
                "sensor_ids": json.dumps(self.rig.magnetic.sensor_ids),
                "base_tracker_serial": self.rig.trackers.base_serial,
                "moving_tracker_serial": self.rig.trackers.moving_serial,
            },
        )
        if devices.world is not None:
            writer.add_metadata(
                "sim_truth", {"json": json.dumps(devices.world.sim_truth_metadata())}
            )
        # The file as written when there is one (comments included); the default rig's own file
        # when the rig is the default; otherwise the rig as loaded, so the attachment never
        # disagrees with the rig metadata.
        if self.rig_path:
            text = rig_text(self.rig_path)
        elif self.rig == load_rig():
            text = rig_text(default_rig_path())
        else:
            text = tomli_w.dumps(rig_dict)
        writer.add_attachment("rig.toml", text.encode("utf-8"))
        writer.write_event(
            self.start_ns,
            f"session started: {self.rig.joint.name}, seed {self.seed}, speed {self.speed}",
        )
        writer.flush()

    # -- writing (one place for both modes)
    def _write(self, writer: LogWriter, item: Any) -> None:
        if isinstance(item, MagneticBatch):
            writer.write_magnetic(item)
            if item.truth is not None:
                writer.write_sim_truth(item.truth)
            self.stats["magnetic"].add(item.log_time_ns)
        elif isinstance(item, TrackerBatch):
            writer.write_trackers(item)
            if item.truth is not None:
                writer.write_sim_tracker_truth(item.truth)
            self.stats["trackers"].add(item.log_time_ns)
            if len(item):
                ok = item.pose_valid[-1] & (item.tracking_result[-1] == TRACKING_RUNNING_OK)
                self.tracker_state = " ".join(
                    f"{r}:{'ok' if o else 'LOST'}"
                    for r, o in zip(("base", "moving"), ok, strict=True)
                )
        elif isinstance(item, TargetBatch):
            if not self.dry_run:
                writer.write_targets(item)
            self.stats["target"].add(item.log_time_ns)
        elif isinstance(item, tuple):  # event
            t_ns, level, text = item
            writer.write_event(t_ns, text, level=level)

    def _events(self, devices: Devices) -> Iterator[tuple[int, str, str]]:
        for dev in devices.all():
            yield from dev.drain_events()

    def _targets(self, trajectory: Any, k0: int, k1: int) -> TargetBatch:
        period_ns = 1e9 / self.rig.trajectory.target_rate_hz
        k = np.arange(k0, k1)
        t_ns = self.start_ns + np.round(k * period_ns).astype(np.int64)
        q = trajectory.targets((t_ns - self.start_ns) / 1e9)
        return TargetBatch(t_ns, t_ns.copy(), q)

    def _end_ns(self) -> int | None:
        return (
            None if self.duration_s is None else self.start_ns + int(round(self.duration_s * 1e9))
        )

    def _run_lockstep(
        self, writer: LogWriter, devices: Devices, trajectory: Any, stop: StopOnSignal
    ) -> None:
        end_ns = self._end_ns()
        assert end_ns is not None  # --speed max runs for a duration (checked in __init__)
        rate = self.rig.trajectory.target_rate_hz
        k = 0
        block_ns = int(self.block_s * 1e9)
        sources = (devices.trackers, devices.magnetic)
        step = MAX_SPEED_STEP_WINDOWS if all(_reads_windows(d) for d in sources) else 1
        t_block = self.start_ns
        while t_block < end_ns and not stop.event.is_set():
            windows = min(step, -(-(end_ns - t_block) // block_ns))  # none past the end
            t_step = t_block + windows * block_ns
            t_next = min(t_step, end_ns)
            # Devices always produce whole windows, so command them whole (the last may overrun
            # the end); what lies past the end is clipped before writing.
            k_next = int(np.ceil((t_step - self.start_ns) * rate / 1e9 - 1e-9))
            targets = self._targets(trajectory, k, k_next)
            k = k_next
            sent = devices.robot.send(targets)
            if sent is not None:
                self._write(writer, _clip(sent, end_ns))
            # Devices read the windows ending at t_step (the simulated clock advances as they
            # "wait").
            if step > 1:
                items = tuple(_read_windows(d, windows) for d in sources)
            else:
                items = (devices.trackers.read(), devices.magnetic.read())
            for item in items:
                self._write(writer, _clip(item, end_ns))
            for ev in self._events(devices):
                self._write(writer, ev)
            self.clock.sleep_until(t_next)
            t_block = t_next

    def _run_threads(
        self, writer: LogWriter, devices: Devices, trajectory: Any, stop: StopOnSignal
    ) -> None:
        end_ns = self._end_ns()
        q: queue.Queue = queue.Queue(maxsize=10000)
        errors: list[BaseException] = []

        def guarded(fn: Callable[[], None]) -> Callable[[], None]:
            def run() -> None:
                try:
                    fn()
                except BaseException as exc:  # noqa: BLE001 - surfaced in the main thread
                    errors.append(exc)
                    stop.event.set()

            return run

        def reader(dev: Any) -> Callable[[], None]:
            def loop() -> None:
                while not stop.event.is_set():
                    item = dev.read()
                    # A batch whose readings were all dropped still carries their truth rows.
                    if item is not None and (
                        len(item) or (getattr(item, "truth", None) is not None and len(item.truth))
                    ):
                        q.put(item)

            return loop

        def commander() -> None:
            period_ns = 1e9 / self.rig.trajectory.target_rate_hz
            k = 0
            while not stop.event.is_set():
                t_k = self.start_ns + int(round(k * period_ns))
                if end_ns is not None and t_k >= end_ns:
                    return  # never command past the session's end
                if not self.clock.sleep_until(t_k, stop.event):
                    return
                sent = devices.robot.send(self._targets(trajectory, k, k + 1))
                if sent is not None:
                    q.put(sent)
                k += 1

        threads = [
            threading.Thread(target=guarded(commander), name="targets", daemon=True),
            threading.Thread(
                target=guarded(reader(devices.trackers)), name="trackers", daemon=True
            ),
            threading.Thread(
                target=guarded(reader(devices.magnetic)), name="magnetic", daemon=True
            ),
        ]
        for th in threads:
            th.start()
        next_wall_check = 0
        while True:
            now = self.clock.now_ns()
            if isinstance(self.clock, SteadyWallClock) and now >= next_wall_check:
                next_wall_check = now + WALL_CHECK_NS
                if step := self.clock.wall_step_s():
                    self._write(
                        writer,
                        (
                            now,
                            "WARNING",
                            f"the host's wall clock stepped by {step:+.3f} s; the session keeps "
                            "its time (pacing, duration, log_time) on the monotonic clock",
                        ),
                    )
            if end_ns is not None and now >= end_ns:
                stop.event.set()
            if stop.event.is_set() and q.empty():
                break
            try:
                item = q.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is not None:
                self._write(writer, _clip(item, end_ns))
            for ev in self._events(devices):
                self._write(writer, ev)
            writer.maybe_flush()
        for th in threads:
            th.join(timeout=2.0)
        while not q.empty():
            self._write(writer, _clip(q.get_nowait(), end_ns))
        if errors:
            raise errors[0]


def _read_windows(device: Any, windows: int) -> Any:
    """``device.read(windows=windows)`` of a source that takes it (:func:`_reads_windows`)."""
    return device.read(windows=windows)


def _reads_windows(device: Any) -> bool:
    """Whether a source's ``read`` takes ``windows`` (several windows in one pass)."""
    try:
        return "windows" in inspect.signature(device.read).parameters
    except (TypeError, ValueError):
        return False


def _clip(item: Any, end_ns: int | None) -> Any:
    """Drop samples at or after the session's end (a device's last block may overrun it)."""
    if end_ns is None or not hasattr(item, "log_time_ns"):
        return item
    truth = getattr(item, "truth", None)
    clipped_truth = _clip(truth, end_ns) if truth is not None else None
    keep = item.log_time_ns < end_ns
    if keep.all() and clipped_truth is truth:
        return item
    changes: dict[str, Any] = {
        f.name: getattr(item, f.name)[keep]
        for f in fields(item)
        if isinstance(getattr(item, f.name), np.ndarray)
        and getattr(item, f.name).shape[:1] == keep.shape
    }
    if truth is not None:
        changes["truth"] = clipped_truth
    return replace(item, **changes)
