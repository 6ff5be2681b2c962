"""A local websocket server speaking the rosbridge v2 JSON protocol, for tests.

Binds 127.0.0.1 on an ephemeral port and runs its own asyncio loop in a thread. It implements
what a rosbridge_server does for topics: ``advertise`` / ``unadvertise`` / ``subscribe`` /
``unsubscribe`` / ``publish`` (a client's publish is delivered to the other clients subscribed
to that topic and recorded). Tests publish "robot" messages with :meth:`publish`, look at what
the client sent with :meth:`received`, hook a simulated robot in with :meth:`on_publish`, and
cut the connection with :meth:`stop` / :meth:`drop_clients` and bring it back with :meth:`start`
on the same port.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import socket
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

from websockets.asyncio.server import ServerConnection, serve


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RosbridgeServer:
    def __init__(self, port: int | None = None):
        self.host = "127.0.0.1"
        self.port = port or free_port()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="fake-rosbridge", daemon=True
        )
        self._thread.start()
        self._server: Any = None
        self._clients: set[ServerConnection] = set()
        self._subs: dict[str, set[ServerConnection]] = defaultdict(set)
        self.advertised: dict[str, str] = {}
        self.subscribed: dict[str, str] = {}
        self.ops: list[dict[str, Any]] = []
        self._received: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
        self._hooks: dict[str, list[Callable[[int, dict[str, Any]], None]]] = defaultdict(list)
        self.connections = 0
        self._lock = threading.Lock()
        self._latched: dict[str, Any] = {}  # topic -> message, or a function making it

    # -- lifecycle (thread-safe, blocking)
    def _call(self, coro: Any, timeout: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def start(self) -> RosbridgeServer:
        async def go() -> None:
            self._server = await serve(
                self._handler, self.host, self.port, compression=None, ping_interval=None
            )

        self._call(go())
        return self

    def stop(self) -> None:
        """Stop listening and close every connection (the robot's rosbridge went away)."""

        async def go() -> None:
            if self._server is not None:
                self._server.close()
                await self._server.wait_closed()
                self._server = None
            self._clients.clear()
            self._subs.clear()

        self._call(go())

    def drop_clients(self) -> None:
        """Close the client connections but keep listening (a network blip)."""

        async def go() -> None:
            for c in list(self._clients):
                await c.close()

        self._call(go())

    def close(self) -> None:
        self.stop()
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)

    def __enter__(self) -> RosbridgeServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- protocol
    async def _handler(self, ws: ServerConnection) -> None:
        self._clients.add(ws)
        self.connections += 1
        try:
            async for raw in ws:
                msg = json.loads(raw)
                with self._lock:
                    self.ops.append(msg)
                op = msg.get("op")
                topic = msg.get("topic", "")
                if op == "advertise":
                    self.advertised[topic] = msg.get("type", "")
                elif op == "unadvertise":
                    self.advertised.pop(topic, None)
                elif op == "subscribe":
                    self.subscribed[topic] = msg.get("type", "")
                    self._subs[topic].add(ws)
                    if topic in self._latched:  # a latched topic's last message, at once
                        latched = self._latched[topic]
                        body = latched() if callable(latched) else latched
                        await ws.send(json.dumps({"op": "publish", "topic": topic, "msg": body}))
                elif op == "unsubscribe":
                    self._subs[topic].discard(ws)
                elif op == "publish":
                    t = time.time_ns()
                    with self._lock:
                        self._received[topic].append((t, msg["msg"]))
                    for hook in self._hooks.get(topic, []):
                        hook(t, msg["msg"])
                    out = json.dumps({"op": "publish", "topic": topic, "msg": msg["msg"]})
                    for other in list(self._subs.get(topic, ())):
                        if other is not ws:
                            await other.send(out)
        except Exception:  # noqa: BLE001 - a client that vanishes mid-message is routine here
            pass
        finally:
            self._clients.discard(ws)
            for subs in self._subs.values():
                subs.discard(ws)

    # -- test API
    def publish(self, topic: str, msg: dict[str, Any]) -> int:
        """Send ``msg`` to every client subscribed to ``topic``; returns how many got it."""

        async def go() -> int:
            out = json.dumps({"op": "publish", "topic": topic, "msg": msg})
            n = 0
            for ws in list(self._subs.get(topic, ())):
                try:
                    await ws.send(out)
                    n += 1
                except Exception:  # noqa: BLE001
                    pass
            return n

        return self._call(go())

    def publish_many(self, topic: str, msgs: list[dict[str, Any]]) -> list[int]:
        """Send each of ``msgs`` (one websocket frame each, in order) to every client subscribed
        to ``topic``, in one turn of the server's loop (a robot's bridge relays the messages of
        one instant together); returns each message's send time (ns, the wall clock)."""

        async def go() -> list[int]:
            sent = []
            subs = list(self._subs.get(topic, ()))
            for msg in msgs:
                out = json.dumps({"op": "publish", "topic": topic, "msg": msg})
                for ws in subs:
                    try:
                        await ws.send(out)
                    except Exception:  # noqa: BLE001
                        pass
                sent.append(time.time_ns())
            return sent

        return self._call(go())

    def latch(self, topic: str, msg: dict[str, Any] | Callable[[], dict[str, Any]]) -> int:
        """Keep ``msg`` (or what ``msg()`` returns at the time) for every later subscriber, as a
        latched ROS topic does, and publish it now."""
        self._latched[topic] = msg
        return self.publish(topic, msg() if callable(msg) else msg)

    def send_raw(self, text: str) -> int:
        """Send a raw websocket text frame (any garbage) to every client."""

        async def go() -> int:
            n = 0
            for ws in list(self._clients):
                try:
                    await ws.send(text)
                    n += 1
                except Exception:  # noqa: BLE001
                    pass
            return n

        return self._call(go())

    def subscribers(self, topic: str) -> int:
        return len(self._subs.get(topic, ()))

    def wait_for_subscriber(self, topic: str, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.subscribers(topic):
                return True
            time.sleep(0.02)
        return False

    def received(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        with self._lock:
            return list(self._received[topic])

    def on_publish(self, topic: str, hook: Callable[[int, dict[str, Any]], None]) -> None:
        """Call ``hook(receive_time_ns, msg)`` for every message a client publishes on ``topic``."""
        self._hooks[topic].append(hook)


def magnetic_message(
    joint_id: int,
    sensor_ids: list[int],
    field_mT: Any,
    stamp_ns: int,
    *,
    ros_version: int = 1,
    seq: int = 0,
) -> dict[str, Any]:
    """A ``roboy_middleware_msgs/MagneticSensor`` as rosbridge serialises it.

    rosbridge (ROS 1) sends ``uint8[]`` fields as base64 strings; ROS 2 bridges send lists.
    """
    secs, nsecs = divmod(int(stamp_ns), 1_000_000_000)
    stamp = {"secs": secs, "nsecs": nsecs} if ros_version == 1 else {"sec": secs, "nanosec": nsecs}
    header: dict[str, Any] = {"stamp": stamp, "frame_id": ""}
    if ros_version == 1:
        header["seq"] = seq
    f = [[float(v) for v in row] for row in field_mT]
    ids: Any = (
        base64.b64encode(bytes(sensor_ids)).decode() if ros_version == 1 else list(sensor_ids)
    )
    return {
        "header": header,
        "id": joint_id,
        "sensor_id": ids,
        "x": [r[0] for r in f],
        "y": [r[1] for r in f],
        "z": [r[2] for r in f],
    }


def joint_state_message(names: list[str], q: Any, stamp_ns: int | None = None) -> dict[str, Any]:
    """A ``sensor_msgs/JointState`` (ROS 1 stamp) as rosbridge serialises it."""
    secs, nsecs = divmod(int(time.time_ns() if stamp_ns is None else stamp_ns), 1_000_000_000)
    return {
        "header": {"stamp": {"secs": secs, "nsecs": nsecs}, "frame_id": "", "seq": 0},
        "name": list(names),
        "position": [float(v) for v in q],
        "velocity": [],
        "effort": [],
    }


GARBAGE_KINDS = (
    "good",
    "no x",
    "unknown sensor ids",
    "1e38 values",
    "nsecs 10^18",
    "secs near int64",
    "1000 s ahead",
    "before the previous",
    "repeated stamp",
    "not JSON",
    "unknown op",
    "x = 10^400",
)
"""What ``--garbage`` sends, one kind per reading period in turn (every other one good)."""


_FIRMWARE_SENT: dict[str, int] = {}
_UNUSABLE_STAMPS: list[int] = []


def _firmware(server: RosbridgeServer, a: Any, done: threading.Event) -> None:
    """Joint 0's MagneticSensor at 65 Hz on ``a.firmware``: a steady field, with every malformed
    kind in turn (``a.garbage``) and one burst of ``a.burst`` readings (``a.burst_at`` s in)."""
    server.wait_for_subscriber(a.firmware, timeout=120)
    period = 1 / 65
    t0 = time.monotonic()
    k = 0
    prev = 0
    burst_done = not a.burst
    sent = _FIRMWARE_SENT  # what went out, by kind (read at the end)
    while not done.is_set():
        t = time.time_ns()
        field = [[10.0 + 0.01 * (k % 7), -20.0, 30.0]] * 4
        msg = magnetic_message(0, [0, 1, 2, 3], field, t, seq=k)
        kind = GARBAGE_KINDS[(k // 2) % len(GARBAGE_KINDS)] if a.garbage and k % 2 else "good"
        raw = None
        st = msg["header"]["stamp"]
        if kind == "no x":
            msg.pop("x")
        elif kind == "unknown sensor ids":
            msg["sensor_id"] = base64.b64encode(bytes([9, 10, 11, 12])).decode()
        elif kind == "1e38 values":
            msg["x"] = [1e38] * 4
        elif kind == "nsecs 10^18":
            msg["header"]["stamp"] = {"secs": 0, "nsecs": 10**18}
        elif kind == "secs near int64":
            msg["header"]["stamp"] = {"secs": 2**63 // 10**9, "nsecs": 0}
        elif kind == "1000 s ahead":
            st["secs"] += 1000
        elif kind == "before the previous":
            secs, nsecs = divmod(prev - 5 * 10**8, 10**9)
            msg["header"]["stamp"] = {"secs": secs, "nsecs": nsecs}
        elif kind == "repeated stamp":
            secs, nsecs = divmod(prev, 10**9)
            msg["header"]["stamp"] = {"secs": secs, "nsecs": nsecs}
        elif kind == "not JSON":
            raw = "this is not json"
        elif kind == "unknown op":
            raw = '{"op": "no-such-op"}'
        elif kind == "x = 10^400":
            raw = (
                f'{{"op": "publish", "topic": "{a.firmware}", "msg": {{"id": 0, "x": '
                f'[1{"0" * 400}], "y": [1], "z": [1], "sensor_id": [0]}}}}'
            )
        if raw is not None:
            server.send_raw(raw)
        else:
            server.publish(a.firmware, msg)
        if kind == "good":
            prev = t
        elif kind in ("no x", "unknown sensor ids", "1e38 values"):
            _UNUSABLE_STAMPS.append(t)  # readings no sensor of which can be used
        sent[kind] = sent.get(kind, 0) + 1
        if not burst_done and time.monotonic() - t0 >= a.burst_at:
            burst_done = True
            for i in range(a.burst):  # readings 1 ms apart, all at once
                tb = time.time_ns() + i * 1000
                server.publish(a.firmware, magnetic_message(0, [0, 1, 2, 3], field, tb, seq=k))
            sent["burst"] = a.burst
        k += 1
        done.wait(max(0.0, t0 + k * period - time.monotonic()))


def _robot_process(argv: list[str] | None = None) -> int:
    """``python -m tests.fakes.rosbridge_server --port P --out FILE [--state-topic T --names
    a,b,c --start q0,q1,q2] [--target-topic T] [--estimate-topic T]``: the robot's end of the
    wire in a process of its own (so a prober can freeze it with SIGSTOP, TCP staying up).

    It records what arrives with its own monotonic receive clock and wall clock: joint targets on
    ``--target-topic`` and estimates on ``--estimate-topic``; it serves the robot's measured joint
    state, latched, as the last target it received (a robot that follows exactly), starting at
    ``--start``. On SIGTERM it writes ``{"targets": [[mono_ns, wall_ns, stamp_ns, q0, q1, q2],
    ...], "estimates": [[mono_ns, wall_ns, stamp_ns, valid, name0], ...]}`` to ``--out``."""
    import argparse
    import signal
    import sys

    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--target-topic", default="/roboy/middleware/JointTarget")
    ap.add_argument("--state-topic", default="/roboy/pinky/control/cardsflow_joint_states")
    ap.add_argument(
        "--names", default="shoulder_left_axis0,shoulder_left_axis1,shoulder_left_axis2"
    )
    ap.add_argument("--start", default="0.0,-0.5,-0.5")
    ap.add_argument("--estimate-topic", default=None)
    ap.add_argument("--firmware", default=None, help="MagneticSensor topic to publish on")
    ap.add_argument("--garbage", action="store_true", help="every malformed kind, interleaved")
    ap.add_argument("--burst", type=int, default=0, help="this many readings at once, once")
    ap.add_argument("--burst-at", type=float, default=2.0)
    a = ap.parse_args(argv)
    names = a.names.split(",")
    last = [float(v) for v in a.start.split(",")]
    targets: list[list[float]] = []
    estimates: list[list[Any]] = []

    def stamp(msg: dict[str, Any]) -> int:
        st = (msg.get("header") or {}).get("stamp") or {}
        return int(st.get("secs", st.get("sec", 0))) * 1_000_000_000 + int(
            st.get("nsecs", st.get("nanosec", 0))
        )

    def on_target(t_wall: int, msg: dict[str, Any]) -> None:
        q = [float(v) for v in msg["position"]]
        targets.append([time.monotonic_ns(), t_wall, stamp(msg), *q])
        last[:] = q

    def on_estimate(t_wall: int, msg: dict[str, Any]) -> None:
        name = (msg.get("name") or [""])[0]
        pos = msg.get("position") or []
        finite = bool(pos) and all(isinstance(v, int | float) and math.isfinite(v) for v in pos)
        estimates.append([time.monotonic_ns(), t_wall, stamp(msg), bool(pos), finite, name])

    server = RosbridgeServer(a.port)
    server.on_publish(a.target_topic, on_target)
    if a.estimate_topic:
        server.on_publish(a.estimate_topic, on_estimate)
    server.start()
    server.latch(a.state_topic, lambda: joint_state_message(names, last))
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    if a.firmware:
        threading.Thread(
            target=_firmware, args=(server, a, done), name="firmware", daemon=True
        ).start()
    print(f"ready {server.port}", flush=True)
    while not done.wait(0.1):
        pass
    with open(a.out, "w") as f:
        json.dump(
            {
                "targets": targets,
                "estimates": estimates,
                "firmware": _FIRMWARE_SENT,
                "unusable_stamps": _UNUSABLE_STAMPS,
            },
            f,
        )
    server.close()
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(_robot_process())
