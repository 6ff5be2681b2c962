"""Figures of the legacy preset and of its text logs imported as a user's real log.

``python tools/legacy_text_figures.py [--minutes 10] [--seed 1] [--fuzz 300]`` simulates the
``sim-roboy-legacy`` rig, prints the host-side delivery figures of its magnetic readings, writes
the session as the robot's text log in both header styles (and the training style with its
header glued to the first row), imports each with ``joint-calib import`` and no mapping, and
prints what came back against what was written: duration, wraps and the modulus chosen, the
largest step (a wrong modulus invents a gap at every wrap), readings against rows. Beside each
duration it prints the one the next-power-of-two guess (2^30) would have given. ``--fuzz N``
also runs the text-import fuzz campaign on N inputs and prints its table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.fuzz, run from anywhere


def delivery(t_ns: np.ndarray, true_ns: np.ndarray) -> dict[str, float]:
    """Host-side figures: new readings (a repeat carries an earlier conversion again)."""
    new = np.concatenate([[True], np.diff(true_ns) > 0])
    d = np.diff(t_ns[new]) / 1e6
    span = (t_ns[-1] - t_ns[0]) / 1e9
    return {
        "messages_per_s": len(t_ns) / span,
        "new_readings_per_s": int(new.sum()) / span,
        "period_mean_ms": float(d.mean()),
        "period_std_ms": float(d.std()),
        "period_p5_p95_ms": (float(np.percentile(d, 5)), float(np.percentile(d, 95))),
        "max_gap_ms": float(d.max()),
        "repeats_percent": 100 * (1 - float(new.mean())),
        "burst_percent": 100 * float(np.mean(np.diff(t_ns) < 1e6)),
        "latency_ms_median": float(np.median((t_ns - true_ns) / 1e6)),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--fuzz", type=int, default=0, help="text-import fuzz inputs (0: none)")
    args = parser.parse_args()

    from joint_calib.collect.importers import import_source
    from joint_calib.collect.log_format import read_log
    from joint_calib.collect.sim import simulate
    from joint_calib.collect.text_log import relative_poses, write_text_log
    from joint_calib.rig import load_rig

    rig = load_rig("sim-roboy-legacy")
    run = simulate(rig, args.seed, 60.0 * args.minutes)
    mag = run.magnetic
    print(f"sim-roboy-legacy, {args.minutes:g} simulated minutes, seed {args.seed}")
    fig = delivery(mag.log_time_ns, mag.truth.true_time_ns)
    print("delivery (host side): " + ", ".join(f"{k} {_fmt(v)}" for k, v in fig.items()))
    print(
        "  reference, Roboy's 2018 text logs: about 33 new readings/s, period std about 17 ms "
        "(5-95 %: 8-70 ms), gaps up to about 110 ms"
    )
    quat, pos, valid = relative_poses(run.trackers)
    rows = [
        "| text log | rows | magnetic rows | imported readings | duration truth s | imported s "
        "| error % | with 2^30 s (error %) | wraps truth / imported | modulus | largest step "
        "truth / imported ms | clock offset known |",
        "|" + "---|" * 12,
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for style, glued in (("rviz", False), ("training", False), ("training", True)):
            name = f"{style}{' (header glued)' if glued else ''}"
            path = Path(tmp) / f"{style}{'-glued' if glued else ''}.log"
            truth = write_text_log(
                mag, run.trackers.log_time_ns, quat, pos, valid, path, style=style,
                glue_header=glued, seed=args.seed,
            )  # fmt: skip
            out = Path(tmp) / "imported.mcap"
            import_source(path, out, force=True)
            log = read_log(out)
            t = log.stream("/magnetic").log_time_ns
            meta = log.metadata["import"]
            details = json.loads(meta["json"])["details"]
            dur = (t[-1] - t[0]) / 1e9
            naive = truth.duration_s + truth.wraps * (2**30 - 10**9) / 1e9
            rows.append(
                f"| {name} | {len(truth.row_time_ns)} | {int(truth.magnetic_row.sum())} | {len(t)} "
                f"| {truth.duration_s:.3f} | {dur:.3f} "
                f"| {100 * (dur / truth.duration_s - 1):+.4f} "
                f"| {naive:.3f} ({100 * (naive / truth.duration_s - 1):+.2f}) "
                f"| {truth.wraps} / {details['time_wraps']} "
                f"| {json.loads(meta['time_wrap'])['modulus']:.0e} "
                f"| {np.diff(truth.magnetic_time_ns).max() / 1e6:.3f} / "
                f"{np.diff(t).max() / 1e6:.3f} "
                f"| {meta.get('clock_offset_known_ns')} |"
            )
    print("\n".join(rows))
    if args.fuzz:
        from tests.fuzz.campaign import run_probe, table
        from tests.fuzz.probe_text_import import PROBE

        print(table([run_probe(PROBE, args.fuzz, args.seed)]))
    return 0


def _fmt(v: object) -> str:
    if isinstance(v, tuple):
        return "-".join(f"{x:.1f}" for x in v)
    return f"{v:.2f}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    raise SystemExit(main())
