"""One real-time session against the hardware fakes, as a process of its own (for stalls).

``python -m tests.fuzz.realtime_session --port P --mode collect|sink --seed S --duration D
--out FOLDER`` runs, in this process:

* ``collect``: ``joint-calib collect`` on the example robot rig in real time, its I2C sensors and
  Vive trackers emulated at their seams (:class:`tests.fakes.robot_plant.RobotPlant`), its targets
  sent through the real rosbridge sink to the fake robot at ``--port``; the trajectory is wrapped
  so that some targets are NaN, infinite, huge or a jump away (a bug upstream of the sink);
* ``sink``: the real rosbridge sink alone, fed a hostile sequence (non-finite and far targets,
  stamps stalling, jumping or running backwards, bursts) on the wall clock;
* ``smooth``: the real rosbridge sink fed the rig's own trajectory on schedule, with a burst of
  ``--burst`` targets every ``--burst-every`` s (one batch of them, then as many single sends in
  a tight loop).

``--plain`` gives ``collect`` the rig's trajectory as it is; ``--clock-step S --step-at T`` steps
this process's wall clock (``time.time``/``time.time_ns``) by S seconds T seconds in.

The prober stops and continues this process (SIGSTOP/SIGCONT) at random while it runs. At the end
``sends.json`` in ``--out`` lists each send as the guard saw it: ``[send clock ns, q0, q1, q2]``.
"""

from __future__ import annotations

import argparse
import json
import random
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

I2C_RIG = "joint_calib/rigs/robot-shoulder-left.toml"
TOPIC = "/roboy/middleware/JointTarget"


def _robot_rig(port: int) -> dict[str, Any]:
    """The example robot rig pointed at the fake robot, patient with a loaded machine."""
    from tests.fakes.robot_plant import hardware_rig_dict

    d = hardware_rig_dict(I2C_RIG, SimpleNamespace(host="127.0.0.1", port=port))
    d["robot"]["rosbridge"]["connect_timeout_s"] = 30.0
    return d


def _record_sends(log: list[list[float]]) -> None:
    """Log every send the guard lets out, with the send-clock time it bounded it by."""
    from joint_calib.collect.backends.safety import TargetGuard

    step = TargetGuard.step

    def logged(self: TargetGuard, t_ns: int, q: Any, now_ns: int | None = None) -> Any:
        now = self.clock() if now_ns is None else now_ns
        out, events = step(self, t_ns, q, now)
        if out is not None:
            log.append([now, *map(float, out)])
        return out, events

    TargetGuard.step = logged  # type: ignore[method-assign]


