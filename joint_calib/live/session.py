"""One estimate session: the joints' models, sources, publisher and logs wired together.

Order of the start, so that a bad start publishes nothing and leaves no log: options and output
paths, then every model (loaded and checked against its rig), then the devices and links
(unreachable rosbridge: one line), then the logs, then the loops start.
"""

from __future__ import annotations

import contextlib
import gc
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.errors import UserError
from joint_calib.signals import StopOnSignal, quick_thread_switching
from joint_calib.train.model_config import ModelConfig

from .loop import (
    JointLoop,
    LiveSession,
    SessionResult,
    collect_if_due,
    watchdog_time_s,
)
from .options import Options
from .plan import JointPlan, Plan, default_topic, parse_rosbridge

PUBLISH_DRAIN_SHARE = 0.25
"""Estimates are dropped while a ping waits longer than this share of the shortest watchdog time
(65 Hz: 38 ms) or the link's own ``max_round_trip_s``, whichever is shorter."""


def run_estimate(
    plan: Plan, opts: Options, *, stop: threading.Event | None = None
) -> dict[str, Any]:
    """Run one session; returns its summary. ``stop`` (optional) ends it from another thread."""
    # a waiting joint thread must get the interpreter soon after its reading arrives, even while
    # another thread computes (the default switch interval is 5 ms, the whole latency budget)
    stop = stop or threading.Event()
    with quick_thread_switching():
        session = Session(plan, opts)
        with contextlib.ExitStack() as stack:
            stack.enter_context(StopOnSignal(stop))
            # models, checks, devices, links, logs: fail here, publish nothing
            session.prepare(stack)
            result = session.run(stop)
        return session.summary(result)


def topic_for(kind: str, opts: Options, plan: Plan) -> str:
    """Where a model kind's estimates go: the command line's, the plan's, else the robot's."""
    for table in (opts.topics, plan.topics):
        if kind in table:
            return table[kind]
        if "*" in table:
            return table["*"]
    return default_topic(kind)


@dataclass
class _Joint:
    plan: JointPlan
    name: str
    estimator: Any
    kind: str
    notes: list[str]
    topic: str  # where its estimates go (when published)
    source: Any = None
    publisher: Any = None
    loop: JointLoop | None = None
    tracker_source: Any = None
    reference: Any = None  # TrackerReference when the joint has a calibration


def reading_check(rig: Any, config: ModelConfig | None = None) -> Any:
    """The causal fault check of a rig's readings, by the rules offline cleaning uses, and by
    what cleaning learned from the model's training data where its directory holds it (its
    steps and frozen runs; a sensor or axis dead there is missing here, as the model saw it)."""
    from joint_calib.calibrate.cleaning import SensorFigures
    from joint_calib.calibrate.readings import LiveReadingCheck
    from joint_calib.calibrate.settings import SensorFacts

    facts = SensorFacts.of_rig(rig)
    learned = config.dataset.sensor_figures if config is not None else None
    if learned:
        figures = SensorFigures.from_dict(learned)
        if figures.sensor_count == rig.magnetic.sensor_count:
            return LiveReadingCheck.from_figures(figures, facts=facts)
    return LiveReadingCheck(rig.magnetic.sensor_count, facts=facts)


def check_model_fits(config: ModelConfig, joint: JointPlan) -> list[str]:
    """Refuse a model trained for another rig (sensor count, ids, Euler convention): one line.

    The check is the one ``evaluate`` and ``predict`` make; what it only warns about (another
    joint's name or id, another magnet layout) comes back as notes."""
    from joint_calib.train.compat import check_compatible, rig_identity

    rig = joint.rig
    identity = rig_identity(rig.to_dict(), None, rig.joint.euler)
    where = joint.rig_path or "the default rig"
    return check_compatible(
        config,
        identity,
        rig.magnetic.sensor_count,
        where=f"{where} (with {joint.model_dir})",
        what="rig",
    )


