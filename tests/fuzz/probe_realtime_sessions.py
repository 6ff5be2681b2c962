"""Real-time sessions against the hardware fakes, stopped and continued at random.

Each case is one process (:mod:`tests.fuzz.realtime_session`): a real-time ``joint-calib
collect`` on the example robot rig with emulated I2C sensors and Vive trackers and a trajectory
that sometimes hands the sink NaN, infinite, huge or jumping targets; or the rosbridge sink alone
fed hostile sequences (stamps stalling, jumping, running backwards; bursts). While it runs, this
prober stops it with SIGSTOP for 0.2 to 2.5 s and continues it with SIGCONT, once to three times.
The fake robot (a local rosbridge server in this process) records what it received; the oracle is
:func:`tests.fuzz.probe_safety_guard.violations` (finite, inside the limits, exactly what was sent,
never faster than ``max_speed`` by the send clock, nor by the robot's clock over spans of 0.1 s or
more beyond the transport delays' spread), plus, for ``collect``: exit 0, a complete log, and the
log's /target stream equal to what the robot received.

Run a campaign: ``python -m tests.fuzz.campaign probe_realtime_sessions --inputs 60``.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.fuzz.campaign import Outcome, Probe
from tests.fuzz.probe_safety_guard import TOPIC, server, violations
from tests.helpers import REPO

START_TIMEOUT_S = 60.0


@dataclass
class Session:
    label: str
    mode: str
    seed: int
    duration_s: float
    stalls: list[tuple[float, float]]  # (after s of sending, stopped for s)


def case(seed: int) -> Session:
    rng = random.Random(seed)
    mode = "collect" if rng.random() < 0.6 else "sink"
    duration = rng.uniform(2.5, 4.0)
    stalls = []
    t = rng.uniform(0.3, 1.0)
    for _ in range(rng.randint(1, 3)):
        stop = rng.uniform(0.2, 2.5)
        stalls.append((t, stop))
        t += rng.uniform(0.3, 1.0)
    return Session(f"{mode} seed {seed}", mode, seed, duration, stalls)


def cases(seed: int, n: int) -> Iterator[Session]:
    for k in range(n):
        yield case(seed * 1_000_003 + k)


def _wait_first_message(srv, before: int, proc: subprocess.Popen) -> bool:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if len(srv.received(TOPIC)) > before:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    return False


def check(s: Session) -> Outcome:
    from joint_calib.collect.backends.configs import device_configs
    from joint_calib.collect.log_format import TOPIC_TARGET, read_log
    from joint_calib.rig import load_rig
    from tests.fuzz import probe_safety_guard as guard_probe

    srv = server()
    folder = Path(tempfile.mkdtemp(prefix="rtfuzz-"))
    before = len(srv.received(TOPIC))
    cmd = [sys.executable, "-m", "tests.fuzz.realtime_session", "--port", str(srv.port)]
    cmd += ["--mode", s.mode, "--seed", str(s.seed), "--duration", f"{s.duration_s:.2f}"]
    proc = subprocess.Popen(
        [*cmd, "--out", str(folder)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ | {"PYTHONPATH": str(REPO)},
    )
    try:
        if not _wait_first_message(srv, before, proc):
            out, err = proc.communicate(timeout=30)
            return Outcome("traceback", f"{s.label}: no target reached the robot: {err[-800:]}")
        t0 = time.monotonic()
        for after, stop in s.stalls:
            time.sleep(max(0.0, t0 + after - time.monotonic()))
            if proc.poll() is not None:
                break
            proc.send_signal(signal.SIGSTOP)
            time.sleep(stop)
            proc.send_signal(signal.SIGCONT)
            t0 += stop  # the session's own clock did not see the stop as time to send in
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return Outcome("hang", f"{s.label}: did not finish")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.communicate()
    try:
        time.sleep(0.2)  # the last messages in flight
        received = srv.received(TOPIC)[before:]
        if proc.returncode != 0:
            return Outcome("traceback", f"{s.label}: exit {proc.returncode}: {err[-800:]}")
        sends = json.loads((folder / "sends.json").read_text())
        sent = [(int(row[0]), np.array(row[1:])) for row in sends]
        rig = load_rig(folder / "robot.toml")
        cfg = device_configs(rig).robot
        returned = [q for _, q in sent]
        if s.mode == "collect":
            log = read_log(folder / "session.mcap")
            if not log.recovery.complete:
                return Outcome("silent_wrong", f"{s.label}: the log is not complete")
            returned = list(log.stream(TOPIC_TARGET)["q"]) if TOPIC_TARGET in log.streams else []
        bad = violations(
            received, sent, returned, rig.limits, cfg.max_speed, 1 / cfg.target_rate_hz
        )
        with guard_probe._LOCK:
            SESSIONS["sessions"] += 1
            SESSIONS["messages"] += len(received)
            SESSIONS["stopped_s"] += sum(stop for _, stop in s.stalls)
            for k, v in bad.items():
                SESSIONS[k] += v
        if any(bad.values()):
            return Outcome("silent_wrong", f"{s.label}: {bad}")
        return Outcome("ok", s.label)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


SESSIONS = dict.fromkeys(
    ("sessions", "messages", "stopped_s", "non_finite", "outside", "too_fast", "mismatch"), 0
)


def summary() -> str:
    t = SESSIONS
    return (
        f"real-time sessions: {t['sessions']} sessions stopped {t['stopped_s']:.0f} s in all, "
        f"{t['messages']} targets received by the fake robot; sends of a non-finite target "
        f"{t['non_finite']}, outside the limits {t['outside']}, over-speed {t['too_fast']}; "
        f"received other than sent {t['mismatch']}"
    )


PROBE = Probe(name="real-time sessions", cases=cases, check=check, timeout_s=180.0, summary=summary)
