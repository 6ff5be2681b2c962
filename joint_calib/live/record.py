"""The session's logs: each joint's inputs as collect writes them, its estimates and its events.

One MCAP log per joint (a log describes one rig, so ``info``, ``calibrate``, ``align`` and ``viz``
read it as any collected log): ``-o LOG.mcap`` with one joint, ``LOG-<joint>.mcap`` beside it with
several. Writing happens on one writer thread fed by a queue, never on a joint's thread; the
writer closes and syncs a chunk every second, so a crash loses at most about that much.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from joint_calib import __version__, provenance
from joint_calib.collect.log_format import (
    EstimateBatch,
    LogWriter,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
)
from joint_calib.errors import LogError
from joint_calib.files import output_path
from joint_calib.rig import Rig, load_rig, rig_text

from .loop import LiveEstimate

FLUSH_ESTIMATES_S = 0.2
WRITE_EVERY_S = 0.02
"""The writer thread takes what the joints queued at least this often, and whenever an estimating
thread is idle (:meth:`SessionRecorder.write_now`): its writes then fall in the pause before
the joints' next readings, not across them, where each would take the interpreter from the
estimating thread (of one simulated joint's slowest 2 % of readings, 74 % overlapped a write
when the writer kept its own 20 ms beat, against 4 % of the rest)."""
WRITE_GAP_S = 0.01
"""... but not more often than this: a wake-up of the writer per joint and reading would take
the interpreter from the other joints' threads hundreds of times a second."""


def log_paths(out: Path, joints: list[str]) -> dict[str, Path]:
    """``out`` for one joint; ``<stem>-<joint><suffix>`` beside it for several."""
    if len(joints) == 1:
        return {joints[0]: out}
    return {j: out.with_name(f"{out.stem}-{j}{out.suffix or '.mcap'}") for j in joints}


def check_log_paths(out: Path, joints: list[str], *, force: bool) -> dict[str, Path]:
    """Every log path checked before any device connects (exists without --force, bad folder)."""
    if out.suffix != ".mcap":
        raise LogError("-o: the session log must end in .mcap", path=out)
    paths = log_paths(out, joints)
    for p in paths.values():
        if p.is_dir():
            raise LogError("-o: is a folder; give the log's file name, e.g. live.mcap", path=p)
        output_path(p, force=force, option="-o")
    return paths


