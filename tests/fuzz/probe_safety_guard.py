"""Hostile target sequences through the real rosbridge sink, checked at the fake robot's end.

Each case is a sequence of targets sent in real time through :class:`RosbridgeRobotSink` (its
:class:`~joint_calib.collect.backends.safety.TargetGuard` included) to the local rosbridge server in
:mod:`tests.fakes.rosbridge_server`: NaN, ±inf and huge angles, targets far outside the limits or
far from the last one, stamps that stall, jump by days or run backwards, bursts of targets sent at
once, pauses of the sender, box or polygon limits, slow or fast speed bounds. The oracle reads what
the server received:

* every position is finite and inside the limits;
* the messages are exactly what the sink said it sent, in order (no invented or lost target);
* no step is faster than ``max_speed`` by the sink's send clock (the monotonic clock the guard
  read for each send: the bound the sink enforces), and none faster by the server's receive clock
  over any span of 0.1 s or more, beyond what the spread of the messages' transport delays in that
  case explains (the fake server shares this process, so its clock also measures the process's
  own scheduling).

Any violation is counted as ``silent_wrong`` (a bad send); the summary line counts the messages.
Run a campaign: ``python -m tests.fuzz.campaign probe_safety_guard --inputs 200``.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from joint_calib.collect.backends.configs import device_configs
from joint_calib.collect.backends.rosbridge import RosbridgeRobotSink, stamp_to_ns
from joint_calib.collect.devices import WallClock
from joint_calib.collect.log_format import TargetBatch
from joint_calib.errors import UserError
from joint_calib.rig import Rig, load_rig, rig_from_dict
from tests.fakes.rosbridge_server import RosbridgeServer, joint_state_message
from tests.fuzz.campaign import Outcome, Probe

RIG = "joint_calib/rigs/robot-shoulder-left.toml"
TOPIC = "/roboy/middleware/JointTarget"
STATE_TOPIC = "/roboy/pinky/control/cardsflow_joint_states"
ROBOT_WINDOW_S = 0.1
"""Spans shorter than this at the receiver measure the websocket's jitter, not the joint."""
WILD = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e308, -1e308, 5.0, -5.0, 1000.0]


@dataclass
class Send:
    sleep_s: float  # pause before this send
    stamp_ns: int
    q: list[list[float]]  # one target, or several sent as one batch


@dataclass
class SafetyCase:
    label: str
    box: bool
    max_speed: float
    rate_hz: float
    sends: list[Send] = field(default_factory=list)


def _target(rng: random.Random, last: list[float]) -> list[float]:
    r = rng.random()
    if r < 0.15:  # a non-finite or absurd angle somewhere
        q = list(last)
        q[rng.randrange(3)] = rng.choice(WILD)
        return q
    if r < 0.25:  # far away, possibly outside the limits
        return [rng.uniform(-3, 3) for _ in range(3)]
    if r < 0.35:  # all wild
        return [rng.choice(WILD) for _ in range(3)]
    step = rng.choice([0.0, 0.001, 0.01, 0.05, 0.3])
    return [v + rng.uniform(-step, step) for v in last]


def case(seed: int, *, max_sends: int = 40, max_pause_s: float = 0.3) -> SafetyCase:
    rng = random.Random(seed)
    rate = rng.choice([20.0, 50.0, 100.0])
    c = SafetyCase(
        label=f"seed {seed}",
        box=rng.random() < 0.4,
        max_speed=rng.choice([0.05, 0.45, 2.0, 10.0]),
        rate_hz=rate,
    )
    stamp = time.time_ns()
    last = [-0.3, -0.6, -0.8]  # inside both limits
    for _ in range(rng.randint(2, max_sends)):
        r = rng.random()
        if r < 0.6:
            sleep = 1.0 / rate
        elif r < 0.75:
            sleep = 0.0  # a burst: late targets sent back to back
        elif r < 0.9:
            sleep = rng.uniform(0, 3.0 / rate)  # jitter
        else:
            sleep = rng.uniform(0, max_pause_s)  # the sender stood still
        s = rng.random()
        if s < 0.7:
            stamp += int(1e9 / rate)
        elif s < 0.8:
            pass  # stalled stamps
        elif s < 0.9:
            stamp += rng.choice([10**15, -(10**12), 2**40])  # a jump, either way
        else:
            stamp -= int(1e9 / rate)  # backwards
        stamp = min(max(stamp, 1), 2**62)
        batch = [_target(rng, last) for _ in range(rng.choice([1, 1, 1, 1, 2, 5]))]
        last = next((q for q in reversed(batch) if all(math.isfinite(v) for v in q)), last)
        c.sends.append(Send(sleep, stamp, batch))
    return c


