"""Benchmark of the simulator's sources alone (no log writing): simulated seconds per wall second.

Runs :func:`joint_calib.collect.sim.simulate` (lock-step, SimClock, 1 s blocks, as \
``--speed max``) on the
default rig and on the same rig with every fault and tracker dropouts switched on, and times the
magnetic source, the tracker source and the targets separately.

    python tests/benchmarks/bench_sim.py [--duration 60] [--hour]

Baselines printed beside the figures: real time (1 sim-s per wall-s) and issue #2's budget for
``collect --duration 60 --speed max`` (60 sim-s in 30 s = 2 sim-s per wall-s, log writing included).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from joint_calib.collect.devices import SimClock
from joint_calib.collect.log_format import TargetBatch
from joint_calib.collect.sim import make_sim_devices
from joint_calib.collect.trajectory import make_trajectory
from joint_calib.rig import load_rig, rig_from_dict

START = 1_700_000_000_000_000_000


def _faulty():
    d = load_rig().to_dict()
    d["sim"]["magnetic"]["faults"].update(
        spike_rate_hz=0.2, frozen_rate_hz=0.05, error_value_rate_hz=0.1, drop_probability=0.01
    )
    d["sim"]["trackers"].update(dropout_rate_hz=0.05, jump_deg=3.0)
    return rig_from_dict(d)


def run(rig, duration_s: float, seed: int = 3, block_s: float = 1.0) -> dict[str, float]:
    clock = SimClock(START)
    mag, trk, sink = make_sim_devices(rig, seed, clock, block_s, start_ns=START)
    traj = make_trajectory(rig, seed)
    period = 1e9 / rig.trajectory.target_rate_hz
    spent = {"targets": 0.0, "trackers": 0.0, "magnetic": 0.0}
    counts = {"magnetic": 0, "trackers": 0}
    t_all = time.perf_counter()
    with mag, trk, sink:
        k = 0
        for b in range(int(np.ceil(duration_s / block_s))):
            t0 = time.perf_counter()
            k1 = int(np.ceil((b + 1) * block_s * 1e9 / period - 1e-9))
            tk = START + np.round(np.arange(k, k1) * period).astype(np.int64)
            sink.send(TargetBatch(tk, tk.copy(), traj.targets((tk - START) / 1e9)))
            k = k1
            t1 = time.perf_counter()
            counts["trackers"] += len(trk.read())
            t2 = time.perf_counter()
            counts["magnetic"] += len(mag.read())
            t3 = time.perf_counter()
            spent["targets"] += t1 - t0
            spent["trackers"] += t2 - t1
            spent["magnetic"] += t3 - t2
    wall = time.perf_counter() - t_all
    return {
        "wall_s": wall,
        "sim_per_wall": duration_s / wall,
        **{f"{k}_s": v for k, v in spent.items()},
        **counts,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run")
    ap.add_argument("--hour", action="store_true", help="also run one simulated hour (default rig)")
    args = ap.parse_args()
    cases = [("default rig", load_rig(), args.duration), ("faulty rig", _faulty(), args.duration)]
    if args.hour:
        cases.append(("default rig, 1 h", load_rig(), 3600.0))
    print(
        "baseline: real time = 1.0 sim-s/wall-s; issue #2 budget for 60 s at --speed max = 2.0 "
        "sim-s/wall-s (writing included)"
    )
    for name, rig, dur in cases:
        r = run(rig, dur)
        print(
            f"{name:18s} {dur:7.0f} sim-s in {r['wall_s']:6.2f} wall-s = {r['sim_per_wall']:7.1f} "
            f"sim-s/wall-s (targets {r['targets_s']:.2f} s, trackers {r['trackers_s']:.2f} s, "
            f"magnetic {r['magnetic_s']:.2f} s; {r['magnetic']} readings, {r['trackers']} polls)"
        )


if __name__ == "__main__":
    main()
