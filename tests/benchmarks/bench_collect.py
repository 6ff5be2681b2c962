"""Benchmark of `joint-calib collect`: simulated seconds per wall second (--speed max) and the
recorder's sustained message rate in real time.

Run: python tests/benchmarks/bench_collect.py [--duration 60] [--realtime-s 10]

Baselines printed beside the figures: the 30 s budget that issue #2 sets for 60 simulated seconds,
and the message rate the default rig needs in real time.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from joint_calib.collect.recorder import record
from joint_calib.rig import load_rig


def _rig_at(rate_mag: float, rate_trk: float, rate_tgt: float):
    rig = load_rig()
    return rig.model_copy(
        update={
            "magnetic": rig.magnetic.model_copy(update={"rate_hz": rate_mag}),
            "trackers": rig.trackers.model_copy(update={"rate_hz": rate_trk}),
            "trajectory": rig.trajectory.model_copy(update={"target_rate_hz": rate_tgt}),
        }
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--duration", type=float, default=60.0, help="simulated seconds for --speed max"
    )
    ap.add_argument(
        "--realtime-s", type=float, default=10.0, help="wall seconds for the real-time run"
    )
    ap.add_argument(
        "--rate-scale",
        type=float,
        default=8.0,
        help="real-time run: multiply the default rates by this",
    )
    args = ap.parse_args()
    rig = load_rig()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "max.mcap"
        t0 = time.perf_counter()
        res = record(rig, out, duration_s=args.duration, seed=3, speed="max")
        wall = time.perf_counter() - t0
        msgs = sum(res.message_counts.values())
        print(
            f"--speed max: {args.duration:.0f} simulated s in {wall:.2f} s wall = "
            f"{args.duration / wall:.1f} simulated s per wall s; {msgs / wall:,.0f} messages/s "
            "written (baseline: issue #2 budget is 60 s in < 30 s = 2 simulated s per wall s)"
        )

        s = args.rate_scale
        fast = _rig_at(65 * s, 90 * s, 50 * s)
        out = Path(tmp) / "rt.mcap"
        t0 = time.perf_counter()
        res = record(fast, out, duration_s=args.realtime_s, seed=3, speed="realtime")
        wall = time.perf_counter() - t0
        msgs = sum(res.message_counts.values())
        expected = (
            65 * s * 2 + 90 * s * 5 + 50 * s
        ) * args.realtime_s  # mag+truth, 4 tracker + truth, targets
        need = 65 * 2 + 90 * 5 + 50
        print(
            f"real time at {s:g}x the default rates: {msgs:,} messages in {wall:.2f} s wall = "
            f"{msgs / wall:,.0f} messages/s sustained, {100 * msgs / expected:.1f} % of the "
            f"{expected:,.0f} expected (baseline: the default rig needs {need} messages/s)"
        )


if __name__ == "__main__":
    main()
