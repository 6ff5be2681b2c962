"""One real-time session against the hardware fakes, as a process of its own (for stalls).

``python -m tests.fuzz.realtime_session --port P --mode collect|sink --seed S --duration D
--out FOLDER`` runs, in this process:

* ``collect``: ``joint-calib collect`` on the example robot rig in real time, its I2C sensors and
  Vive trackers emulated at their seams (:class:`tests.fakes.robot_plant.RobotPlant`), its targets
  sent through the real rosbridge sink to the fake robot at ``--port``; the trajectory is wrapped
  so that some targets are NaN, infinite, huge or a jump away (a bug upstream of the sink);
* ``sink``: the real rosbridge sink alone, fed a hostile sequence (non-finite and far targets,
  stamps stalling, jumping or running backwards, bursts) on the wall clock.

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


def run_collect(port: int, seed: int, duration: float, out: Path) -> int:
    import pytest

    from joint_calib.cli import main
    from joint_calib.collect import recorder
    from joint_calib.rig import load_rig
    from tests.fakes.robot_plant import RobotPlant, write_rig

    rig_path = write_rig(_robot_rig(port), out / "robot.toml")
    # the joint's targets go to the fake robot in the prober; here they move nothing
    robot = SimpleNamespace(on_publish=lambda *a: None)
    plant = RobotPlant(load_rig(rig_path), robot)  # type: ignore[arg-type]
    mp = pytest.MonkeyPatch()
    plant.install(mp)
    make = recorder.make_trajectory
    mp.setattr(recorder, "make_trajectory", lambda rig, s: _HostileTrajectory(make(rig, s), seed))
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--mode", choices=["collect", "sink"], required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    random.seed(a.seed)
    sends: list[list[float]] = []
    _record_sends(sends)
    run = run_collect if a.mode == "collect" else run_sink
    try:
        code = run(a.port, a.seed, a.duration, a.out)
    finally:
        (a.out / "sends.json").write_text(json.dumps(sends))
    return code


if __name__ == "__main__":
    raise SystemExit(main())
