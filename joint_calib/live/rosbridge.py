"""Rosbridge for a live session: one shared MagneticSensor subscription, and the estimates out.

:class:`SharedMagneticSubscription` subscribes once to the robot's
``roboy_middleware_msgs/MagneticSensor`` topic and hands each message to the joint whose
``joint_id`` it carries (the robot publishes every body part on that one topic, told apart by
``id``: head 2, shoulder_left 0, shoulder_right 1, hand_left 4, hand_right 3). Each joint's
:class:`DemuxMagneticSource` parses, stamps and flags its messages exactly as collect's
:class:`~joint_calib.collect.backends.rosbridge.RosbridgeMagneticSource` does for
``joint-calib collect``.

:class:`JointStatePublisher` publishes ``sensor_msgs/JointState`` (and a
``diagnostic_msgs/DiagnosticArray`` beside it) without ever blocking its caller: messages go to
roslibpy's own network thread, and while the link is down they are dropped and counted, never
queued, so a reconnect never releases a burst of stale estimates; likewise while the link does not
drain (a websocket ping unanswered for longer than ``max_round_trip_s``: the robot's bridge is
stalled), so a bridge that wakes up does not receive a backlog of old estimates. roslibpy
reconnects on its own (back-off capped at ``reconnect_max_delay_s``); the loss and the return are
events.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from joint_calib.collect.backends.configuration_rosbridge import (
    MagneticRosbridgeConfig,
    RosbridgeConfig,
)
from joint_calib.collect.backends.rosbridge import (
    RosbridgeLink,
    RosbridgeMagneticSource,
    encode_message,
    ns_to_stamp,
    roslibpy_module,
)
from joint_calib.collect.devices import Clock, DeviceStatus
from joint_calib.errors import DeviceError


def _send_frames(held: list[tuple[Any, dict[str, Any]]]) -> None:
    """On the network thread: each held message encoded and written, in order. A connection
    that closed meanwhile takes nothing (the loss is the link's event; nothing is queued)."""
    for proto, payload in held:
        frame = encode_message(payload)
        send = getattr(proto, "sendMessage", None)  # autobahn's, on its own thread: at once
        try:
            if send is not None:
                send(frame, isBinary=False)
            else:  # pragma: no cover - the asyncio transport
                proto.send_message(frame)
        except Exception:  # noqa: BLE001 - a closing link sends nothing more
            return


ROUND_TRIP_PROBE_S = 0.1
"""While estimates are judged against the link's round trip, a ping goes out at least this often
of its own (:meth:`JointStatePublisher.round_trip_ns`)."""

DIAGNOSTIC_LEVELS = {"ok": 0, "degraded": 1, "flagged": 2, "fault": 2, "stale": 3}
"""``diagnostic_msgs/DiagnosticStatus`` levels: OK 0, WARN 1, ERROR 2, STALE 3."""


class SharedMagneticSubscription:
    """One link and one subscription to the MagneticSensor topic, for every joint at once."""

    def __init__(self, cfg: MagneticRosbridgeConfig, clock: Clock):
        self.cfg, self.clock = cfg, clock
        self.link = RosbridgeLink(cfg, clock, "magnetic")
        self._joints: dict[int, DemuxMagneticSource] = {}
        self._topic: Any = None
        self._loss: Any = None
        self._lock = threading.Lock()
        self.foreign = 0  # messages of ids no joint of this session has
        self.foreign_ids: set[int] = set()
        self.received = 0
        self._wakes: list[Callable[[], None]] = []
        self._wake_scheduled = False

    @property
    def url(self) -> str:
        return self.link.url

    def source(self, cfg: MagneticRosbridgeConfig, joint: str) -> DemuxMagneticSource:
        """The source of one joint: the messages whose ``id`` is ``cfg.keep_id``
        (``magnetic.rosbridge.joint_id``, else ``joint.id``)."""
        src = DemuxMagneticSource(cfg, self.clock, self, joint)
        with self._lock:
            if src.joint_id in self._joints:
                other = self._joints[src.joint_id].joint
                raise DeviceError(
                    f"joints {other!r} and {joint!r} both read MagneticSensor id "
                    f"{src.joint_id}; give each joint its own joint.id"
                )
            self._joints[src.joint_id] = src
        return src

    def connect(self) -> None:
        roslibpy = roslibpy_module()
        self.link.connect()
        self._topic = roslibpy.Topic(
            self.link.ros, self.cfg.topic, self.cfg.message_type, queue_length=0
        )
        self._topic.subscribe(self._on_message)
        if self.cfg.tracking_loss_topic:  # the robot's tracking-loss flag: an event of every joint
            self._loss = roslibpy.Topic(
                self.link.ros, self.cfg.tracking_loss_topic, self.cfg.tracking_loss_type
            )
            self._loss.subscribe(self._on_tracking_loss)

    def disconnect(self) -> None:
        for topic in (self._topic, self._loss):
            if topic is not None:
                try:
                    topic.unsubscribe()
                except Exception:  # noqa: BLE001 - a link that is gone unsubscribes as it can
                    pass
        self._topic = self._loss = None
        self.link.close()

    def __enter__(self) -> SharedMagneticSubscription:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def _on_tracking_loss(self, msg: Any) -> None:
        for src in list(self._joints.values()):
            src._on_tracking_loss(msg)

    def add_wake(self, wake: Callable[[], None]) -> None:
        """Call ``wake()`` when readings have arrived (see :meth:`wake_after_read`)."""
        if wake not in self._wakes:
            self._wakes.append(wake)

    def wake_after_read(self) -> None:
        """On the network thread, after a reading was queued: wake the estimating thread once
        every frame of this read has been handled, not at each one. The robot's joints arrive
        as a burst of frames; woken at the first, the estimating thread would contend for the
        interpreter with the parsing of the others and estimate the burst in several rounds
        (measured: p99 7.1 → 5.5 ms, five LSTM joints over rosbridge)."""
        if self._wake_scheduled:
            return
        self._wake_scheduled = True
        self.link.after_this_read(self._fire_wakes)

    def _fire_wakes(self) -> None:
        self._wake_scheduled = False
        for wake in self._wakes:
            wake()

    def _on_message(self, msg: dict[str, Any]) -> None:
        self.received += 1
        joint = msg.get("id", -1) if isinstance(msg, dict) else -1
        joint = joint if isinstance(joint, int) and not isinstance(joint, bool) else -1
        src = self._joints.get(joint)
        if src is None:
            self.foreign += 1
            if len(self.foreign_ids) < 16:
                self.foreign_ids.add(joint)
            return
        src._on_message(msg)


class DemuxMagneticSource(RosbridgeMagneticSource):
    """One joint's readings from a :class:`SharedMagneticSubscription` (no link of its own)."""

    def __init__(
        self,
        cfg: MagneticRosbridgeConfig,
        clock: Clock,
        shared: SharedMagneticSubscription,
        joint: str,
    ):
        super().__init__(cfg, clock)
        self.shared = shared
        self.joint = joint
        self.link = shared.link

    def connect(self) -> None:  # the shared subscription connects once for every joint
        self._connected = True

    # the subscription wakes the estimating thread once per read of the link, not per frame
    @property
    def on_pending(self) -> Callable[[], None] | None:
        return self.shared.wake_after_read if self.shared._wakes else None

    @on_pending.setter
    def on_pending(self, wake: Callable[[], None] | None) -> None:
        if wake is not None:
            self.shared.add_wake(wake)

    def disconnect(self) -> None:
        self._connected = False

    def describe(self) -> dict[str, Any]:
        return super().describe() | {"shared_subscription": True}

    def drain_events(self) -> list[tuple[int, str, str]]:
        # the link's own events (lost, reconnected) are the session's, not one joint's
        with self._cv:
            own, self._events = self._events, []
        return own


class JointStatePublisher:
    """Estimates out as ``sensor_msgs/JointState``, never blocking and never stale.

    ``link``: an existing :class:`~joint_calib.collect.backends.rosbridge.RosbridgeLink` to
    share (the magnetic source's, when both talk to the same rosbridge), else one of its own
    from ``cfg``.
    """

    def __init__(
        self,
        cfg: RosbridgeConfig,
        clock: Clock,
        *,
        link: RosbridgeLink | None = None,
        ros_version: int | None = None,
        drain_bound_s: float | None = None,
    ):
        self.cfg, self.clock = cfg, clock
        # an estimate is worth sending only if it can arrive within the watchdog time: the session
        # sets a bound tighter than the link's own, so fewer estimates go into a socket whose
        # robot has just frozen (they would arrive late, all at once, when it wakes)
        self.drain_bound_s = min(cfg.max_round_trip_s, drain_bound_s or cfg.max_round_trip_s)
        self._drain_bound_ns = int(round(self.drain_bound_s * 1e9))
        self.own_link = link is None
        self.link = link or RosbridgeLink(cfg, clock, "estimates")
        self.ros_version = int(ros_version or cfg.ros_version)
        self._topics: dict[str, str] = {}  # topic -> message type
        self._lock = threading.Lock()
        self._was_connected = True
        self._was_draining = True
        self._events: list[tuple[int, str, str]] = []
        self.sent = 0
        self.dropped = 0
        self.stalled = 0  # dropped while the link did not drain
        self._count = 0
        self._held: list[tuple[Any, dict[str, Any]]] | None = None
        self._holder = 0  # the thread whose batch is held
        self._ping_held = False
        self._probed_ns = 0

    @property
    def url(self) -> str:
        return self.link.url

    def round_trip_ns(self) -> int:
        """The link's usual round trip (an estimate older than the watchdog time on arrival is
        not sent), measured afresh: a ping goes out every :data:`ROUND_TRIP_PROBE_S` even when
        nothing is published. Pings follow what is published, so without its own a slow
        round trip (a robot's bridge slow to answer at the start) that made every estimate too
        old to send would never be measured again, and nothing would be published for good."""
        now = time.monotonic_ns()
        if now - self._probed_ns >= ROUND_TRIP_PROBE_S * 1e9:
            self._probed_ns = now
            self.link.ping()
        return self.link.typical_round_trip_ns()

    def connect(self) -> None:
        if self.own_link:
            self.link.connect()
        # after a reconnect the bridge has forgotten our topics: advertise them again at once
        self.link.ros.factory.on("ready", self._advertise_all)

    def advertise(self, topic: str, message_type: str) -> None:
        self._topics[topic] = message_type
        self._send({"op": "advertise", "topic": topic, "type": message_type, "queue_size": 1})

    def _advertise_all(self, proto: Any = None) -> None:
        for topic, message_type in self._topics.items():
            self._send(
                {"op": "advertise", "topic": topic, "type": message_type, "queue_size": 1}, proto
            )

    def _proto(self) -> Any:
        # roslibpy's protocol object of the live connection (None while it is down)
        return getattr(self.link.ros.factory, "_proto", None) if self.link.ros else None

    def _send(self, payload: dict[str, Any], proto: Any = None) -> bool:
        """Send now or not at all: roslibpy's own ``send_on_ready`` queues while the link is
        down and sends the backlog on reconnect, stale estimates included. While held
        (:meth:`hold`), the message waits for :meth:`flush`, which hands everything held to the
        network thread at once; there it is encoded (the JSON off the estimating thread)."""
        proto = proto or self._proto()
        if proto is None:
            return False
        with self._lock:
            self._count += 1
            payload["id"] = f"{payload['op']}:{payload['topic']}:{self._count}"
            if self._held is not None and self._holder == threading.get_ident():
                self._held.append((proto, payload))
                return True
        proto.send_message(encode_message(payload))  # to the network thread
        return True

    def hold(self) -> None:
        """Hold what this thread publishes from now until its :meth:`flush` (one thread's batch;
        another thread's messages go out as they come)."""
        with self._lock:
            if self._held is None:
                self._held = []
                self._holder = threading.get_ident()
                self._ping_held = False

    def flush(self) -> None:
        """Hand everything held to the network thread in one call, in order, and ping after it
        (the pong says the bridge has read all of it)."""
        with self._lock:
            if self._held is None or self._holder != threading.get_ident():
                return  # nothing held by this thread
            held, self._held = self._held, None
            ping = self._ping_held
        if held:
            self.link.call_on_network_thread(_send_frames, held)
        if ping:
            self.link.ping()

    def disconnect(self) -> None:
        for topic in list(self._topics):
            self._send({"op": "unadvertise", "topic": topic})
        self._topics.clear()
        if self.own_link:
            self.link.close()

    def __enter__(self) -> JointStatePublisher:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def status(self) -> DeviceStatus:
        ok = self.link.is_connected
        return DeviceStatus(
            "publisher",
            "ok" if ok else "lost",
            "" if ok else f"reconnecting to {self.url}; estimates dropped meanwhile",
            {"sent": self.sent, "dropped": self.dropped},
        )

    def drain_events(self) -> list[tuple[int, str, str]]:
        with self._lock:
            own, self._events = self._events, []
        return sorted((self.link.drain() if self.own_link else []) + own)

    # -- messages
    def header(self, stamp_ns: int, seq: int, frame_id: str = "") -> dict[str, Any]:
        header: dict[str, Any] = {"stamp": ns_to_stamp(stamp_ns, self.ros_version)}
        if self.ros_version == 1:
            header["seq"] = int(seq) & 0xFFFFFFFF
        header["frame_id"] = frame_id
        return header

    def joint_state(
        self, stamp_ns: int, seq: int, names: list[str], position: list[float] | None
    ) -> dict[str, Any]:
        """A JointState: ``position`` empty when the estimate is invalid (ROS: "empty when not
        available"), so a consumer cannot take a stale value for a current one."""
        return {
            "header": self.header(stamp_ns, seq),
            "name": list(names),
            "position": [float(v) for v in position] if position is not None else [],
            "velocity": [],
            "effort": [],
        }

    def diagnostic(
        self,
        stamp_ns: int,
        seq: int,
        *,
        joint: str,
        joint_id: int,
        status: str,
        message: str,
        values: dict[str, Any],
    ) -> dict[str, Any]:
        """A DiagnosticArray of one DiagnosticStatus: the estimate's status and uncertainty."""
        return {
            "header": self.header(stamp_ns, seq),
            "status": [
                {
                    "level": DIAGNOSTIC_LEVELS.get(status, 2),
                    "name": f"{joint} estimate",
                    "message": message,
                    "hardware_id": f"joint id {joint_id}",
                    "values": [{"key": k, "value": str(v)} for k, v in values.items()],
                }
            ],
        }

    def publish(self, topic: str, message: dict[str, Any]) -> bool:
        """Hand ``message`` to the network thread; ``False`` (dropped) while the link is down."""
        if topic not in self._topics:
            raise DeviceError(f"publisher: topic {topic} was not advertised")
        connected = self.link.is_connected and self._proto() is not None
        if connected != self._was_connected:
            self._note_link(connected)
        drains = self.link.drains(bound_ns=self._drain_bound_ns)
        if connected and drains != self._was_draining:
            self._note_drain(drains)
        if not (
            connected and drains and self._send({"op": "publish", "topic": topic, "msg": message})
        ):
            with self._lock:
                self.dropped += 1
                self.stalled += connected and not drains
            return False
        with self._lock:
            self.sent += 1
            held = self._held is not None and self._holder == threading.get_ident()
            if held:
                self._ping_held = True  # after the held messages, not before them
        if not held:
            self.link.ping()  # its pong says the bridge has read this message
        return True

    def _note_drain(self, drains: bool) -> None:
        t = self.clock.now_ns()
        with self._lock:
            if drains:
                self._events.append(
                    (t, "INFO", f"estimates: rosbridge {self.url} drains again; publishing")
                )
            else:
                self._events.append(
                    (
                        t,
                        "WARNING",
                        f"estimates: rosbridge {self.url} does not drain (a ping unanswered for "
                        f"{self.link.unanswered_s():.3f} s > {self.drain_bound_s:.3g} s); "
                        "estimates are dropped, not queued",
                    )
                )
        self._was_draining = drains

    def _note_link(self, connected: bool) -> None:
        t = self.clock.now_ns()
        with self._lock:
            if connected:
                self._events.append(
                    (t, "INFO", f"estimates: rosbridge {self.url} back; publishing again")
                )
            else:
                self._events.append(
                    (
                        t,
                        "WARNING",
                        f"estimates: rosbridge {self.url} lost; estimates are dropped, not "
                        "queued, until it is back",
                    )
                )
        self._was_connected = connected
