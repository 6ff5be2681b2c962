"""Motion as the robot receives it: a fake robot in its own process, measured on its own clock.

The robot's end of the wire (:func:`tests.fakes.rosbridge_server._robot_process`: a rosbridge
server that records each target with its monotonic receive time and serves, latched, the robot's
joint state) runs in a process of its own, so this prober can freeze it with SIGSTOP (TCP stays
up, the sender's socket fills) and let it go with SIGCONT. The sender is a real-time session in a
process of its own too (:mod:`tests.fuzz.realtime_session`): the rosbridge sink on the rig's
trajectory, or a whole ``joint-calib collect``.

Probes: link stalls of 0.3, 0.5, 1 and 2 s; three ``collect`` sessions back to back on one robot;
bursts of 200 targets (one batch, then 200 sends in a tight loop); wall-clock steps of +1 h and
-1 h in the sending process. The oracle, at the receiver: over every span of at least
:data:`WINDOW_S` of its receive clock, no joint moves faster than the rig's speed bound plus
:data:`JITTER` (delivery jitter); sessions end on time by monotonic time (the log's own span),
stopped by their duration.

``python -m tests.fuzz.probe_realtime_receiver`` prints the table (``--quick``: one short probe of
each kind, what CI runs through ``tests/fuzz/test_fuzz_safety.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tests.helpers import REPO

WINDOW_S = 0.1
"""The shortest span of the receive clock the speed is judged over."""
JITTER = 1.1
"""The speed bound may look exceeded by this factor through delivery jitter alone."""
LONG_WINDOW_S = 0.25
"""Spans this long are judged apart too: a burst shows there, a receiver's scheduling hiccup of a
few tens of ms (a loaded machine) hardly does."""
LONGEST_S = 3.0
"""Spans up to this long are judged (longer ones only average the shorter ones)."""
START_TIMEOUT_S = 90.0

ENV = os.environ | {"PYTHONPATH": str(REPO)}


@dataclass
class Result:
    probe: str
    inputs: str
    targets: int = 0
    windows: int = 0
    windows_over: int = 0
    worst: float = 0.0  # the fastest span's speed / the bound
    over_long: int = 0  # spans of LONG_WINDOW_S or more over the bound x JITTER
    most_in_40ms: int = 0  # the most targets received within any 40 ms (a burst)
    sessions_on_time: str = ""
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems and self.windows_over == 0


class Robot:
    """The fake robot's process."""

    def __init__(self, folder: Path, extra: list[str] | None = None):
        from tests.fakes.rosbridge_server import free_port

        self.port = free_port()
        self.out = folder / "robot.json"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.fakes.rosbridge_server", "--port", str(self.port)]
            + ["--out", str(self.out), *(extra or [])],
            cwd=REPO,
            env=ENV,
            stdout=subprocess.PIPE,
            text=True,
        )
        line = self._line(START_TIMEOUT_S)
        if not line.startswith("ready"):
            raise RuntimeError(f"the fake robot did not start: {line!r}")

    def _line(self, timeout: float) -> str:
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        return self.proc.stdout.readline() if ready else ""

    def stall(self, seconds: float) -> None:
        self.proc.send_signal(signal.SIGSTOP)
        time.sleep(seconds)
        self.proc.send_signal(signal.SIGCONT)

    def stop(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGCONT)
        self.proc.terminate()
        self.proc.wait(60)
        return json.loads(self.out.read_text())


