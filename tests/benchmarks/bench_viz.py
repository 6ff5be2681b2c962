"""How long `joint-calib viz LOG -o OUT.rrd` takes on a 1-hour simulated log, and its peak \
memory, beside the baseline.

Prints, for the same log:

* reading the log (``joint_calib.collect.log_format.read_log``: the floor; viz needs every \
message decoded),
* building the review (all streams through ``rr.send_columns``) and saving it,
* the whole command end to end (a fresh process, as a user runs it): seconds and peak RSS,
* plain ``rerun mcap convert`` (Rerun's own MCAP → RRD converter: generic decoding, no layout),
  the same two figures; the two commands run interleaved, ``--rounds`` times each, with the
  load average beside each round,
* with ``--windows 10,60,300``: the same review written with each window of log time
  (``write_review(window_s=...)``, a fresh process each), in the same rounds: what the window
  trades between memory and time.

The log is generated once with the recorder at ``--speed max`` and cached at
``/tmp/jc-bench/sim-1h.mcap`` (shared with the calibrate benchmark; reused when present).

    python tests/benchmarks/bench_viz.py [--duration 3600] [--log PATH] [--windows 10,60]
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


def measured(cmd: list[str], what: str) -> tuple[float, float]:
    """Seconds and peak RSS (MB) of one run of ``cmd`` (this child's own, from wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read()  # read to its end: a full pipe would stall the child
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"{what} failed: {err.decode(errors='replace')[-2000:]}")
    return seconds, usage.ru_maxrss / 1024  # KiB on Linux


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--duration", type=float, default=3600.0, help="log length to generate, s")
    ap.add_argument("--log", type=Path, default=None, help="use this log instead of the cached one")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved runs of each command")
    ap.add_argument(
        "--windows", default="", help="window lengths (s) to compare, comma-separated, e.g. 10,60"
    )
    ap.add_argument(
        "--no-phases", action="store_true", help="skip the in-process phases (read, build, save)"
    )
    args = ap.parse_args()
    windows = [float(w) for w in args.windows.split(",") if w.strip()]
    log_path = args.log or ensure_log(
        BENCH_DIR / ("sim-1h.mcap" if args.duration == 3600 else f"sim-{args.duration:.0f}s.mcap"),
        args.duration,
    )

    out_dir = Path(tempfile.mkdtemp(prefix="bench-viz-"))
    try:
        # first, while this process is small: a child's peak RSS starts at its parent's
        viz_cmd = [sys.executable, "-m", "joint_calib", "viz", str(log_path), "--force"]
        convert_cmd = [rerun_exe(), "mcap", "convert", str(log_path), "-o"]
        cli_runs, convert_runs, loads = [], [], []
        window_runs: dict[float, list[tuple[float, float]]] = {w: [] for w in windows}
        for _ in range(args.rounds):  # interleaved: all see the same machine load
            load = os.getloadavg()[0]
            cli_runs.append(measured([*viz_cmd, "-o", str(out_dir / "cli.rrd")], "viz"))
            convert_runs.append(measured([*convert_cmd, str(out_dir / "convert.rrd")], "convert"))
            for w in windows:
                window_runs[w].append(measured(window_cmd(log_path, out_dir / "w.rrd", w), "viz"))
            loads.append((load, os.getloadavg()[0]))
        t_read = t_build = t_save = float("nan")
        rows = messages = size_viz = 0
        if not args.no_phases:
            from joint_calib.collect.log_format import read_log
            from joint_calib.viz.review import build_review, save_review

            t0 = time.perf_counter()
            log = read_log(log_path)
            t_read = time.perf_counter() - t0
            messages = sum(len(s) for s in log.streams.values())

            # The rerun part alone, on the log already in memory: every stream through
            # send_columns, then the file written (flush + footer).
            t0 = time.perf_counter()
            review = build_review(log)
            t_build = time.perf_counter() - t0
            t0 = time.perf_counter()
            out = save_review(review, out_dir / "viz.rrd")
            t_save = time.perf_counter() - t0
            rows = sum(review.rows.values())
            size_viz = out.stat().st_size
            del review, log

        size_convert = (out_dir / "convert.rrd").stat().st_size
        verify = subprocess.run(
            [rerun_exe(), "rrd", "verify", str(out_dir / "cli.rrd")], capture_output=True, text=True
        )
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)

    mb = log_path.stat().st_size / 1e6
    print(f"log: {log_path} ({mb:.0f} MB, {messages} messages)")
    if not args.no_phases:
        print(f"{'step':<46} {'seconds':>8}")
        print(f"{'read_log (decode every message; the floor)':<46} {t_read:8.1f}")
        print(f"{'viz: send_columns, every stream (in memory)':<46} {t_build:8.1f}")
        print(f"{'viz: save .rrd (flush + footer)':<46} {t_save:8.1f}")
    for k, ((t_cli, rss_cli), (t_conv, rss_conv)) in enumerate(
        zip(cli_runs, convert_runs, strict=True)
    ):
        print(
            f"round {k + 1} (load {loads[k][0]:.1f}→{loads[k][1]:.1f}): "
            f"joint-calib viz LOG -o OUT.rrd {t_cli:6.1f} s {rss_cli:6.0f} MB"
            f"  | baseline rerun mcap convert {t_conv:6.1f} s {rss_conv:6.0f} MB"
            f"  | ratio {t_cli / t_conv:4.2f}x time, {rss_cli / rss_conv:4.2f}x peak RSS"
        )
        for w, runs in window_runs.items():
            t_w, rss_w = runs[k]
            print(
                f"    window {w:6.0f} s: {t_w:6.1f} s {rss_w:6.0f} MB"
                f"  | ratio {t_w / t_conv:4.2f}x time, {rss_w / rss_conv:4.2f}x peak RSS"
            )
    if not args.no_phases:
        print(
            f"rows sent by viz in memory: {rows}; rrd {size_viz / 1e6:.0f} MB (viz) "
            f"vs {size_convert / 1e6:.0f} MB (mcap convert)"
        )
    print(
        f"rerun rrd verify (viz -o): "
        f"{'ok' if verify.returncode == 0 else 'FAILED ' + verify.stderr[-500:]}"
    )


def window_cmd(log_path: Path, out: Path, window_s: float) -> list[str]:
    """The review written with windows of ``window_s`` s, in a fresh process."""
    code = (
        "import sys; from joint_calib.viz.review import write_review; "
        "write_review(sys.argv[1], sys.argv[2], force=True, window_s=float(sys.argv[3]))"
    )
    return [sys.executable, "-c", code, str(log_path), str(out), str(window_s)]


if __name__ == "__main__":
    main()