class _HostileTrajectory:
    """The rig's trajectory with some targets broken, as a bug upstream of the sink would."""

    def __init__(self, inner: Any, seed: int):
        self.inner, self.rng = inner, np.random.default_rng(seed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def targets(self, t_s: np.ndarray) -> np.ndarray:
        q = np.array(self.inner.targets(t_s), float)
        for i in range(len(q)):
            r = self.rng.random()
            if r < 0.04:
                q[i, self.rng.integers(3)] = self.rng.choice([np.nan, np.inf, -np.inf, 1e300])
            elif r < 0.06:
                q[i] += self.rng.choice([-1.0, 1.0])  # a jump, maybe out of the limits
        return q


_ARMED: list[float] = []  # the monotonic time the session started (the step counts from it)


def step_wall_clock(step_s: float, at_s: float) -> None:
    """``at_s`` seconds (monotonic) into the session, this process's wall clock steps by
    ``step_s``: ``time.time`` and ``time.time_ns`` read that much more from then on."""
    wall_ns = time.time_ns
    offset_ns = int(step_s * 1e9)

    def stepped_ns() -> int:
        stepped = bool(_ARMED) and time.monotonic() - _ARMED[0] >= at_s
        return wall_ns() + (offset_ns if stepped else 0)

    time.time_ns = stepped_ns  # type: ignore[assignment]
    time.time = lambda: stepped_ns() / 1e9  # type: ignore[assignment]


def _arm_at_session_start(mp: Any) -> None:
    from joint_calib.collect import recorder

    write_metadata = recorder.Recorder._write_metadata

    def armed(self: Any, *args: Any) -> None:
        _ARMED.append(time.monotonic())
        write_metadata(self, *args)

    mp.setattr(recorder.Recorder, "_write_metadata", armed)


def run_collect(port: int, seed: int, duration: float, out: Path, plain: bool = False) -> int:
    import pytest

    from joint_calib.cli import main
    from joint_calib.collect import recorder
    from joint_calib.rig import load_rig
    from tests.fakes.robot_plant import RobotPlant, write_rig

    rig_path = write_rig(_robot_rig(port), out / "robot.toml")
    # the joint's targets go to the fake robot in the prober; here they move nothing
    robot = SimpleNamespace(on_publish=lambda *a: None, latch=lambda *a: 0)
    plant = RobotPlant(load_rig(rig_path), robot)  # type: ignore[arg-type]
    mp = pytest.MonkeyPatch()
    plant.install(mp)
    _arm_at_session_start(mp)
    make = recorder.make_trajectory
    if not plain:
        mp.setattr(
            recorder, "make_trajectory", lambda rig, s: _HostileTrajectory(make(rig, s), seed)
        )
    args = ["collect", "--rig", str(rig_path), "--duration", str(duration), "--seed", str(seed)]
    try:
        main([*args, "-o", str(out / "session.mcap"), "--quiet"])
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def run_sink(port: int, seed: int, duration: float, out: Path) -> int:
    from joint_calib.collect.backends.configs import device_configs
    from joint_calib.collect.backends.rosbridge import RosbridgeRobotSink
    from joint_calib.collect.devices import WallClock
    from joint_calib.collect.log_format import TargetBatch
    from joint_calib.rig import load_rig
    from tests.fakes.robot_plant import write_rig
    from tests.fuzz.probe_safety_guard import case

    rig = load_rig(write_rig(_robot_rig(port), out / "robot.toml"))
    sink = RosbridgeRobotSink(device_configs(rig).robot, WallClock())
    sink.connect()
    end = time.monotonic() + duration
    k = 0
    try:
        while time.monotonic() < end:
            for s in case(seed * 7919 + k, max_pause_s=0.5).sends:
                if time.monotonic() >= end:
                    break
                time.sleep(s.sleep_s)
                t = np.full(len(s.q), s.stamp_ns, np.int64)
                sink.send(TargetBatch(t, t.copy(), np.array(s.q, float)))
            k += 1
    finally:
        sink.disconnect()
    return 0


def run_smooth(
    port: int, seed: int, duration: float, out: Path, burst: int = 0, burst_every: float = 1.0
) -> int:
    from joint_calib.collect.backends.configs import device_configs
    from joint_calib.collect.backends.rosbridge import RosbridgeRobotSink
    from joint_calib.collect.backends.ticker import SteadyWallClock
    from joint_calib.collect.log_format import TargetBatch
    from joint_calib.collect.trajectory import make_trajectory
    from joint_calib.rig import load_rig
    from tests.fakes.robot_plant import write_rig

    rig = load_rig(write_rig(_robot_rig(port), out / "robot.toml"))
    clock = SteadyWallClock()
    sink = RosbridgeRobotSink(device_configs(rig).robot, clock)
    sink.connect()
    traj = make_trajectory(rig, seed)
    if sink.start_q is not None:  # as the recorder does: start where the joint is
        traj.start_at(sink.start_q)
    period = 1.0 / rig.trajectory.target_rate_hz
    t0 = time.monotonic()
    k = 0
    next_burst = burst_every
    try:
        while (elapsed := time.monotonic() - t0) < duration:
            due = t0 + k * period
            time.sleep(max(0.0, due - time.monotonic()))
            t = np.array([clock.now_ns()], np.int64)
            sink.send(TargetBatch(t, t.copy(), traj.targets(np.array([k * period]))))
            if burst and elapsed >= next_burst:
                next_burst += burst_every
                ts = np.arange(k, k + burst) * period
                tt = clock.now_ns() + np.arange(burst, dtype=np.int64)
                qs = traj.targets(ts)
                sink.send(TargetBatch(tt, tt.copy(), qs))  # one batch
                for i in range(burst):  # and one at a time, as fast as the loop goes
                    sink.send(TargetBatch(tt[i : i + 1], tt[i : i + 1], qs[i : i + 1]))
            k += 1
    finally:
        sink.disconnect()
    (out / "sink.json").write_text(
        json.dumps({"stalls": sink.stalls, "stall_drops": sink.stall_drops, "sent": sink.sent})
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--mode", choices=["collect", "sink", "smooth"], required=True)
    ap.add_argument("--plain", action="store_true")
    ap.add_argument("--burst", type=int, default=0)
    ap.add_argument("--burst-every", type=float, default=1.0)
    ap.add_argument("--clock-step", type=float, default=0.0)
    ap.add_argument("--step-at", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    random.seed(a.seed)
    sends: list[list[float]] = []
    _record_sends(sends)
    if a.clock_step:
        step_wall_clock(a.clock_step, a.step_at)
    try:
        if a.mode == "collect":
            code = run_collect(a.port, a.seed, a.duration, a.out, a.plain)
        elif a.mode == "smooth":
            code = run_smooth(a.port, a.seed, a.duration, a.out, a.burst, a.burst_every)
        else:
            code = run_sink(a.port, a.seed, a.duration, a.out)
    finally:
        (a.out / "sends.json").write_text(json.dumps(sends))
    return code


if __name__ == "__main__":
    raise SystemExit(main())