def session(port: int, folder: Path, mode: str, duration: float, *extra: str) -> subprocess.Popen:
    folder.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        [sys.executable, "-m", "tests.fuzz.realtime_session", "--port", str(port)]
        + ["--mode", mode, "--duration", str(duration), "--out", str(folder), *extra],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def speed_windows(
    targets: list[list[float]], bound: float, window_s: float = WINDOW_S
) -> tuple[int, int, float]:
    """(spans judged, spans over ``bound × JITTER``, fastest span / bound) over every pair of
    received targets between ``window_s`` and :data:`LONGEST_S` apart on the receive clock."""
    if len(targets) < 2:
        return 0, 0, 0.0
    a = np.array(targets, float)
    order = np.argsort(a[:, 0], kind="stable")
    t, q = a[order, 0] / 1e9, a[order, 3:6]
    n = over = 0
    worst = 0.0
    for i in range(len(t)):
        lo = int(np.searchsorted(t, t[i] + window_s))
        hi = int(np.searchsorted(t, t[i] + LONGEST_S, side="right"))
        if lo >= hi:
            continue
        speed = np.abs(q[lo:hi] - q[i]).max(axis=1) / (t[lo:hi] - t[i])
        n += hi - lo
        over += int(np.sum(speed > bound * JITTER))
        worst = max(worst, float(speed.max()) / bound)
    return n, over, worst


