"""The robot over ROS through a rosbridge websocket (``roslibpy``; ROS 1 and ROS 2 alike).

``magnetic.source = "rosbridge"``: the robot's FPGA reads the joint's TLE493D sensors and
publishes ``roboy_middleware_msgs/MagneticSensor`` (``Header header; uint8 id; uint8[] sensor_id;
float32[] x, y, z`` in mT, z already negated). :class:`RosbridgeMagneticSource` keeps the messages
whose ``id`` is the rig's joint, stamps each reading ``publish_time`` = header stamp (the robot's
clock) and ``log_time`` = receive time (host clock), and flags what the firmware cannot: a
sensor absent from a message (missing), the -2048 LSB error value, saturation, and long runs of
bit-identical readings (frozen). An optional ``std_msgs/Bool`` tracking-loss topic becomes events.

``robot.sink = "rosbridge"``: :class:`RosbridgeRobotSink` publishes each target as
``sensor_msgs/JointState`` with the rig's joint names, after :class:`~.safety.TargetGuard` has
clamped it to the limits and the speed bound.

Connection loss never blocks the recorder: the websocket lives on roslibpy's own thread, the
source simply has nothing to return while the link is down, and roslibpy reconnects with an
exponential back-off capped at ``reconnect_max_delay_s``. The loss and the reconnection are
events on /events (so the gap is marked in the log), and while disconnected the sink publishes
nothing: the robot holds the last target it received. A rosbridge unreachable at start is a
:class:`DeviceError` (exit 2) before any log exists.
"""

from __future__ import annotations

import base64
import logging
import threading
from collections import deque
from typing import Any

import numpy as np

from joint_calib.errors import DeviceError
from joint_calib.rig import Rig, RosbridgeConfig

from ..devices import Clock, DeviceStatus, MagneticSource, RobotSink
from ..log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    MagneticBatch,
    TargetBatch,
)
from .safety import TargetGuard
from .tle493d import FROZEN_IDENTICAL_RUN

READ_WAIT_S = 0.05
"""How long :meth:`RosbridgeMagneticSource.read` waits for messages before returning none (the
recorder's reader thread then checks its stop flag)."""
INITIAL_RECONNECT_DELAY_S = 0.5


def _roslibpy() -> Any:
    try:
        import roslibpy
    except ImportError:
        raise DeviceError(
            "the rosbridge backends need roslibpy: pip install 'joint-calib[robot]'"
        ) from None
    return roslibpy


def stamp_to_ns(stamp: Any) -> int | None:
    """ROS 1 ``{secs, nsecs}`` or ROS 2 ``{sec, nanosec}`` → ns; ``None`` for
    a zero/absent stamp."""
    if not isinstance(stamp, dict):
        return None
    secs = stamp.get("secs", stamp.get("sec"))
    nsecs = stamp.get("nsecs", stamp.get("nanosec", 0))
    if secs is None:
        return None
    t = int(secs) * 1_000_000_000 + int(nsecs or 0)
    return t if t > 0 else None


def ns_to_stamp(t_ns: int, ros_version: int) -> dict[str, int]:
    secs, nsecs = divmod(int(t_ns), 1_000_000_000)
    return {"secs": secs, "nsecs": nsecs} if ros_version == 1 else {"sec": secs, "nanosec": nsecs}


def uint8_array(value: Any) -> list[int]:
    """A ``uint8[]`` field: rosbridge (ROS 1) sends base64 text, ROS 2 bridges send a list."""
    if isinstance(value, str):
        return list(base64.b64decode(value))
    return [int(v) for v in (value or [])]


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
        self.url = f"ws://{cfg.host}:{cfg.port}"
        self.events: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        self._lost_at: int | None = None
        self.losses = 0
        self._closing = False

    def connect(self) -> None:
        roslibpy = _roslibpy()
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
        try:
            if self.ros.is_connected:
                self.ros.close(timeout=2)
        except Exception:  # noqa: BLE001 - a link that is already gone closes as well as it can
            pass
        self._give_up()
        self.ros = None


