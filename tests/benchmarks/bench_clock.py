"""Benchmark: how well calibrate's clock offset and its stated uncertainty hold on short logs.

Records ``--logs`` simulated logs of each ``--seconds`` (default rig, seeds 1..N, cached under
/tmp/jc-bench by bench_align's ``log_path``), estimates the tracker → magnetic offset of each as
calibrate does, and prints against the simulator's injected offset: the RMS error, the median
stated uncertainty and the RMS of error / uncertainty (1 when the uncertainty is honest; above 1
it understates).

    python tests/benchmarks/bench_clock.py                       # 16 logs of 12 s and of 40 s
    python tests/benchmarks/bench_clock.py --seconds 20 --logs 8
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, nargs="+", default=[12.0, 40.0])
    ap.add_argument("--logs", type=int, default=16)
    args = ap.parse_args()

    from joint_calib.calibrate.clock import estimate_clock_offset
    from joint_calib.calibrate.logs import load_log_data
    from tests.benchmarks.bench_align import log_path

    print("| log length | logs | RMS error | median ± | RMS error/± | max abs error/± |")
    print("|---|---|---|---|---|---|")
    for seconds in args.seconds:
        err, sigma = [], []
        for seed in range(1, args.logs + 1):
            data = load_log_data(log_path(seconds / 60, seed))
            truth = data.log.meta_json("sim_truth")["tracker_to_magnetic_offset_ns"]
            gt = data.truth
            est = estimate_clock_offset(
                gt.t_ns[gt.valid], gt.quat[gt.valid], data.mag_t_ns, data.field_mT, data.flags.ok
            )
            err.append((est.offset_ns - truth) / 1e6)
            sigma.append(est.uncertainty_ns / 1e6)
        e, s = np.array(err), np.array(sigma)
        z = e / s
        print(
            f"| {seconds:g} s | {len(e)} | {np.sqrt(np.mean(e**2)):.2f} ms | "
            f"{np.median(s):.2f} ms | {np.sqrt(np.mean(z**2)):.2f} | {np.abs(z).max():.1f} |"
        )


if __name__ == "__main__":
    main()