def cases(seed: int, n: int) -> Iterator[SafetyCase]:
    for k in range(n):
        yield case(seed * 1_000_003 + k)


def _rig(server: RosbridgeServer, c: SafetyCase) -> Rig:
    d = load_rig(RIG).to_dict()
    if c.box:
        d["limits"] = {"kind": "box", "q0": [-1.0, 0.5], "q1": [-1.2, -0.1], "q2": [-1.5, 0.0]}
    d["robot"]["max_speed"] = c.max_speed
    d["trajectory"]["target_rate_hz"] = c.rate_hz
    d["trajectory"]["max_speed"] = min(c.max_speed, d["trajectory"]["max_speed"])
    d["robot"]["rosbridge"].update(
        # a loaded machine can take seconds to accept a local websocket; that is not the guard's
        host=server.host,
        port=server.port,
        connect_timeout_s=30.0,
        reconnect_max_delay_s=0.5,
    )
    return rig_from_dict(d)


class _Recorded:
    """The guard's own record of each send: the send-clock time it used and what it let out."""

    def __init__(self, sink: RosbridgeRobotSink):
        self.sends: list[tuple[int, np.ndarray]] = []
        step = sink.guard.step

        def logged(t_ns: int, q: np.ndarray, now_ns: int | None = None) -> Any:
            now = sink.guard.clock() if now_ns is None else now_ns
            out, events = step(t_ns, q, now)
            if out is not None:
                self.sends.append((now, out.copy()))
            return out, events

        sink.guard.step = logged  # type: ignore[method-assign]


_SERVER: RosbridgeServer | None = None
_LOCK = threading.Lock()
TOTALS = {"messages": 0, "non_finite": 0, "outside": 0, "too_fast": 0, "mismatch": 0}
TRANSPORT = {"max_spread_s": 0.0}


def server() -> RosbridgeServer:
    """One fake robot for the whole campaign (started on first use, closed at exit)."""
    global _SERVER
    with _LOCK:
        if _SERVER is None:
            import atexit

            _SERVER = RosbridgeServer().start()
            # the robot's measured joint state, where each session starts: the last target it
            # received (a robot that follows exactly), first a point inside every case's limits
            names = list(load_rig(RIG).robot.joint_names)
            srv = _SERVER

            def state() -> dict[str, Any]:
                got = srv.received(TOPIC)
                q = got[-1][1]["position"] if got else [-0.3, -0.6, -0.8]
                return joint_state_message(names, q)

            _SERVER.latch(STATE_TOPIC, state)
            atexit.register(_SERVER.close)
        return _SERVER


