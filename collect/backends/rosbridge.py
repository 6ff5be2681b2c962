"""The robot over ROS through a rosbridge websocket (``roslibpy``; ROS 1 and ROS 2 alike).

``magnetic.source = "rosbridge"``: the robot's FPGA reads the joint's TLE493D sensors and
publishes ``roboy_middleware_msgs/MagneticSensor`` (``Header header; uint8 id; uint8[] sensor_id;
float32[] x, y, z`` in mT, z already negated). :class:`RosbridgeMagneticSource` keeps the messages
whose ``id`` is the rig's joint, stamps each reading ``publish_time`` = header stamp (the robot's
clock) and ``log_time`` = receive time (host clock), and flags what the firmware cannot: a
sensor absent from a message (missing), the TLE493D's error value
(:func:`joint_calib.sensors.error_value_mask`), saturation, and long runs of bit-identical
readings (frozen). A message that cannot be a reading (a stamp beyond the int64 nanoseconds of
the log, fields of the wrong type) is dropped and counted on /events; the recording goes on. An
optional ``std_msgs/Bool`` tracking-loss topic becomes events.

``robot.sink = "rosbridge"``: :class:`RosbridgeRobotSink` publishes each target as
``sensor_msgs/JointState`` with the rig's joint names, after :class:`~.safety.TargetGuard` has
dropped it if not finite, clamped it to the limits and bounded its speed on the send clock.

Connection loss never blocks the recorder: the websocket lives on roslibpy's own thread, the
source simply has nothing to return while the link is down, and roslibpy reconnects with an
exponential back-off capped at ``reconnect_max_delay_s``. The loss and the reconnection are
events on /events (so the gap is marked in the log), and while disconnected the sink publishes
nothing: the robot holds the last target it received. A rosbridge unreachable at start is a
:class:`DeviceError` (exit 2) before any log exists.
"""

from __future__ import annotations

import base64
import binascii
import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from joint_calib.errors import DeviceError, require_extra
from joint_calib.sensors import error_value_mask

from ..devices import Clock, DeviceStatus, MagneticSource, ProbeReport, RobotSink
from ..log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    MagneticBatch,
    TargetBatch,
)
from .configuration_rosbridge import MagneticRosbridgeConfig, RobotRosbridgeConfig, RosbridgeConfig
from .safety import TargetGuard
from .tle493d import FROZEN_IDENTICAL_RUN

READ_WAIT_S = 0.05
"""How long :meth:`RosbridgeMagneticSource.read` waits for messages before returning none (the
recorder's reader thread then checks its stop flag)."""
INITIAL_RECONNECT_DELAY_S = 0.5
INT64_MAX = 2**63 - 1


def roslibpy_module() -> Any:
    return require_extra("roslibpy", extra="robot", purpose="the rosbridge backends")


class BadMessage(ValueError):
    """A message that cannot be one of ours (dropped and counted, never raised to the recorder)."""


def stamp_to_ns(stamp: Any) -> int | None:
    """ROS 1 ``{secs, nsecs}`` or ROS 2 ``{sec, nanosec}`` → ns; ``None`` for
    a zero/absent stamp.

    Raises :class:`BadMessage` for a stamp that is no time: not integers, or beyond the int64
    nanoseconds a log holds (a ROS time is uint32 seconds, but a foreign bridge can send anything).
    """
    if not isinstance(stamp, dict):
        return None
    secs = stamp.get("secs", stamp.get("sec"))
    nsecs = stamp.get("nsecs", stamp.get("nanosec", 0))
    if secs is None:
        return None
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (secs, nsecs or 0)):
        raise BadMessage(f"header stamp {stamp!r} is not integer seconds and nanoseconds")
    t = secs * 1_000_000_000 + (nsecs or 0)
    if t > INT64_MAX:
        raise BadMessage(f"header stamp {secs} s is beyond the int64 nanoseconds of a log")
    return t if t > 0 else None


