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
import json
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from joint_calib.errors import DeviceError, require_extra
from joint_calib.sensors import error_value_floor_mT, error_value_mask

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
PING_EVERY_NS = 10_000_000
"""A sender pings the link at most this often (ns): a stall is seen within this of its start."""


def _json_codec() -> Any:
    """autobahn's own JSON codec (roslibpy depends on autobahn, autobahn on ujson): ~3x the
    standard library's on a MagneticSensor frame; else the standard library's."""
    try:
        import ujson

        return ujson
    except ImportError:  # pragma: no cover - an autobahn without it
        return json


_fast_json: Any = _json_codec()


def decode_frame(payload: bytes) -> Any:
    """A rosbridge frame's JSON, by the fast codec; what it refuses goes to the standard
    library, whose verdict (and error) stands, so a frame reads exactly as ``json.loads`` would
    read it (the tests hold the two equal on the malformed kinds the fakes send)."""
    try:
        return _fast_json.loads(payload)
    except (ValueError, OverflowError, RecursionError):
        return json.loads(payload.decode("utf8"))


def encode_message(message: dict[str, Any]) -> bytes:
    """A rosbridge message as a frame's bytes (plain JSON types only: what the live publisher
    and the robot sink build), by the fast codec."""
    return _fast_json.dumps(message, ensure_ascii=False, escape_forward_slashes=False).encode(
        "utf8"
    )


def roslibpy_module() -> Any:
    return require_extra("roslibpy", extra="robot", purpose="the rosbridge backends")


class BadMessage(ValueError):
    """A message that cannot be one of ours (dropped and counted, never raised to the recorder).

    ``kind`` names the fault for the counts a session reports (one count per kind)."""

    def __init__(self, text: str, kind: str = "malformed field"):
        super().__init__(text)
        self.kind = kind


ROS_SECS_MAX = 2**32 - 1
"""A ROS time's seconds are a uint32 (ROS 1 ``time``; ROS 2 ``builtin_interfaces/Time`` int32)."""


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
        raise BadMessage(
            f"header stamp {_excerpt(stamp)} is not integer seconds and nanoseconds", "bad stamp"
        )
    # nanoseconds outside one second and seconds beyond a ROS time are no stamp (10^18 ns would
    # otherwise pass for a time in 2001, and 2^40 s overflow every consumer's int64)
    if not (0 <= (nsecs or 0) < 1_000_000_000 and 0 <= secs <= ROS_SECS_MAX):
        raise BadMessage(
            f"header stamp {_excerpt(stamp)} is outside a ROS time (secs 0..2^32-1, nsecs "
            "0..999999999)",
            "bad stamp",
        )
    t = secs * 1_000_000_000 + (nsecs or 0)
    if t > INT64_MAX:  # pragma: no cover - 2^32 s fit in int64 ns
        raise BadMessage(f"header stamp {secs} s is beyond the int64 nanoseconds of a log")
    return t if t > 0 else None