class Session:
    """Built by :meth:`prepare` (inside the caller's exit stack, which undoes it in reverse),
    run by :meth:`run`, summed up by :meth:`summary`."""

    def __init__(self, plan: Plan, opts: Options):
        self.plan, self.opts = plan, opts
        self.joints: list[_Joint] = []
        self.loops: list[JointLoop] = []  # the joints' loops, in order (made last by prepare)
        self.recorder: Any = None
        self.display: Any = None
        self.viewer: Any = None
        self.publisher: Any = None
        self.shared: dict[tuple, Any] = {}
        self.start_ns = 0
        self.log_paths: dict[str, Path] = {}
        self.notes: list[str] = []
        self.publish_url: str | None = None

    # -- start
    def prepare(self, stack: contextlib.ExitStack) -> None:
        from joint_calib.train.streaming import JointEstimator

        from .record import SessionRecorder, check_log_paths

        opts = self.opts
        names = [j.rig.joint.name for j in self.plan.joints]
        if opts.out is not None:
            self.log_paths = check_log_paths(opts.out, names, force=opts.force)
        for jp in self.plan.joints:
            if jp.watchdog_s is not None or self.plan.watchdog_s is not None:
                watchdog_time_s(jp.rig.magnetic.rate_hz, jp.watchdog_s or self.plan.watchdog_s)
            # weights that overflow when combined are caught per estimate ("fault"), not warned
            with np.errstate(over="ignore", invalid="ignore"):
                est = JointEstimator.load(jp.model_dir, threads=1)
            notes = [
                *check_model_frame(est.config, jp, opts.frame),
                *check_model_fits(est.config, jp),
            ]
            topic = topic_for(est.kind, opts, self.plan)
            joint = _Joint(jp, jp.rig.joint.name, est, est.kind, notes, topic)
            if jp.calibration is not None:
                from .reference import TrackerReference

                joint.reference = TrackerReference.from_file(jp.calibration)
            self.joints.append(joint)
            for n in notes:
                self.notes.append(f"{jp.rig.joint.name}: {n}")
        if opts.out is not None:
            self.recorder = SessionRecorder(self.log_paths, force=opts.force)
        # the interpreter's full collection scans every object alive: with torch and five LSTM
        # joints loaded (some 370,000 objects) one took 0.14-0.35 s here, every joint's estimates
        # waiting for it, whenever enough of a long session's objects have survived. Frozen now,
        # before any device is connected, the collections scan only what the session allocates
        # (undone when it ends)
        gc.collect()
        gc.freeze()
        stack.callback(gc.unfreeze)
        self._make_sources()
        self._make_publisher()
        # connect: subscriptions first (they may also carry the publisher's link), then sources
        for sub in self.shared.values():
            stack.enter_context(sub)
        for j in self.joints:
            j.source.connect()
            stack.callback(j.source.disconnect)
            if j.tracker_source is not None:
                j.tracker_source.connect()
                stack.callback(j.tracker_source.disconnect)
        if self.publisher is not None:
            self.publisher.connect()
            stack.callback(self.publisher.disconnect)
            done: set[str] = set()
            for j in self.joints:
                j.publisher.advertise(done)
        self.start_ns = time.time_ns()
        if self.recorder is not None:
            self._open_logs()
            self.recorder.start()
            stack.callback(self._close_logs)
        if opts.viewer is not None:
            from joint_calib.viz.live_view import LiveViewer

            self.viewer = LiveViewer(
                [(j.name, j.plan.rig) for j in self.joints],
                mode=opts.viewer,
                host=opts.host,
                grpc_port=opts.grpc_port,
                web_port=opts.web_port,
            )
            stack.callback(self.viewer.close)
        self._make_loops()

    def _tee(self, j: _Joint) -> Any:
        rec = self.recorder.tee(j.name) if self.recorder is not None else None

        def tee(item: Any) -> None:
            if rec is not None:
                rec(item)
            if self.viewer is not None:
                self.viewer.add(j.name, item)
            if j.reference is not None:
                j.reference.add(item)

        return tee

    def _make_sources(self) -> None:
        from .sources import DeviceReadings, SimReadings, magnetic_source

        for i, j in enumerate(self.joints):
            rig = j.plan.rig
            tee = self._tee(j)
            if rig.magnetic.source == "sim":
                with_trackers = self.opts.trackers is not False and rig.trackers.source == "sim"
                j.source = SimReadings(
                    rig, self.opts.seed + i, tee, with_trackers=with_trackers,
                    alone=len(self.joints) == 1,
                )  # fmt: skip
            else:
                j.source = DeviceReadings(magnetic_source(rig, self.shared, j.plan.rig_path), tee)
                if self.opts.trackers and rig.trackers.source == "openvr":
                    from .sources import TrackerPump

                    j.tracker_source = TrackerPump(rig, tee, j.plan.rig_path)
                elif self.opts.trackers and rig.trackers.source != "openvr":
                    raise UserError(
                        f"--trackers: {rig.joint.name}'s rig reads trackers from "
                        f"{rig.trackers.source!r}; a live session reads OpenVR trackers"
                    )

    def _publish_target(self) -> tuple[str, int, int] | None:
        """(host, port, ros_version) to publish to, or None."""
        if not self.opts.publish:
            return None
        from joint_calib.collect.backends.configs import device_configs
        from joint_calib.collect.backends.configuration_rosbridge import RosbridgeConfig

        rigs = [device_configs(j.plan.rig, source=j.plan.rig_path) for j in self.joints]
        links = [c for d in rigs for c in (d.magnetic, d.robot) if isinstance(c, RosbridgeConfig)]
        text = self.opts.rosbridge or self.plan.rosbridge
        if text is not None:
            host, port = parse_rosbridge(text)
            return host, port, links[0].ros_version if links else 1
        if links:
            return links[0].host, links[0].port, links[0].ros_version
        return None

    def _make_publisher(self) -> None:
        from .publish import EstimatePublisher

        target = self._publish_target()
        if target is None:
            if self.opts.publish:
                self.notes.append(
                    "estimates are not published: no rosbridge in the rigs; pass --rosbridge "
                    "HOST:PORT to publish (or --no-publish to say so)"
                )
            return
        from joint_calib.collect.backends.configuration_rosbridge import RosbridgeConfig

        from .rosbridge import JointStatePublisher
        from .sources import live_clock

        host, port, version = target
        # a link that has not answered for a share of the shortest watchdog time is stalled for
        # estimates: what would be sent into it could arrive too late to be used
        bound = min(self._watchdog_s(j) for j in self.joints) * PUBLISH_DRAIN_SHARE
        shared = next((s for (h, p, _), s in self.shared.items() if (h, p) == (host, port)), None)
        if shared is not None:
            self.publisher = JointStatePublisher(
                shared.cfg, live_clock(), link=shared.link, ros_version=version, drain_bound_s=bound
            )
        else:
            # validated as a rig's table is (the same defaults, a bad version one error)
            cfg = RosbridgeConfig.model_validate(
                {"host": host, "port": port, "ros_version": version}
            )
            self.publisher = JointStatePublisher(cfg, live_clock(), drain_bound_s=bound)
        self.publish_url = self.publisher.url
        for j in self.joints:
            rig = j.plan.rig
            j.publisher = EstimatePublisher(
                self.publisher,
                topic=j.topic,
                joint=j.name,
                joint_id=rig.joint.id,
                names=list(rig.robot.joint_names),
                sensor_ids=list(rig.magnetic.sensor_ids),
                kind=j.kind,
            )

    def _open_logs(self) -> None:
        for j in self.joints:
            src = j.source
            world = getattr(src, "world", None)
            self.recorder.open(
                j.name,
                j.plan.rig,
                rig_path=j.plan.rig_path,
                devices={
                    "magnetic": src.describe(),
                    "trackers": {
                        "read": bool(getattr(src, "sim", None) and src.sim.with_trackers)
                        or j.tracker_source is not None
                    },
                    "robot": {"backend": "not commanded"},
                },
                estimate=self._estimate_metadata(j),
                sim_truth=world.sim_truth_metadata() if world is not None else None,
                start_ns=self.start_ns,
                seed=self.opts.seed + self.joints.index(j) if world is not None else None,
            )

    def _estimate_metadata(self, j: _Joint) -> dict[str, Any]:
        cfg = j.estimator.config
        return {
            "model": j.kind,
            "model_dir": str(j.plan.model_dir),
            "model_dataset_fingerprint": cfg.dataset_fingerprint,
            "frame": getattr(cfg.dataset, "ground_truth_frame", None) or "joint",
            "topic": j.topic,
            "published_to": self.publish_url,
            "watchdog_s": self._watchdog_s(j),
            "notes": j.notes,
        }

    def _watchdog_s(self, j: Any) -> float:
        return watchdog_time_s(
            j.plan.rig.magnetic.rate_hz,
            j.plan.watchdog_s or self.plan.watchdog_s or self.opts.watchdog_s,
        )

    def _close_logs(self) -> None:
        self.recorder.close(time.time_ns(), self._stopped_by)

    _stopped_by = "error"

    def _event(self, joint: str | None) -> Any:
        def on_event(t_ns: int, level: str, text: str) -> None:
            if self.recorder is not None:
                self.recorder.event(joint, t_ns, level, text)
            if self.display is not None:
                self.display.note(f"{level}: {text}")

        return on_event

    def _make_loops(self) -> None:
        for j in self.joints:
            rig = j.plan.rig
            observers = [j.publisher.status] if j.publisher is not None else []
            if self.recorder is not None:
                observers.append(self.recorder.observer(j.name))
            if self.viewer is not None:
                observers.append(self.viewer.add_estimate)
            if j.reference is not None:
                observers.append(j.reference.add_estimate)
            j.loop = JointLoop(
                j.name,
                j.estimator,
                reading_check(rig, j.estimator.config),
                rate_hz=rig.magnetic.rate_hz,
                watchdog_s=j.plan.watchdog_s or self.plan.watchdog_s or self.opts.watchdog_s,
                publisher=j.publisher,
                observers=observers,
                events=self._event(j.name),
                link_delay_ns=self._link_delay_ns() if j.publisher is not None else None,
            )
            self.loops.append(j.loop)

    def _link_delay_ns(self) -> Any:
        return self.publisher.round_trip_ns

    # -- run
    def run(self, stop: threading.Event) -> SessionResult:
        from .display import StatusDisplay

        self.display = StatusDisplay(
            self.loops,
            [j.kind for j in self.joints],
            [j.plan.rig.magnetic.sensor_ids for j in self.joints],
            references=[j.reference for j in self.joints],
            quiet=self.opts.quiet,
        )
        for note in self.notes:
            self.display.note(f"note: {note}")
        self.display.note(self._start_line())
        for url in self.viewer.urls if self.viewer is not None else ():
            self.display.note(url, always=True)
        session = LiveSession(
            self.loops,
            [j.source for j in self.joints],
            together=self.opts.together,
            outbox=self.publisher,
            between_readings=self._between_readings,
        )
        with self.display:
            try:
                result = session.run(stop, duration_s=self.opts.duration_s, on_tick=self._tick)
            except BaseException:
                self._stopped_by = "error"
                raise
        self._stopped_by = result.stopped_by
        return result

    def _between_readings(self) -> None:
        """An estimating thread is idle: the interpreter's collection, then the log's writes."""
        collect_if_due()
        if self.recorder is not None:
            self.recorder.write_now()

    def _start_line(self) -> str:
        where = f"publishing to {self.publish_url}" if self.publish_url else "not publishing"
        logs = (
            f"; recording {', '.join(map(str, self.log_paths.values()))}" if self.log_paths else ""
        )
        joints = ", ".join(f"{j.name} ({j.kind}, {_frame_of(j)})" for j in self.joints)
        return f"estimating {joints}; {where}{logs}; Ctrl-C stops"

    def _tick(self) -> None:
        if self.publisher is not None:
            for ev in self.publisher.drain_events():
                self._event(None)(*ev)
        for sub in self.shared.values():
            for ev in sub.link.drain():
                self._event(None)(*ev)
        if self.recorder is not None and self.recorder.error is not None:
            raise self.recorder.error
        for j in self.joints:
            if j.reference is not None:
                j.reference.update()
            err = getattr(j.tracker_source, "error", None)
            if err is not None:
                raise err
        self.display.tick()
        if self.viewer is not None:
            self.viewer.flush()

    # -- the end
    def summary(self, result: SessionResult) -> dict[str, Any]:
        from .report import session_summary

        return session_summary(self, result)


def _frame_of(j: Any) -> str:
    """What the joint's published positions are: joint angles, or a tracker's orientation."""
    trained = getattr(j.estimator.config.dataset, "ground_truth_frame", None) or "joint"
    return "joint angles" if trained == "joint" else f"{trained} orientation"


def check_model_frame(config: Any, jp: Any, frame: str) -> list[str]:
    """The frame the model's positions are in, as a note; a model trained on ground truth left in
    a tracker's frame is refused unless ``frame == "tracker"`` (its output is not joint angles,
    and a controller closing its loop on them would drive the joint elsewhere)."""
    trained = getattr(config.dataset, "ground_truth_frame", None) or "joint"
    if trained == "joint":
        return []
    if frame != "tracker":
        raise UserError(
            f"{jp.model_dir}: the model was trained on ground truth in a tracker's frame "
            f"({trained}: the mounting rotations were not identified), so its output is not the "
            "joint's angles; align with targets or a rig with a nominal layout and retrain, or "
            "pass --frame tracker to publish the tracker's orientation anyway"
        )
    return [f"publishing a tracker's orientation ({trained}), not joint angles (--frame tracker)"]