def _started(proc: subprocess.Popen, folder: Path, timeout: float = START_TIMEOUT_S) -> bool:
    """Wait for the session's rig file (written right before it connects) and a little more."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (folder / "robot.toml").exists():
            time.sleep(3.0)  # connected and sending by then, even on a loaded machine
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[int | None, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        return None, out, err
    return proc.returncode, out, err


def _bound() -> float:
    from joint_calib.collect.backends.configs import guard_max_speed
    from joint_calib.rig import load_rig

    from .realtime_session import I2C_RIG

    return guard_max_speed(load_rig(I2C_RIG))


def _log_span(path: Path) -> tuple[float, str, list[str]]:
    """(session span by the log's clock, why it stopped, its events)."""
    from joint_calib.collect.log_format import TOPIC_EVENTS, read_log

    ev = read_log(path).stream(TOPIC_EVENTS)
    msgs, t = list(ev["message"]), ev.log_time_ns
    start = next(i for i, m in enumerate(msgs) if m.startswith("session started"))
    stop = next(i for i, m in enumerate(msgs) if m.startswith("session stopped"))
    return (int(t[stop]) - int(t[start])) / 1e9, msgs[stop], msgs


def probe_stall(stall_s: float, duration: float = 6.0, seed: int = 1) -> Result:
    what = f"link stall {stall_s:g} s" if stall_s else "no stall (the machine's own jitter)"
    res = Result(what, f"sink on the rig's trajectory {duration:g} s")
    folder = Path(tempfile.mkdtemp(prefix="rx-stall-"))
    robot = Robot(folder)
    try:
        proc = session(robot.port, folder / "s", "smooth", duration, "--seed", str(seed))
        if not _started(proc, folder / "s"):
            res.problems.append(f"the session did not start: {_finish(proc, 30)[2][-400:]}")
            return res
        if stall_s:
            robot.stall(stall_s)
        code, _, err = _finish(proc, duration + 60)
        if code != 0:
            res.problems.append(f"exit {code}: {err[-400:]}")
        sink = json.loads((folder / "s" / "sink.json").read_text())
        res.inputs += f"; {sink['stall_drops']} targets dropped in {sink['stalls']} stalls"
    finally:
        rec = robot.stop()
        shutil.rmtree(folder, ignore_errors=True)
    _judge(res, rec["targets"])
    return res


def probe_burst(burst: int = 200, duration: float = 5.0, seed: int = 2) -> Result:
    res = Result(f"bursts of {burst}", f"a batch of {burst} and {burst} sends every 1.5 s")
    folder = Path(tempfile.mkdtemp(prefix="rx-burst-"))
    robot = Robot(folder)
    try:
        proc = session(
            robot.port, folder / "s", "smooth", duration, "--seed", str(seed), "--burst", str(burst)
        )
        code, _, err = _finish(proc, duration + 90)
        if code != 0:
            res.problems.append(f"exit {code}: {err[-400:]}")
    finally:
        rec = robot.stop()
        shutil.rmtree(folder, ignore_errors=True)
    _judge(res, rec["targets"])
    return res


def probe_sessions(n: int = 3, duration: float = 3.0) -> Result:
    res = Result(f"{n} collect sessions back to back", f"{duration:g} s each, one robot")
    folder = Path(tempfile.mkdtemp(prefix="rx-sessions-"))
    robot = Robot(folder)
    spans = []
    try:
        for k in range(n):
            sub = folder / f"s{k}"
            proc = session(robot.port, sub, "collect", duration, "--seed", str(10 + k), "--plain")
            code, _, err = _finish(proc, duration + 120)
            if code != 0:
                res.problems.append(f"session {k}: exit {code}: {err[-400:]}")
                continue
            span, why, _ = _log_span(sub / "session.mcap")
            spans.append(span)
            if why != "session stopped (duration)" or abs(span - duration) > 0.1:
                res.problems.append(f"session {k}: {span:.2f} s, {why}")
    finally:
        rec = robot.stop()
        shutil.rmtree(folder, ignore_errors=True)
    res.sessions_on_time = ", ".join(f"{s:.2f}" for s in spans) + " s"
    _judge(res, rec["targets"])
    return res


def probe_clock_step(step_s: float, duration: float = 4.0, at_s: float = 1.5) -> Result:
    res = Result(f"wall clock {step_s:+g} s", f"collect {duration:g} s, stepped {at_s:g} s in")
    folder = Path(tempfile.mkdtemp(prefix="rx-clock-"))
    robot = Robot(folder)
    try:
        sub = folder / "s"
        proc = session(
            robot.port,
            sub,
            "collect",
            duration,
            "--plain",
            "--clock-step",
            str(step_s),
            "--step-at",
            str(at_s),
        )
        code, _, err = _finish(proc, duration + 120)
        if code is None:
            res.problems.append("the session never ended")
        elif code != 0:
            res.problems.append(f"exit {code}: {err[-400:]}")
        else:
            span, why, msgs = _log_span(sub / "session.mcap")
            res.sessions_on_time = f"{span:.2f} s, {why}"
            if why != "session stopped (duration)" or abs(span - duration) > 0.1:
                res.problems.append(f"{span:.2f} s, {why}")
            if not any("wall clock stepped" in m for m in msgs):
                res.problems.append("no event for the step")
    finally:
        rec = robot.stop()
        shutil.rmtree(folder, ignore_errors=True)
    _judge(res, rec["targets"])
    return res


def _judge(res: Result, targets: list[list[float]]) -> None:
    res.targets = len(targets)
    res.windows, res.windows_over, res.worst = speed_windows(targets, _bound())
    res.over_long = speed_windows(targets, _bound(), LONG_WINDOW_S)[1]
    if targets:
        t = np.sort(np.array([row[0] for row in targets], float)) / 1e9
        res.most_in_40ms = int((np.searchsorted(t, t + 0.04) - np.arange(len(t))).max())
    if not targets:
        res.problems.append("no target reached the robot")


def run(quick: bool = False) -> list[Result]:
    if quick:
        probes = [lambda: probe_stall(0.5, 4.0), lambda: probe_clock_step(-3600.0, 3.0)]
    else:
        probes = [lambda s=s: probe_stall(s) for s in (0.0, 0.3, 0.5, 1.0, 2.0)]
        probes += [probe_sessions, probe_burst]
        probes += [lambda: probe_clock_step(3600.0), lambda: probe_clock_step(-3600.0)]
    results = []
    for p in probes:
        r = p()
        print(table_row(r), flush=True)
        results.append(r)
    return results


def table_row(r: Result) -> str:
    return (
        f"| {r.probe} | {r.inputs} | {r.targets} | {r.most_in_40ms} | {r.windows} | "
        f"{r.windows_over} | {r.worst:.2f} | {r.over_long} | {r.sessions_on_time or '-'} | "
        f"{'; '.join(r.problems) or 'ok'} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    print(
        "| probe | inputs | targets received | most in 40 ms | spans >= 0.1 s | over bound x1.1 "
        "| fastest / bound | spans >= 0.25 s over | sessions (log span) | problems |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    results = run(a.quick)
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