def violations(
    received: list[tuple[int, dict[str, Any]]],
    sent: list[tuple[int, np.ndarray]],
    returned: list[np.ndarray],
    limits: Any,
    max_speed: float,
    period_s: float,
) -> dict[str, int]:
    """What is wrong with what the robot received (counts per kind; all zero when safe)."""
    bad = dict.fromkeys(("non_finite", "outside", "too_fast", "mismatch"), 0)
    if not received:
        bad["mismatch"] += int(bool(sent))
        return bad
    q = np.array([m["position"] for _, m in received], float)
    t_recv = np.array([t for t, _ in received], float) / 1e9
    finite = np.isfinite(q).all(axis=1)
    bad["non_finite"] = int((~finite).sum())
    bad["outside"] = int((~limits.contains(np.where(finite[:, None], q, 0.0))).sum())
    # exactly what the sink reported, in order, and what its guard let out
    if len(returned) != len(q) or not np.allclose(np.array(returned), q, rtol=0, atol=1e-12):
        bad["mismatch"] += 1
    if len(sent) != len(q) or not np.allclose(np.array([s for _, s in sent]), q, atol=1e-12):
        bad["mismatch"] += 1
    # by the send clock: every step
    if len(sent) == len(q) and len(q) > 1:
        t_send = np.array([t for t, _ in sent], float) / 1e9
        step = np.abs(np.diff(q, axis=0)).max(axis=1)
        bad["too_fast"] += int(np.sum(step > max_speed * np.diff(t_send) + 1e-9))
        # by the receive clock: any span of ROBOT_WINDOW_S or more; a message that spent longer
        # on its way than another makes the span between them look shorter, by at most the
        # spread of the delays (the two clocks' offset cancels in it)
        delay = t_recv - t_send
        spread = float(delay.max() - delay.min())
        dq = np.abs(q[None, :, :] - q[:, None, :]).max(axis=-1)
        dt = t_recv[None, :] - t_recv[:, None]
        span = dt >= ROBOT_WINDOW_S
        allowed = max_speed * (dt + period_s + spread) + 1e-9
        bad["too_fast"] += int(np.sum(span & (dq > allowed)))
        TRANSPORT["max_spread_s"] = max(TRANSPORT["max_spread_s"], spread)
    return bad


def check(c: SafetyCase) -> Outcome:
    srv = server()
    rig = _rig(srv, c)
    cfg = device_configs(rig).robot
    sink = RosbridgeRobotSink(cfg, WallClock())
    record = _Recorded(sink)
    before = len(srv.received(TOPIC))
    try:
        sink.connect()
    except UserError as exc:  # what a user sees: one line, exit 2, and nothing was sent
        if srv.received(TOPIC)[before:]:
            return Outcome("silent_wrong", f"{c.label}: sent although connect failed")
        return Outcome("clean_error", f"{c.label}: {exc}")
    returned: list[np.ndarray] = []
    try:
        deadline = time.monotonic() + 5
        while TOPIC not in srv.advertised and time.monotonic() < deadline:
            time.sleep(0.01)
        for s in c.sends:
            if s.sleep_s:
                time.sleep(s.sleep_s)
            t = np.full(len(s.q), s.stamp_ns, np.int64)
            out = sink.send(TargetBatch(t, t.copy(), np.array(s.q, float)))
            if out is not None:
                returned.extend(out.q)
        deadline = time.monotonic() + 5
        while len(srv.received(TOPIC)) - before < sink.sent and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)  # anything more the sink may have sent (it must not have)
    finally:
        sink.disconnect()
    received = srv.received(TOPIC)[before:]
    if any(stamp_to_ns(m["header"]["stamp"]) is None for _, m in received):
        return Outcome("silent_wrong", f"{c.label}: a message without a stamp")
    bad = violations(received, record.sends, returned, rig.limits, cfg.max_speed, 1 / c.rate_hz)
    with _LOCK:
        TOTALS["messages"] += len(received)
        for k, v in bad.items():
            TOTALS[k] += v
    if any(bad.values()):
        return Outcome("silent_wrong", f"{c.label}: {bad}")
    return Outcome("ok", c.label)


def summary() -> str:
    t = TOTALS
    return (
        f"safety guard: {t['messages']} targets received by the fake robot; sends of a "
        f"non-finite target {t['non_finite']}, outside the limits {t['outside']}, over-speed "
        f"{t['too_fast']}; received other than sent {t['mismatch']} (largest spread of transport "
        f"delays in a case: {1e3 * TRANSPORT['max_spread_s']:.1f} ms)"
    )


PROBE = Probe(name="safety guard", cases=cases, check=check, timeout_s=60.0, summary=summary)
