"""Benchmark of ``joint-calib import``: recorded seconds imported per wall second.

Builds a ROS 1 bag (rosbags' writer) and a robot-style text log of the same session length —
MagneticSensor at 100 Hz (4 sensors, plus a second joint's readings to filter out), JointState
targets and ground truth at 50 Hz, two tracker poses on /tf at ~90 Hz — then times the import of
each (reading, converting and writing the MCAP log).

    python tests/benchmarks/bench_import.py [--minutes 5]

Baseline printed beside the figures: real time (the robot records 1 s per second); a lab's month
of bags should import in minutes, so anything far above real time is enough.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from joint_calib.collect.importers import import_source  # noqa: E402
from tests.test_import_rosbag import make_truth, write_bag  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=5.0)
    args = ap.parse_args()
    seconds = args.minutes * 60
    n = int(seconds * 100)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        truth = make_truth(n=n, seed=0)
        t0 = time.perf_counter()
        bag = write_bag(d / "s.bag", truth, ros=1, poses="tf")
        print(
            f"built a {seconds:.0f} s ROS 1 bag ({bag.stat().st_size / 1e6:.1f} MB) in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        t0 = time.perf_counter()
        import_source(bag, d / "bag.mcap", joint_id=0)
        wall = time.perf_counter() - t0
        print(
            f"ROS 1 bag:  {seconds / wall:8.1f} recorded s per wall s ({wall:.2f} s) "
            "  baseline: 1.0 (real time)"
        )

        rng = np.random.default_rng(0)
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        rows = np.c_[np.arange(n) * 0.01, q, np.zeros((n, 3)), truth.field.reshape(n, -1)]
        text = d / "data.log"
        header = "time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * 4)
        np.savetxt(text, rows, header=header, comments="", fmt="%.9g")
        os.utime(text)
        t0 = time.perf_counter()
        import_source(text, d / "text.mcap")
        wall = time.perf_counter() - t0
        print(
            f"text log:   {seconds / wall:8.1f} recorded s per wall s ({wall:.2f} s) "
            "  baseline: 1.0 (real time)"
        )


if __name__ == "__main__":
    main()
