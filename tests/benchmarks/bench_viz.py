"""How long `joint-calib viz LOG --save OUT.rrd` takes on a 1-hour simulated log, beside the \
baseline.

Prints, for the same log:

* reading the log (``joint_calib.collect.log_format.read_log``: the floor; viz needs every \
message decoded),
* building the review (all streams through ``rr.send_columns``) and saving it,
* the whole command end to end (a fresh process, as a user runs it),
* plain ``rerun mcap convert`` (Rerun's own MCAP → RRD converter: generic decoding, no layout).

The log is generated once with the recorder at ``--speed max`` and cached at
``/tmp/jc-bench/sim-1h.mcap`` (shared with the calibrate benchmark; reused when present).

    python tests/benchmarks/bench_viz.py [--duration 3600] [--log PATH]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BENCH_DIR = Path("/tmp/jc-bench")


def ensure_log(path: Path, duration_s: float) -> Path:
    if path.exists():
        return path
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    print(f"generating a {duration_s:.0f} s simulated log at {path} (once) …", flush=True)
    t0 = time.perf_counter()
    record(load_rig(), tmp, duration_s=duration_s, seed=1, speed="max", force=True)
    if not path.exists():  # another benchmark may have written it meanwhile; keep theirs
        os.replace(tmp, path)
    else:
        tmp.unlink(missing_ok=True)
    print(f"  generated in {time.perf_counter() - t0:.1f} s", flush=True)
    return path


def rerun_exe() -> str:
    return shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--duration", type=float, default=3600.0, help="log length to generate, s")
    ap.add_argument("--log", type=Path, default=None, help="use this log instead of the cached one")
    args = ap.parse_args()
    log_path = args.log or ensure_log(
        BENCH_DIR / ("sim-1h.mcap" if args.duration == 3600 else f"sim-{args.duration:.0f}s.mcap"),
        args.duration,
    )

    from joint_calib.collect.log_format import read_log
    from joint_calib.viz.review import build_review, save_review

    out_dir = Path(tempfile.mkdtemp(prefix="bench-viz-"))
    try:
        t0 = time.perf_counter()
        log = read_log(log_path)
        t_read = time.perf_counter() - t0
        messages = sum(len(s) for s in log.streams.values())

        # The rerun part alone, on the log already in memory: every stream through send_columns,
        # then the file written (flush + footer).
        t0 = time.perf_counter()
        review = build_review(log)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = save_review(review, out_dir / "viz.rrd")
        t_save = time.perf_counter() - t0
        rows = sum(review.rows.values())
        size_viz = out.stat().st_size
        del review, log

        t0 = time.perf_counter()
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "joint_calib",
                "viz",
                str(log_path),
                "--save",
                str(out_dir / "cli.rrd"),
            ],
            capture_output=True,
            text=True,
        )
        t_cli = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.exit(f"joint-calib viz failed: {proc.stderr}")

        t0 = time.perf_counter()
        proc = subprocess.run(
            [rerun_exe(), "mcap", "convert", str(log_path), "-o", str(out_dir / "convert.rrd")],
            capture_output=True,
            text=True,
        )
        t_convert = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.exit(f"rerun mcap convert failed: {proc.stderr[-2000:]}")
        size_convert = (out_dir / "convert.rrd").stat().st_size
        verify = subprocess.run(
            [rerun_exe(), "rrd", "verify", str(out)], capture_output=True, text=True
        )
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)

    mb = log_path.stat().st_size / 1e6
    print(f"log: {log_path} ({mb:.0f} MB, {messages} messages)")
    print(f"{'step':<46} {'seconds':>8}")
    print(f"{'read_log (decode every message; the floor)':<46} {t_read:8.1f}")
    print(f"{'viz: send_columns, every stream (in memory)':<46} {t_build:8.1f}")
    print(f"{'viz: save .rrd (flush + footer)':<46} {t_save:8.1f}")
    print(f"{'joint-calib viz LOG --save OUT.rrd (process)':<46} {t_cli:8.1f}")
    print(f"{'baseline: rerun mcap convert LOG -o OUT.rrd':<46} {t_convert:8.1f}")
    print(
        f"rows sent by viz: {rows}; rrd {size_viz / 1e6:.0f} MB (viz) "
        f"vs {size_convert / 1e6:.0f} MB (mcap convert)"
    )
    print(
        f"rerun rrd verify: {'ok' if verify.returncode == 0 else 'FAILED ' + verify.stderr[-500:]}"
    )


if __name__ == "__main__":
    main()