class SessionRecorder:
    """Logs of every joint, written by one thread."""

    def __init__(self, paths: dict[str, Path], *, force: bool):
        self.paths = paths
        self.force = force
        self.writers: dict[str, LogWriter] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._estimates: dict[str, list[LiveEstimate]] = {j: [] for j in paths}
        self._stop = threading.Event()
        self._ready = threading.Event()  # an estimating thread is idle: a moment to write
        self._wrote_at = 0.0  # (monotonic) the writer's last pass over the queue
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.written = {j: 0 for j in paths}

    # -- set-up (main thread, before the session starts)
    def open(
        self,
        joint: str,
        rig: Rig,
        *,
        rig_path: Path | None,
        devices: dict[str, Any],
        estimate: dict[str, Any],
        sim_truth: dict[str, Any] | None,
        start_ns: int,
        seed: int | None,
    ) -> None:
        w = LogWriter(
            self.paths[joint],
            joint_name=rig.joint.name,
            joint_id=rig.joint.id,
            sensor_ids=rig.magnetic.sensor_ids,
            joint_names=rig.robot.joint_names,
            tracker_serials=(rig.trackers.base_serial, rig.trackers.moving_serial),
            overwrite=self.force,
        )
        self.writers[joint] = w
        rig_dict = rig.to_dict()
        w.add_metadata(
            "rig", {"json": json.dumps(rig_dict), "joint": rig.joint.name, "euler": rig.joint.euler}
        )
        w.add_metadata(
            "session",
            {
                "software_version": __version__,
                "start_time_utc": datetime.fromtimestamp(start_ns / 1e9, UTC).isoformat(),
                "start_time_ns": str(start_ns),
                "command_line": provenance.command_line(),
                "seed": str(seed if seed is not None else ""),
                "speed": "realtime",
                "host": provenance.host(),
                "user": provenance.user(),
                "python": provenance.software()["python"],
                "joint": rig.joint.name,
                "kind": "estimate",
            },
        )
        w.add_metadata(
            "devices",
            {k: v if isinstance(v, str) else json.dumps(v) for k, v in devices.items()}
            | {
                "sensor_ids": json.dumps(rig.magnetic.sensor_ids),
                "base_tracker_serial": rig.trackers.base_serial,
                "moving_tracker_serial": rig.trackers.moving_serial,
            },
        )
        w.add_metadata("estimate", {"json": json.dumps(estimate)})
        if sim_truth is not None:
            w.add_metadata("sim_truth", {"json": json.dumps(sim_truth)})
        if rig_path is not None:
            text = rig_text(rig_path)
        elif rig == load_rig():
            text = rig_text(None)
        else:
            text = tomli_w.dumps(rig_dict)
        w.add_attachment("rig.toml", text.encode("utf-8"))
        w.write_event(start_ns, f"estimate session started: {rig.joint.name}")
        w.flush()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="estimate-log", daemon=True)
        self._thread.start()

    # -- from any thread
    def tee(self, joint: str) -> Any:
        """A callable taking the joint's device batches and events."""
        put = self._queue.put
        return lambda item: put((joint, item))

    def observer(self, joint: str) -> Any:
        put = self._queue.put
        return lambda est: put((joint, est))

    def write_now(self) -> None:
        """Have the writer write what is queued now (an estimating thread is idle: the writes
        then take the interpreter from no reading's estimate), unless it wrote less than
        :data:`WRITE_GAP_S` ago (several joints' threads, each idle after its own reading)."""
        if not self._ready.is_set() and time.monotonic() - self._wrote_at >= WRITE_GAP_S:
            self._ready.set()

    def event(self, joint: str | None, t_ns: int, level: str, text: str) -> None:
        for j in [joint] if joint is not None else list(self.paths):
            self._queue.put((j, (t_ns, level, text)))

    # -- the writer thread
    def _run(self) -> None:
        last_flush = time.monotonic()
        try:
            while True:
                # woken by an idle estimating thread, not by every batch a joint queues
                # (hundreds a second, each wake-up a switch of the interpreter away from the
                # estimating thread, the reading's estimate still to come)
                self._ready.wait(WRITE_EVERY_S)
                stopping = self._stop.is_set()
                while True:
                    try:
                        joint, item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    self._write(joint, item)
                self._ready.clear()  # (what came during the writes waits for the next wake)
                self._wrote_at = time.monotonic()
                if stopping:
                    break
                if time.monotonic() - last_flush >= FLUSH_ESTIMATES_S:
                    self._flush_estimates()
                    last_flush = time.monotonic()
        except BaseException as exc:  # noqa: BLE001 - reported by close()
            self.error = exc
        finally:
            self._drain()

    def _drain(self) -> None:
        while True:
            try:
                joint, item = self._queue.get_nowait()
            except queue.Empty:
                break
            self._write(joint, item)
        self._flush_estimates()

    def _write(self, joint: str, item: Any) -> None:
        w = self.writers[joint]
        if isinstance(item, LiveEstimate):
            self._estimates[joint].append(item)
        elif isinstance(item, MagneticBatch):
            w.write_magnetic(item)
            if item.truth is not None:
                w.write_sim_truth(item.truth)
        elif isinstance(item, TrackerBatch):
            w.write_trackers(item)
            if item.truth is not None:
                w.write_sim_tracker_truth(item.truth)
        elif isinstance(item, TargetBatch):
            w.write_targets(item)
        elif isinstance(item, tuple):
            t_ns, level, text = item
            w.write_event(int(t_ns), text, level=level)

    def _flush_estimates(self) -> None:
        for joint, ests in self._estimates.items():
            if not ests:
                continue
            self._estimates[joint] = []
            self.writers[joint].write_estimates(joint, estimate_batch(ests))
            self.written[joint] += len(ests)

    def close(self, t_ns: int, reason: str) -> None:
        self._stop.set()
        self._ready.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        else:
            self._drain()
        for w in self.writers.values():
            w.write_event(t_ns, f"session stopped ({reason})")
            w.close()
        if self.error is not None:
            raise self.error


def estimate_batch(ests: list[LiveEstimate]) -> EstimateBatch:
    """Estimates as the log's columns (NaN angles where invalid)."""
    n = len(ests)
    s = len(ests[0].sensor_flags)
    nan3, nan4 = np.full(3, math.nan), np.full(4, math.nan)
    return EstimateBatch(
        log_time_ns=np.array([e.sent_ns for e in ests], np.int64),
        publish_time_ns=np.array([e.sample_ns for e in ests], np.int64),
        status=np.array([e.status for e in ests], dtype=object),
        q=np.array([e.q if e.q is not None else nan3 for e in ests], float).reshape(n, 3),
        quat=np.array([e.quat if e.quat is not None else nan4 for e in ests], float).reshape(n, 4),
        std_rad=np.array([e.std_rad for e in ests], float),
        sensors_used=np.array([e.sensors_used for e in ests], np.uint32),
        sensor_flags=np.array([e.sensor_flags for e in ests], np.uint32).reshape(n, s),
        reading_time_ns=np.array([e.receive_ns if e.has_reading else 0 for e in ests], np.int64),
        error_deg=np.array([e.error_deg for e in ests], float),
        seq=np.array([e.seq for e in ests], np.uint32),
    )