def ns_to_stamp(t_ns: int, ros_version: int) -> dict[str, int]:
    secs, nsecs = divmod(int(t_ns), 1_000_000_000)
    return {"secs": secs, "nsecs": nsecs} if ros_version == 1 else {"sec": secs, "nanosec": nsecs}


def uint8_array(value: Any) -> list[int]:
    """A ``uint8[]`` field: rosbridge (ROS 1) sends base64 text, ROS 2 bridges send a list."""
    if isinstance(value, str):
        try:
            return list(base64.b64decode(value, validate=True))
        except (binascii.Error, ValueError):
            raise BadMessage("sensor_id is not base64 uint8[]") from None
    if value is None:
        return []
    if not isinstance(value, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255 for v in value
    ):
        raise BadMessage("sensor_id is not a uint8[]")
    return list(value)


def _floats(msg: dict[str, Any], key: str) -> np.ndarray:
    value = msg.get(key)
    if value is None:
        return np.zeros(0)
    if not isinstance(value, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise BadMessage(f"{key} is not a float32[]")
    with np.errstate(over="ignore"):
        return np.asarray(value, float).astype(np.float32)


class _DropSendOnClosed(logging.Filter):
    """Twisted logs a traceback when roslibpy sends on a websocket that has just closed (an
    unsubscribe racing a server shutdown). The message is lost either way and the link's own
    events report the loss, so the traceback is noise on the user's terminal."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        return "Attempt to send on a closed protocol" not in text and "Disconnected" not in text


_FILTER = _DropSendOnClosed()


class RosbridgeLink:
    """One roslibpy connection: connect at start or fail in one line; then reconnect forever.

    Reports ``connected`` / ``lost`` transitions as events (``(t_ns, level, text)``)."""

    def __init__(self, cfg: RosbridgeConfig, clock: Clock, what: str):
        self.cfg, self.clock, self.what = cfg, clock, what
        self.ros: Any = None
        self.url = cfg.url
        self.events: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        self._lost_at: int | None = None
        self.losses = 0
        self._closing = False
        self._closed = threading.Event()

    def connect(self) -> None:
        roslibpy = roslibpy_module()
        from roslibpy.core import RosTimeoutError

        for name in ("twisted", "roslibpy"):
            logger = logging.getLogger(name)
            if _FILTER not in logger.filters:
                logger.addFilter(_FILTER)
        self.ros = roslibpy.Ros(host=self.cfg.host, port=self.cfg.port)
        f = self.ros.factory
        # Back-off: roslibpy's default (1 s growing to an hour) is far too slow for a session.
        f.initialDelay = INITIAL_RECONNECT_DELAY_S
        f.maxDelay = self.cfg.reconnect_max_delay_s
        if hasattr(f, "delay"):
            f.delay = INITIAL_RECONNECT_DELAY_S
        if hasattr(f, "_reconnect_delay"):
            f._reconnect_delay = INITIAL_RECONNECT_DELAY_S
        try:
            self.ros.run(timeout=self.cfg.connect_timeout_s)
        except RosTimeoutError:
            self._give_up()
            raise DeviceError(
                f"{self.what}: cannot reach rosbridge at {self.url} within "
                f"{self.cfg.connect_timeout_s:g} s; start it on the robot (ROS 1: roslaunch "
                "rosbridge_server rosbridge_websocket.launch, ROS 2: ros2 launch rosbridge_server "
                "rosbridge_websocket_launch.xml) or fix host/port in the rig"
            ) from None
        f.on("close", self._on_close)
        f.on("ready", self._on_ready)

    def _give_up(self) -> None:
        """Stop roslibpy's background reconnect attempts (both transports)."""
        f = self.ros.factory
        if hasattr(f, "stopTrying"):
            from twisted.internet import reactor

            reactor.callFromThread(f.stopTrying)
            if getattr(f, "connector", None) is not None:
                reactor.callFromThread(f.connector.disconnect)
        else:
            f._stop = True
            loop = f.manager.loop
            if loop is not None:
                loop.call_soon_threadsafe(setattr, f, "_stop", True)

    def _on_close(self, *_: Any) -> None:
        if self._closing:
            self._closed.set()
            return
        t = self.clock.now_ns()
        with self._lock:
            if self._lost_at is None:
                self._lost_at = t
                self.losses += 1
                self.events.append(
                    (
                        t,
                        "WARNING",
                        f"{self.what}: rosbridge connection to {self.url} lost; reconnecting "
                        f"(back-off up to {self.cfg.reconnect_max_delay_s:g} s)",
                    )
                )

    def _on_ready(self, *_: Any) -> None:
        t = self.clock.now_ns()
        with self._lock:
            if self._lost_at is not None:
                gap = (t - self._lost_at) / 1e9
                self.events.append(
                    (
                        t,
                        "INFO",
                        f"{self.what}: rosbridge reconnected to {self.url} after a {gap:.1f} s gap",
                    )
                )
                self._lost_at = None

    @property
    def is_connected(self) -> bool:
        return self.ros is not None and bool(self.ros.is_connected) and self._lost_at is None

    def drain(self) -> list[tuple[int, str, str]]:
        with self._lock:
            out, self.events = self.events, []
        return out

    def close(self) -> None:
        self._closing = True
        if self.ros is None:
            return
        if self.ros.is_connected:
            # The close frame goes out after every message published before it. Its wait is on
            # the wall clock: if this process was stopped meanwhile (SIGSTOP, a stalled machine),
            # the wait runs out before roslibpy's thread had a turn, so give it one more.
            for _ in range(2):
                try:
                    self.ros.close(timeout=2)
                    break
                except Exception:  # noqa: BLE001 - a link that is gone closes as well as it can
                    if not self.ros.is_connected:
                        break
            # close() returns once the close frame is queued; the messages before it are sent
            # when the server has answered it (a process that exits sooner loses them)
            self._closed.wait(2)
        self._give_up()
        self.ros = None


MAX_BAD_MESSAGE_EVENTS = 10
"""Dropped messages are reported one by one up to this many, then every 1000th."""


class RosbridgeMagneticSource(MagneticSource):
    """``MagneticSensor`` messages of the rig's joint, as they arrive."""

    def __init__(self, cfg: MagneticRosbridgeConfig, clock: Clock):
        super().__init__()
        self.cfg, self.clock = cfg, clock
        self.joint_id = cfg.keep_id
        self.rate_hz = cfg.rate_hz
        self.sensor_ids = list(cfg.sensor_ids)
        self._column = {sid: k for k, sid in enumerate(self.sensor_ids)}
        self.link = RosbridgeLink(cfg, clock, "magnetic")
        self._queue: deque[tuple[int, int, np.ndarray, np.ndarray, int]] = deque()
        self._cv = threading.Condition()
        self._topics: list[Any] = []
        self._events: list[tuple[int, str, str]] = []
        self._last_raw: np.ndarray | None = None
        self._identical = np.zeros(len(self.sensor_ids), int)
        self._tracking_lost: bool | None = None
        self.received = 0
        self.ignored = 0
        self.dropped = 0
        self._foreign_ids: set[int] = set()

    @classmethod
    def probe(cls, config: MagneticRosbridgeConfig | None) -> ProbeReport:
        """Try the link: ``reachable`` or the one-line reason."""
        return _probe_link(config, "magnetic")

    def connect(self) -> None:
        roslibpy = roslibpy_module()
        self.link.connect()
        topic = roslibpy.Topic(self.link.ros, self.cfg.topic, self.cfg.message_type, queue_length=0)
        topic.subscribe(self._on_message)
        self._topics.append(topic)
        if self.cfg.tracking_loss_topic:
            loss = roslibpy.Topic(
                self.link.ros, self.cfg.tracking_loss_topic, self.cfg.tracking_loss_type
            )
            loss.subscribe(self._on_tracking_loss)
            self._topics.append(loss)
        self._connected = True

    def disconnect(self) -> None:
        for topic in self._topics:
            try:
                topic.unsubscribe()
            except Exception:  # noqa: BLE001
                pass
        self._topics.clear()
        self.link.close()
        self._connected = False

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "rosbridge",
            "url": self.link.url,
            "topic": self.cfg.topic,
            "type": self.cfg.message_type,
            "joint_id": self.joint_id,
            "tracking_loss_topic": self.cfg.tracking_loss_topic,
        }

    def status(self) -> DeviceStatus:
        state = "ok" if self.link.is_connected else "lost"
        return DeviceStatus(
            self.name,
            state,
            "" if state == "ok" else f"reconnecting to {self.link.url}",
            {"received": self.received, "losses": self.link.losses, "dropped": self.dropped},
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._cv:
            own, self._events = self._events, []
        return sorted(self.link.drain() + own)

    # -- callbacks (roslibpy's thread)
    def _on_message(self, msg: Any) -> None:
        t_recv = self.clock.now_ns()
        try:
            joint = msg.get("id", -1) if isinstance(msg, dict) else -1
            joint = joint if isinstance(joint, int) and not isinstance(joint, bool) else -1
            if joint != self.joint_id:
                self.ignored += 1
                if joint not in self._foreign_ids and len(self._foreign_ids) < 16:
                    self._foreign_ids.add(joint)
                return
            item = self._parse(msg, t_recv)
        except BadMessage as exc:
            self._drop(t_recv, str(exc))
            return
        with self._cv:
            self.received += 1
            self._queue.append(item)
            self._cv.notify_all()

    def _parse(
        self, msg: dict[str, Any], t_recv: int
    ) -> tuple[int, int, np.ndarray, np.ndarray, int]:
        ids = uint8_array(msg.get("sensor_id"))
        xs, ys, zs = _floats(msg, "x"), _floats(msg, "y"), _floats(msg, "z")
        s = len(self.sensor_ids)
        field = np.full((s, 3), np.nan, np.float32)
        present = np.zeros(s, bool)
        n = min(len(ids), len(xs), len(ys), len(zs))
        for j, sid in enumerate(ids[:n]):
            k = self._column.get(sid)
            if k is not None:
                field[k] = (xs[j], ys[j], zs[j])
                present[k] = True
        header = msg.get("header") or {}
        if not isinstance(header, dict):
            raise BadMessage("header is not a std_msgs/Header")
        t_pub = stamp_to_ns(header.get("stamp")) or t_recv
        seq = header.get("seq", self.received)
        seq = seq & 0xFFFFFFFF if isinstance(seq, int) else self.received & 0xFFFFFFFF
        # non-finite values (a float32 overflow) are no measurement
        present &= np.isfinite(field).all(axis=1)
        field[~present] = np.nan
        return t_recv, t_pub, field, self._flag(field, present), seq

    def _drop(self, t_ns: int, why: str) -> None:
        with self._cv:
            self.dropped += 1
            n = self.dropped
            if n <= MAX_BAD_MESSAGE_EVENTS or n % 1000 == 0:
                self._events.append(
                    (
                        t_ns,
                        "WARNING",
                        f"magnetic: {self.cfg.topic}: message dropped ({why}); {n} dropped so far",
                    )
                )

    def _flag(self, field: np.ndarray, present: np.ndarray) -> np.ndarray:
        status = np.where(present, 0, SENSOR_MISSING).astype(np.uint32)
        error = present & error_value_mask(field, self.cfg.lsb_mT)
        status |= np.where(error, SENSOR_ERROR_VALUE, 0).astype(np.uint32)
        saturated = present & np.any(np.abs(field) >= self.cfg.range_mT, axis=1) & ~error
        status |= np.where(saturated, SENSOR_SATURATED, 0).astype(np.uint32)
        if self._last_raw is not None:
            same = present & np.all(field == self._last_raw, axis=1)
            self._identical = np.where(same, self._identical + 1, 0)
        self._last_raw = field.copy()
        status |= np.where(self._identical >= FROZEN_IDENTICAL_RUN, SENSOR_FROZEN, 0).astype(
            np.uint32
        )
        return status

    def _on_tracking_loss(self, msg: Any) -> None:
        lost = bool(msg.get("data")) if isinstance(msg, dict) else False
        t = self.clock.now_ns()
        with self._cv:
            if lost != self._tracking_lost:
                if lost or self._tracking_lost is not None:
                    text = (
                        "robot reports tracking lost" if lost else "robot reports tracking regained"
                    )
                    self._events.append(
                        (
                            t,
                            "WARNING" if lost else "INFO",
                            f"{self.cfg.tracking_loss_topic}: {text}",
                        )
                    )
                self._tracking_lost = lost

    # -- reading
    def read(self) -> MagneticBatch:
        with self._cv:
            if not self._queue:
                self._cv.wait(READ_WAIT_S)
            items = list(self._queue)
            self._queue.clear()
        s = len(self.sensor_ids)
        if not items:
            return MagneticBatch(
                np.zeros(0, np.int64),
                np.zeros(0, np.int64),
                np.zeros((0, s, 3), np.float32),
                np.zeros((0, s), np.uint32),
                np.zeros((0, s), np.float32),
                np.zeros((0, s), np.uint32),
            )
        log_t = np.array([i[0] for i in items], np.int64)
        pub_t = np.array([i[1] for i in items], np.int64)
        field = np.stack([i[2] for i in items]).astype(np.float32)
        status = np.stack([i[3] for i in items]).astype(np.uint32)
        seq = np.array([[i[4]] * s for i in items], np.uint32)
        temp = np.full((len(items), s), np.nan, np.float32)
        return MagneticBatch(log_t, pub_t, field, status, temp, seq)


class RosbridgeRobotSink(RobotSink):
    """Joint targets out as ``sensor_msgs/JointState``, through :class:`TargetGuard` first.

    ``dry_run``: connect (so a setup check covers the link) and run the guard (so clamping shows
    up as events), but never advertise or publish anything."""

    def __init__(self, cfg: RobotRosbridgeConfig, clock: Clock, *, dry_run: bool = False):
        super().__init__()
        self.cfg, self.clock = cfg, clock
        self.guard = TargetGuard.from_values(
            limits=cfg.limits,
            max_speed=cfg.max_speed,
            joint_names=cfg.joint_names,
            target_rate_hz=cfg.target_rate_hz,
        )
        self.link = RosbridgeLink(cfg, clock, "robot")
        self.topic: Any = None
        self._events: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        self._holding = False
        self.sent = 0
        self.held = 0
        self._seq = 0
        self.dry_run = dry_run

    @classmethod
    def probe(cls, config: RobotRosbridgeConfig | None) -> ProbeReport:
        """Try the link: ``reachable`` or the one-line reason."""
        return _probe_link(config, "robot")

    def connect(self) -> None:
        roslibpy = roslibpy_module()
        self.link.connect()
        if not self.dry_run:
            self.topic = roslibpy.Topic(
                self.link.ros, self.cfg.topic, self.cfg.message_type, queue_size=1
            )
            self.topic.advertise()
        self._connected = True

    def disconnect(self) -> None:
        if self.topic is not None:
            try:
                self.topic.unadvertise()
            except Exception:  # noqa: BLE001
                pass
            self.topic = None
        self.link.close()
        self._connected = False

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "rosbridge",
            "url": self.link.url,
            "topic": self.cfg.topic,
            "type": self.cfg.message_type,
            "joint_names": list(self.cfg.joint_names),
            "max_speed": self.guard.max_speed,
            "dry_run": self.dry_run,
        }

    def status(self) -> DeviceStatus:
        state = "ok" if self.link.is_connected else "lost"
        return DeviceStatus(
            self.name,
            state,
            "holding the last target" if self._holding else "",
            {"sent": self.sent, "clamped": self.guard.clamped, "dropped": self.guard.dropped},
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._lock:
            own, self._events = self._events, []
        return sorted(self.link.drain() + own)

    def message(self, t_ns: int, q: np.ndarray) -> dict[str, Any]:
        header: dict[str, Any] = {"stamp": ns_to_stamp(t_ns, self.cfg.ros_version), "frame_id": ""}
        if self.cfg.ros_version == 1:
            header["seq"] = self._seq
        self._seq += 1
        return {
            "header": header,
            "name": list(self.cfg.joint_names),
            "position": [float(v) for v in q],
            "velocity": [],
            "effort": [],
        }

    def send(self, targets: TargetBatch) -> TargetBatch | None:
        """Publish ``targets`` through the guard; returns what was (or in a dry run would be)
        sent, ``None`` while disconnected or when the guard dropped every target.

        Each target's step is bounded by the time since the previous send, so a batch of
        several targets moves the joint no further than its first would: send targets as they
        fall due."""
        if len(targets) == 0:
            return None
        roslibpy = roslibpy_module()
        if not self.link.is_connected:
            # Hold: the robot keeps the last target it got. Nothing is queued for later (a burst
            # of stale targets after a reconnect would jerk the joint); the guard bounds the
            # first step after the gap by one target period, so the joint ramps back.
            t = int(targets.publish_time_ns[-1])
            with self._lock:
                if not self._holding:
                    self._events.append(
                        (
                            t,
                            "WARNING",
                            "robot: rosbridge disconnected; not commanding, "
                            "the robot holds its last target",
                        )
                    )
                self._holding = True
                self.held += len(targets)
            return None
        with self._lock:
            if self._holding:
                self._events.append(
                    (
                        int(targets.publish_time_ns[0]),
                        "INFO",
                        "robot: rosbridge back; commanding again",
                    )
                )
                self._holding = False
        keep = np.zeros(len(targets), bool)
        out = np.zeros((len(targets), 3))
        for i, (t, q) in enumerate(zip(targets.publish_time_ns.tolist(), targets.q, strict=True)):
            wait = self.guard.pace_s(q)  # a few ms at most, after a late send
            if wait > 0:
                time.sleep(wait)
            safe, events = self.guard.step(int(t), q)  # now, on the monotonic send clock
            if events:
                with self._lock:
                    self._events.extend(events)
            if safe is None:
                continue
            keep[i], out[i] = True, safe
            if not self.dry_run:
                self.topic.publish(roslibpy.Message(self.message(int(t), safe)))
                self.sent += 1
        if not keep.any():
            return None
        return TargetBatch(targets.log_time_ns[keep], targets.publish_time_ns[keep], out[keep])


def check_rosbridge(cfg: RosbridgeConfig, clock: Clock, what: str) -> str:
    """Connect and disconnect: ``"reachable"`` or the one-line reason."""
    link = RosbridgeLink(cfg, clock, what)
    try:
        link.connect()
    except DeviceError as exc:
        return str(exc)
    finally:
        link.close()
    return "reachable"


def _probe_link(config: RosbridgeConfig | None, what: str) -> ProbeReport:
    if config is None:  # nothing to discover without a rig: a rosbridge has no announcement
        return ProbeReport()
    from ..devices import WallClock

    state = check_rosbridge(config, WallClock(), what)
    return ProbeReport(
        report={"rosbridge": {what: state}},
        lines=[f"rosbridge ({what}): {state}"],
        problems=[] if state == "reachable" else [state],
    )