def _excerpt(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def ns_to_stamp(t_ns: int, ros_version: int) -> dict[str, int]:
    secs, nsecs = divmod(int(t_ns), 1_000_000_000)
    return {"secs": secs, "nsecs": nsecs} if ros_version == 1 else {"sec": secs, "nanosec": nsecs}


def uint8_array(value: Any) -> list[int]:
    """A ``uint8[]`` field: rosbridge (ROS 1) sends base64 text, ROS 2 bridges send a list."""
    if isinstance(value, str):
        try:
            return list(base64.b64decode(value, validate=True))
        except (binascii.Error, ValueError):
            raise BadMessage("sensor_id is not base64 uint8[]", "bad sensor_id") from None
    if value is None:
        return []
    if not isinstance(value, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255 for v in value
    ):
        raise BadMessage("sensor_id is not a uint8[]", "bad sensor_id")
    return list(value)


def _floats(msg: dict[str, Any], key: str) -> list[float]:
    """A ``float32[]`` field as Python floats (a handful per message: lists, not arrays)."""
    value = msg.get(key)
    if value is None:
        return []
    if not isinstance(value, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise BadMessage(f"{key} is not a float32[]", f"bad {key}")
    try:
        return [float(v) for v in value]
    except OverflowError:  # a JSON integer beyond every float (10^400)
        raise BadMessage(f"{key} holds a number beyond the float range", f"bad {key}") from None


_NO_AXES = (math.nan, math.nan, math.nan)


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
        # frames that are no rosbridge message, by kind (counted here, never a traceback)
        self.malformed: Counter[str] = Counter()
        # the link's round trip: websocket pings in flight (seq -> monotonic send ns)
        self.max_round_trip_ns = int(round(cfg.max_round_trip_s * 1e9))
        self._ping_seq = 0
        self._pings: dict[int, int] = {}
        self.acked_seq = 0
        self.round_trip_ns: int | None = None
        self._round_trips: deque[int] = deque(maxlen=16)
        self._ack_hooks: list[Any] = []

    def connect(self) -> None:
        roslibpy = roslibpy_module()
        from roslibpy.core import RosTimeoutError

        for name in ("twisted", "roslibpy"):
            logger = logging.getLogger(name)
            if _FILTER not in logger.filters:
                logger.addFilter(_FILTER)
        self.ros = roslibpy.Ros(host=self.cfg.host, port=self.cfg.port)
        f = self.ros.factory
        set_options = getattr(f, "setProtocolOptions", None)  # autobahn's (the twisted transport)
        if set_options is not None:
            # autobahn checks every incoming frame's UTF-8 in Python, byte state by byte state;
            # the JSON decoder checks it anyway (a frame that is not UTF-8 is "not JSON")
            set_options(utf8validateIncoming=False)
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
        if getattr(f, "_proto", None) is not None:
            self._guard(f._proto)
            self._network_thread(self._no_delay, f._proto)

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

    def _on_ready(self, proto: Any = None, *_: Any) -> None:
        t = self.clock.now_ns()
        if proto is not None:
            self._guard(proto)
            self._no_delay(proto)
        with self._lock:
            self._pings.clear()  # pings of the old connection are never answered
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

    def _no_delay(self, proto: Any) -> None:
        """TCP_NODELAY on the link's socket (on the network thread, at each connect). roslibpy's
        client leaves Nagle's algorithm on, so the small ping after a target waits for the
        target's delayed ACK, and the next target waits behind it: every few targets reached the
        robot some 25 ms late (measured at a receiver in another process), bunching deliveries
        beyond the speed bound's jitter allowance. A control link sends each frame at once."""
        transport = getattr(proto, "transport", None)
        set_no_delay = getattr(transport, "setTcpNoDelay", None)
        if set_no_delay is None:  # pragma: no cover - another transport: nothing to set
            return
        try:
            set_no_delay(True)
        except OSError:  # pragma: no cover - not a TCP socket (a test double)
            pass

    @property
    def is_connected(self) -> bool:
        return self.ros is not None and bool(self.ros.is_connected) and self._lost_at is None

    # -- the seam between the websocket and roslibpy
    def _guard(self, proto: Any) -> None:
        """Parse each frame before roslibpy does: a frame that is not JSON, not an object or of
        an op nobody handles is counted by kind and dropped (roslibpy would log a traceback per
        frame on the user's terminal); a handler's failure likewise. Pongs answer our pings."""
        if getattr(proto, "_joint_calib_guarded", False):
            return
        from roslibpy.core import Message

        handlers = getattr(proto, "_message_handlers", None)
        if handlers is None:  # pragma: no cover - another roslibpy layout: keep its own
            return

        def on_message(payload: bytes, is_binary: bool = False) -> None:
            if is_binary:
                self._malformed("binary frame")
                return
            try:
                message = decode_frame(payload)
            except (UnicodeDecodeError, ValueError, RecursionError):
                self._malformed("not JSON")
                return
            if not isinstance(message, dict):
                self._malformed("not a JSON object")
                return
            handler = handlers.get(message.get("op"))
            if handler is None:
                self._malformed("unknown op")
                return
            try:
                handler(Message(message))
            except Exception as exc:  # noqa: BLE001 - a frame must not stop the link
                self._malformed(f"unreadable {message.get('op')} ({type(exc).__name__})")

        proto.onMessage = on_message
        proto.onPong = self._on_pong
        proto._joint_calib_guarded = True

    def _malformed(self, kind: str) -> None:
        t = self.clock.now_ns()
        with self._lock:
            self.malformed[kind] += 1
            n = self.malformed[kind]
            if n <= MAX_BAD_MESSAGE_EVENTS or n % 1000 == 0:
                self.events.append(
                    (t, "WARNING", f"{self.what}: frame dropped ({kind}); {n} of this kind so far")
                )

    def call_on_network_thread(self, fn: Any, *args: Any) -> None:
        """Run ``fn(*args)`` on the link's network thread (soon, in the order of calls)."""
        self._network_thread(fn, *args)

    def after_this_read(self, fn: Any) -> None:
        """On the network thread: run ``fn()`` once the frames of the data just read have all
        been handled (the event loop's next turn), before it reads again."""
        f = self.ros.factory
        if hasattr(f, "stopTrying"):
            from twisted.internet import reactor

            cast(Any, reactor).callLater(0, fn)
        else:  # pragma: no cover - the asyncio transport
            f.manager.loop.call_soon(fn)

    # -- the round trip: does the link drain?
    def _network_thread(self, fn: Any, *args: Any) -> None:
        f = self.ros.factory
        if hasattr(f, "stopTrying"):
            from twisted.internet import reactor

            reactor.callFromThread(fn, *args)
        else:  # pragma: no cover - the asyncio transport
            f.manager.loop.call_soon_threadsafe(fn, *args)

    def ping(self) -> int | None:
        """Send a websocket ping after everything sent so far; its pong says the robot's
        rosbridge has read all of it. Returns the ping's sequence number (None: no link)."""
        proto = getattr(self.ros.factory, "_proto", None) if self.ros is not None else None
        if proto is None or not self.is_connected:
            return None
        now = time.monotonic_ns()
        with self._lock:
            # one ping in flight per PING_EVERY_S is enough to see a stall that soon after
            newest = max(self._pings.values(), default=None)
            if newest is not None and now - newest < PING_EVERY_NS:
                return None
            self._ping_seq += 1
            seq = self._ping_seq
            self._pings[seq] = now

        def send() -> None:
            try:
                proto.sendPing(seq.to_bytes(8, "big"))
            except Exception:  # noqa: BLE001 - a closing link answers no ping; the loss is an event
                pass

        self._network_thread(send)
        return seq

    def _on_pong(self, payload: bytes) -> None:
        if len(payload) != 8:
            return
        seq = int.from_bytes(payload, "big")
        now = time.monotonic_ns()
        with self._lock:
            sent = self._pings.get(seq)
            if sent is None:
                return
            # frames arrive in order: every earlier ping is answered too
            for s in [s for s in self._pings if s <= seq]:
                del self._pings[s]
            self.acked_seq = max(self.acked_seq, seq)
            self.round_trip_ns = now - sent
            self._round_trips.append(now - sent)
            hooks = list(self._ack_hooks)
        for hook in hooks:
            hook(seq)

    def typical_round_trip_ns(self) -> int:
        """The median of the last 16 round trips (0 before any): the link's usual delay, which a
        single stall does not move."""
        with self._lock:
            trips = sorted(self._round_trips)
        return trips[len(trips) // 2] if trips else 0

    def on_ack(self, hook: Any) -> None:
        """Call ``hook(seq)`` (on the network thread) when ping ``seq`` is answered."""
        self._ack_hooks.append(hook)

    def unanswered_s(self, now_ns: int | None = None) -> float:
        """How long the oldest unanswered ping has waited (0.0: none waits)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            oldest = min(self._pings.values(), default=None)
        return 0.0 if oldest is None else max(now - oldest, 0) / 1e9

    def drains(self, now_ns: int | None = None, *, bound_ns: int | None = None) -> bool:
        """Whether the link carries what is sent: no ping unanswered for longer than
        ``max_round_trip_s`` (or a sender's own tighter ``bound_ns``). While it does not, a
        sender drops (never queues) what it would send, so a stalled robot does not get a burst
        of stale messages when it wakes up."""
        bound = self.max_round_trip_ns
        if bound_ns is not None:
            bound = min(bound_ns, bound)
        return self.unanswered_s(now_ns) * 1e9 <= bound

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
        self.dropped_kinds: Counter[str] = Counter()  # messages dropped, by what was wrong
        self._foreign_ids: set[int] = set()
        # called (on the network thread) after each reading is queued: a live session estimating
        # several joints on one thread wakes it, instead of one thread per joint waiting
        self.on_pending: Callable[[], None] | None = None
        self._empty: MagneticBatch | None = None
        self.quiet_below_mT = max(
            0.0, min(cfg.range_mT, error_value_floor_mT(cfg.lsb_mT))
        )  # a reading whose every axis is smaller is neither saturated nor the error value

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
            self._drop(t_recv, str(exc), exc.kind)
            return
        with self._cv:
            self.received += 1
            self._queue.append(item)
            self._cv.notify_all()
        wake = self.on_pending
        if wake is not None:
            wake()

    def _parse(
        self, msg: dict[str, Any], t_recv: int
    ) -> tuple[int, int, np.ndarray, np.ndarray, int]:
        ids = uint8_array(msg.get("sensor_id"))
        xs, ys, zs = _floats(msg, "x"), _floats(msg, "y"), _floats(msg, "z")
        rows: list[tuple[float, float, float] | None] = [None] * len(self.sensor_ids)
        n = min(len(ids), len(xs), len(ys), len(zs))
        for j, sid in enumerate(ids[:n]):
            k = self._column.get(sid)
            if k is not None:
                rows[k] = (xs[j], ys[j], zs[j])
        with np.errstate(over="ignore"):  # beyond float32: inf, no measurement (below)
            field = np.array([_NO_AXES if r is None else r for r in rows], np.float32)
        present = np.array([r is not None for r in rows])
        header = msg.get("header") or {}
        if not isinstance(header, dict):
            raise BadMessage("header is not a std_msgs/Header", "bad header")
        t_pub = stamp_to_ns(header.get("stamp")) or t_recv
        seq = header.get("seq", self.received)
        seq = seq & 0xFFFFFFFF if isinstance(seq, int) else self.received & 0xFFFFFFFF
        # non-finite values (a float32 overflow) are no measurement
        present &= np.isfinite(field).all(axis=1)
        if not present.all():
            field[~present] = np.nan
        return t_recv, t_pub, field, self._flag(field, present), seq

    def _drop(self, t_ns: int, why: str, kind: str = "malformed field") -> None:
        with self._cv:
            self.dropped += 1
            self.dropped_kinds[kind] += 1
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
        if present.all() and np.abs(field).max() < self.quiet_below_mT:
            # every sensor there, every axis below the error value and the range (most
            # messages): neither test can flag it
            status = np.zeros(len(present), np.uint32)
        else:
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
        return self.read_pending(READ_WAIT_S)

    def read_pending(self, wait_s: float = 0.0) -> MagneticBatch:
        """What has arrived, waiting at most ``wait_s`` for something (0: return at once)."""
        with self._cv:
            if not self._queue and wait_s > 0:
                self._cv.wait(wait_s)
            items = list(self._queue)
            self._queue.clear()
        s = len(self.sensor_ids)
        if not items:
            if self._empty is None:  # asked for at every wake-up of a live session: made once
                self._empty = MagneticBatch(
                    np.zeros(0, np.int64),
                    np.zeros(0, np.int64),
                    np.zeros((0, s, 3), np.float32),
                    np.zeros((0, s), np.uint32),
                    np.zeros((0, s), np.float32),
                    np.zeros((0, s), np.uint32),
                )
            return self._empty
        log_t = np.array([i[0] for i in items], np.int64)
        pub_t = np.array([i[1] for i in items], np.int64)
        field = np.stack([i[2] for i in items]).astype(np.float32)
        status = np.stack([i[3] for i in items]).astype(np.uint32)
        seq = np.array([[i[4]] * s for i in items], np.uint32)
        temp = np.full((len(items), s), np.nan, np.float32)
        return MagneticBatch(log_t, pub_t, field, status, temp, seq)


class RosbridgeRobotSink(RobotSink):
    """Joint targets out as ``sensor_msgs/JointState``, through :class:`TargetGuard` first.

    Bounded as the robot receives them, not only as they leave:

    * **Start.** A session starts where the joint is: the robot's measured joint state
      (``state_topic``, :attr:`start_q`; the recorder starts its trajectory there), from which
      the guard ramps onto the trajectory at ``ramp_speed``.
      Without one it refuses to move (:class:`DeviceError` at connect), unless the rig sets
      ``start_speed``: then the first target goes out alone and the guard ramps from it at that
      speed.
    * **A link that does not drain.** Every target is followed by a websocket ping; while a ping
      waits longer than ``max_round_trip_s`` for its pong, new targets are dropped, not queued,
      and the drop is logged. When the pongs are back (the robot's rosbridge has read everything),
      the guard holds still for as long as the targets still in flight at the stall take at the
      ramp speed (they arrive as a burst) and ramps on from the last target the robot got.
    * **A burst.** At most one target per half a target period goes out; the rest of a burst
      is dropped (logged), never queued.
    * **A lost link.** Nothing is sent (the robot holds its last target); back, the guard ramps
      from the last target the robot acknowledged.

    ``dry_run``: connect (so a setup check covers the link and the joint state) and run the guard
    (so clamping shows up as events), but never advertise or publish anything."""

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
        self.state: Any = None
        self._events: list[tuple[int, str, str]] = []
        self._lock = threading.Lock()
        self._holding = False
        self.sent = 0
        self.held = 0
        self.stall_drops = 0
        self.stalls = 0
        self._seq = 0
        self.dry_run = dry_run
        self.measured: np.ndarray | None = None  # the robot's last joint state (rad)
        self.start_q: np.ndarray | None = None  # where the joint was at connect (measured)
        self._measured_ns = 0
        self._state_cv = threading.Condition()
        self._ramp_first: float | None = None  # no state: ramp from the first target at this
        self._inflight: dict[int, np.ndarray] = {}  # ping seq -> the target it follows
        self.acked: np.ndarray | None = None  # the last target the robot's rosbridge has read
        self._stall: tuple[int, np.ndarray | None] | None = None  # (since ns, acked then)
        self.last_sent: np.ndarray | None = None
        self._min_gap_ns = int(round(0.5e9 / cfg.target_rate_hz))
        self._last_send_mono = -(2**62)
        self.burst_drops = 0
        self._last_burst_event_ns = -(2**62)

    @classmethod
    def probe(cls, config: RobotRosbridgeConfig | None) -> ProbeReport:
        """Try the link: ``reachable`` or the one-line reason."""
        return _probe_link(config, "robot")

    def connect(self) -> None:
        roslibpy = roslibpy_module()
        self.link.connect()
        try:
            self.link.on_ack(self._on_ack)
            if not self.dry_run:
                self.topic = roslibpy.Topic(
                    self.link.ros, self.cfg.topic, self.cfg.message_type, queue_size=1
                )
                self.topic.advertise()
            self._start_state(roslibpy)
        except BaseException:
            self.disconnect()
            raise
        self._connected = True

    def _start_state(self, roslibpy: Any) -> None:
        """Where the session starts from: the robot's joint state, else ``start_speed``'s ramp
        from the first target, else a refusal."""
        cfg, names = self.cfg, ", ".join(self.cfg.joint_names)
        if cfg.state_topic is not None:
            self.state = roslibpy.Topic(
                self.link.ros, cfg.state_topic, "sensor_msgs/JointState", queue_length=1
            )
            self.state.subscribe(self._on_state)
            with self._state_cv:
                self._state_cv.wait_for(
                    lambda: self.measured is not None, timeout=cfg.connect_timeout_s
                )
                q = None if self.measured is None else self.measured.copy()
            if q is not None:
                self.start_q = q
                self.guard.start_ramp(q, cfg.ramp_speed)
                self._event(
                    "INFO",
                    f"robot: starting from the joint state on {cfg.state_topic} "
                    f"({self.guard._text(q)} rad), ramping at {cfg.ramp_speed:.2f} rad/s",
                )
                return
        where = (
            f"no sensor_msgs/JointState naming {names} on {cfg.state_topic} within "
            f"{cfg.connect_timeout_s:g} s"
            if cfg.state_topic is not None
            else "no robot.rosbridge.state_topic"
        )
        if cfg.start_speed is None:
            raise DeviceError(
                f"robot: {where}, so the sink does not know where the joint is and will not move "
                "it; start the robot's joint-state publisher, fix robot.rosbridge.state_topic, or "
                "set robot.rosbridge.start_speed (rad/s) to start at the first target and ramp "
                "from it"
            )
        self._ramp_first = min(cfg.start_speed, cfg.max_speed)
        self._event(
            "WARNING",
            f"robot: {where}; the first target is sent as it is and the joint ramps from it at "
            f"start_speed {self._ramp_first:.2f} rad/s",
        )

    def _on_state(self, msg: Any) -> None:
        """The robot's measured joint state (roslibpy's thread): our three joints, by name."""
        try:
            names, pos = msg.get("name"), msg.get("position")
            index = {n: k for k, n in enumerate(names)} if isinstance(names, list) else {}
            q = np.array([pos[index[n]] for n in self.cfg.joint_names], float)
        except (AttributeError, KeyError, IndexError, TypeError, ValueError, OverflowError):
            return  # not our joints' state
        if not np.isfinite(q).all():
            return
        with self._state_cv:
            self.measured, self._measured_ns = q, time.monotonic_ns()
            self._state_cv.notify_all()

    def _on_ack(self, seq: int) -> None:
        with self._lock:
            done = [s for s in self._inflight if s <= seq]
            if done:
                self.acked = self._inflight[max(done)]
            for s in done:
                del self._inflight[s]

    def _event(self, level: str, text: str) -> None:
        with self._lock:
            self._events.append((self.clock.now_ns(), level, text))

    def disconnect(self) -> None:
        for topic, op in ((self.topic, "unadvertise"), (self.state, "unsubscribe")):
            if topic is not None:
                try:
                    getattr(topic, op)()
                except Exception:  # noqa: BLE001
                    pass
        self.topic = self.state = None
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
            "state_topic": self.cfg.state_topic,
            "start_speed": self.cfg.start_speed,
            "max_round_trip_s": self.cfg.max_round_trip_s,
            "dry_run": self.dry_run,
        }

    def status(self) -> DeviceStatus:
        state = "ok" if self.link.is_connected else "lost"
        detail = "holding the last target" if self._holding else ""
        if self._stall is not None:
            detail = "link not draining; targets dropped"
        return DeviceStatus(
            self.name,
            state,
            detail,
            {
                "sent": self.sent,
                "clamped": self.guard.clamped,
                "dropped": self.guard.dropped,
                "stall_drops": self.stall_drops,
                "burst_drops": self.burst_drops,
            },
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

    def _resume_from(self) -> np.ndarray | None:
        """The last target the robot got (acknowledged), else its measured state."""
        with self._lock:
            if self.acked is not None:
                return self.acked.copy()
        with self._state_cv:
            return None if self.measured is None else self.measured.copy()

    def _paced(self, t_ns: int) -> bool:
        """Whether a target may go out now as far as the rate goes: at most one per half a
        target period. A burst of targets (a sender that fell behind, a batch) is dropped, not
        queued: packed together on the wire they would reach the robot faster than they left."""
        gap = time.monotonic_ns() - self._last_send_mono
        if gap >= self._min_gap_ns:
            return True
        if self._min_gap_ns - gap <= self._min_gap_ns // 2:  # nearly due: wait for it
            time.sleep((self._min_gap_ns - gap) / 1e9)
            return True
        with self._lock:
            self.burst_drops += 1
            if t_ns - self._last_burst_event_ns > 1_000_000_000:
                self._last_burst_event_ns = t_ns
                self._events.append(
                    (
                        t_ns,
                        "WARNING",
                        "robot: targets come faster than half a target period apart (a burst); "
                        f"dropped, not queued ({self.burst_drops} so far)",
                    )
                )
        return False

    def _drains(self, t_ns: int) -> bool:
        """Whether targets may go out now; opens and closes a stall (drops, the ramp after)."""
        if self.dry_run:
            return True
        drains = self.link.drains()
        with self._lock:
            stall = self._stall
            if not drains:
                if stall is None:
                    self.stalls += 1
                    self._stall = (t_ns, None if self.acked is None else self.acked.copy())
                    self._events.append(
                        (
                            t_ns,
                            "WARNING",
                            f"robot: the link does not drain (a ping unanswered for "
                            f"{self.link.unanswered_s():.2f} s > max_round_trip_s "
                            f"{self.cfg.max_round_trip_s:g} s); targets dropped, not queued",
                        )
                    )
                return False
            if stall is None:
                return True
            self._stall = None
            since, acked_then = stall
            last = self.last_sent
        # everything sent before the stall has reached the robot's rosbridge now, as a burst:
        # hold still as long as that burst's motion takes at the ramp speed, then ramp on
        speed = self.cfg.ramp_speed
        burst = 0.0
        if last is not None and acked_then is not None:
            burst = float(np.max(np.abs(last - acked_then)))
        start = self._resume_from()
        if start is not None:
            hold = time.monotonic_ns() + int(round(burst / speed * 1e9))
            self.guard.start_ramp(start, speed, hold_until_ns=hold)
        self._event(
            "INFO",
            f"robot: the link drains again after {(t_ns - since) / 1e9:.2f} s; holding "
            f"{burst / speed:.2f} s, then ramping from the last target the robot got",
        )
        return True

    def send(self, targets: TargetBatch) -> TargetBatch | None:
        """Publish ``targets`` through the guard; returns what was (or in a dry run would be)
        sent, ``None`` while disconnected, while the link does not drain or when the guard
        dropped every target.

        Each target's step is bounded by the time since the previous send, so a batch of
        several targets moves the joint no further than its first would: send targets as they
        fall due."""
        if len(targets) == 0:
            return None
        roslibpy = roslibpy_module()
        if not self.link.is_connected:
            # Hold: the robot keeps the last target it got. Nothing is queued for later (a burst
            # of stale targets after a reconnect would jerk the joint).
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
            back = self._holding
            self._holding = False
            if back:  # the old connection's pings are never answered
                self._inflight.clear()
        if back:
            start = self._resume_from()
            if start is not None:
                self.guard.start_ramp(start, self.cfg.ramp_speed)
            self._event("INFO", "robot: rosbridge back; ramping from the last target the robot got")
        keep = np.zeros(len(targets), bool)
        out = np.zeros((len(targets), 3))
        for i, (t, q) in enumerate(zip(targets.publish_time_ns.tolist(), targets.q, strict=True)):
            if not self._paced(int(t)):
                continue
            if not self._drains(int(t)):
                with self._lock:
                    self.stall_drops += 1
                continue
            wait = self.guard.pace_s(q)  # a few ms at most, after a late send
            if wait > 0:
                time.sleep(wait)
            safe, events = self.guard.step(int(t), q)  # now, on the monotonic send clock
            if events:
                with self._lock:
                    self._events.extend(events)
            if safe is None:
                continue
            if self._ramp_first is not None:  # no joint state: ramp from the first target
                self.guard.start_ramp(safe, self._ramp_first)
                self._ramp_first = None
            keep[i], out[i] = True, safe
            self._last_send_mono = time.monotonic_ns()
            if not self.dry_run:
                self.topic.publish(roslibpy.Message(self.message(int(t), safe)))
                self.sent += 1
                self.last_sent = safe.copy()
                seq = self.link.ping()
                if seq is not None:
                    with self._lock:
                        self._inflight[seq] = safe.copy()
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