class RosbridgeMagneticSource(MagneticSource):
    """``MagneticSensor`` messages of the rig's joint, as they arrive."""

    def __init__(self, rig: Rig, clock: Clock):
        super().__init__()
        if rig.magnetic.rosbridge is None:
            raise DeviceError(
                "magnetic.rosbridge: missing; "
                "the rosbridge source needs a [magnetic.rosbridge] table"
            )
        self.rig, self.clock = rig, clock
        self.cfg = rig.magnetic.rosbridge
        self.joint_id = self.cfg.joint_id if self.cfg.joint_id is not None else rig.joint.id
        self.rate_hz = rig.magnetic.rate_hz
        self.sensor_ids = list(rig.magnetic.sensor_ids)
        self._column = {sid: k for k, sid in enumerate(self.sensor_ids)}
        self.link = RosbridgeLink(self.cfg, clock, "magnetic")
        self._queue: deque[tuple[int, int, np.ndarray, np.ndarray, int]] = deque()
        self._cv = threading.Condition()
        self._topics: list[Any] = []
        self._events: list[tuple[int, str, str]] = []
        self._last_raw: np.ndarray | None = None
        self._identical = np.zeros(len(self.sensor_ids), int)
        self._tracking_lost: bool | None = None
        self.received = 0
        self.ignored = 0
        self._foreign_ids: set[int] = set()

    def connect(self) -> None:
        roslibpy = _roslibpy()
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
            {"received": self.received, "losses": self.link.losses},
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._cv:
            own, self._events = self._events, []
        return sorted(self.link.drain() + own)

    # -- callbacks (roslibpy's thread)
    def _on_message(self, msg: dict[str, Any]) -> None:
        t_recv = self.clock.now_ns()
        try:
            joint = int(msg.get("id", -1))
        except (TypeError, ValueError):
            joint = -1
        if joint != self.joint_id:
            self.ignored += 1
            if joint not in self._foreign_ids and len(self._foreign_ids) < 16:
                self._foreign_ids.add(joint)
            return
        ids = uint8_array(msg.get("sensor_id"))
        xs, ys, zs = msg.get("x") or [], msg.get("y") or [], msg.get("z") or []
        s = len(self.sensor_ids)
        field = np.full((s, 3), np.nan, np.float32)
        present = np.zeros(s, bool)
        for j, sid in enumerate(ids):
            k = self._column.get(sid)
            if k is None or j >= min(len(xs), len(ys), len(zs)):
                continue
            field[k] = (xs[j], ys[j], zs[j])
            present[k] = True
        header = msg.get("header") or {}
        t_pub = stamp_to_ns(header.get("stamp")) or t_recv
        seq = int(header.get("seq", self.received)) & 0xFFFFFFFF
        status = self._flag(field, present)
        with self._cv:
            self.received += 1
            self._queue.append((t_recv, t_pub, field, status, seq))
            self._cv.notify_all()

    def _flag(self, field: np.ndarray, present: np.ndarray) -> np.ndarray:
        m = self.rig.magnetic
        status = np.where(present, 0, SENSOR_MISSING).astype(np.uint32)
        error = np.all(np.abs(field + 2048 * m.lsb_mT) <= 0.5 * m.lsb_mT, axis=1)
        status |= np.where(error, SENSOR_ERROR_VALUE, 0).astype(np.uint32)
        saturated = np.any(np.abs(field) >= m.range_mT, axis=1) & ~error
        status |= np.where(saturated, SENSOR_SATURATED, 0).astype(np.uint32)
        if self._last_raw is not None:
            same = present & np.all(field == self._last_raw, axis=1)
            self._identical = np.where(same, self._identical + 1, 0)
        self._last_raw = field.copy()
        status |= np.where(self._identical >= FROZEN_IDENTICAL_RUN, SENSOR_FROZEN, 0).astype(
            np.uint32
        )
        return status

    def _on_tracking_loss(self, msg: dict[str, Any]) -> None:
        lost = bool(msg.get("data"))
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
    """Joint targets out as ``sensor_msgs/JointState``, clamped by :class:`TargetGuard` first.

    ``dry_run``: connect (so a setup check covers the link) and run the guard (so clamping shows
    up as events), but never advertise or publish anything."""

    def __init__(self, rig: Rig, clock: Clock, *, dry_run: bool = False):
        super().__init__()
        if rig.robot.rosbridge is None:
            raise DeviceError(
                "robot.rosbridge: missing; the rosbridge sink needs a [robot.rosbridge] table"
            )
        self.rig, self.clock = rig, clock
        self.cfg = rig.robot.rosbridge
        self.guard = TargetGuard.for_rig(rig)
        self.link = RosbridgeLink(self.cfg, clock, "robot")
        self.topic: Any = None
        self._events: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        self._holding = False
        self.sent = 0
        self.held = 0
        self._seq = 0
        self.dry_run = dry_run

    def connect(self) -> None:
        roslibpy = _roslibpy()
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
            "joint_names": list(self.rig.robot.joint_names),
            "max_speed": self.guard.max_speed,
            "dry_run": self.dry_run,
        }

    def status(self) -> DeviceStatus:
        state = "ok" if self.link.is_connected else "lost"
        return DeviceStatus(
            self.name,
            state,
            "holding the last target" if self._holding else "",
            {"sent": self.sent, "clamped": self.guard.clamped},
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
            "name": list(self.rig.robot.joint_names),
            "position": [float(v) for v in q],
            "velocity": [],
            "effort": [],
        }

    def send(self, targets: TargetBatch) -> TargetBatch | None:
        """Publish ``targets`` after the guard; returns what was (or in a dry run would be)
        sent, ``None`` while disconnected (nothing sent, the robot holds its last target)."""
        if len(targets) == 0:
            return None
        roslibpy = _roslibpy()
        if not self.link.is_connected:
            # Hold: the robot keeps the last target it got. Nothing is queued for later (a burst
            # of stale targets after a reconnect would jerk the joint); the guard's clock moves on
            # so the first target after the gap is again bounded by the speed limit.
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
            if self.guard.last_q is not None:
                self.guard.last_t_ns = t
            return None
        safe, events = self.guard.apply(targets)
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
            self._events.extend(events)
        if self.dry_run:
            return safe
        for t, q in zip(safe.publish_time_ns.tolist(), safe.q, strict=True):
            self.topic.publish(roslibpy.Message(self.message(t, q)))
            self.sent += 1
        return safe


def check_rosbridge(cfg: RosbridgeConfig, clock: Clock, what: str) -> str:
    """Connect and disconnect (``joint-calib devices``): ``"reachable"`` or the one-line reason."""
    link = RosbridgeLink(cfg, clock, what)
    try:
        link.connect()
    except DeviceError as exc:
        return str(exc)
    finally:
        link.close()
    return "reachable"
