"""Benchmark: align a 1-hour simulated log; compare with the I/O floor and the robot's method.

Prints wall time, peak memory (RSS of this process and its workers), messages/s, and beside them
the time to merely iterate the same log's messages with the ``mcap`` reader (no decoding) — the
floor any reader of this file pays. Goals (issue 29): at most 1.0× that floor on a 10-minute log,
0.5× on a 30-minute one, and under 600 MB on an hour's. Then the accuracy figures on the same
log: clock offset and mounting errors against the simulator's truth, ground-truth error against
``/sim/truth`` and its ratio to the tracker-noise floor, and nearest-neighbour on receive time
(the robot repository's method) beside it.

    python tests/benchmarks/bench_align.py            # 1-hour log, cached under /tmp/jc-bench
    python tests/benchmarks/bench_align.py --minutes 10 --seed 3

The log is generated once with the recorder (``--speed max``: a simulated hour in ~10 s) and
cached.

Against a baseline checkout (another worktree with its own environment), several log lengths,
interleaved rounds (floor, baseline, candidate, in turn) and each process's own peak RSS; the two
datasets of each log are compared column by column (they must agree to float noise):

    python tests/benchmarks/bench_align.py --minutes 10 30 60 --rounds 3 \
        --baseline /path/to/base-checkout/.venv/bin/python --no-accuracy
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

CACHE = Path("/tmp/jc-bench")


def log_path(minutes: float, seed: int, cache: Path = CACHE) -> Path:
    cache.mkdir(parents=True, exist_ok=True)
    name = f"sim-1h-seed{seed}.mcap" if minutes == 60 else f"sim-{minutes:g}min-seed{seed}.mcap"
    path = cache / name
    if not path.exists():
        from joint_calib.collect.recorder import record
        from joint_calib.rig import load_rig

        t = time.perf_counter()
        print(f"generating {path} ({minutes:g} min simulated, --speed max) …", flush=True)
        tmp = path.with_suffix(".partial.mcap")
        record(load_rig(), tmp, duration_s=minutes * 60, seed=seed, speed="max", force=True)
        tmp.rename(path)
        print(f"  generated in {time.perf_counter() - t:.1f} s", flush=True)
    return path


def io_floor(path: Path) -> tuple[float, int, float]:
    """Seconds to iterate every message with the mcap reader (records only, no protobuf decode),
    the message count, and the CPU seconds it took."""
    from mcap.reader import make_reader

    t, c = time.perf_counter(), time.process_time()
    n = 0
    with open(path, "rb") as fh:
        for _schema, _channel, _message in make_reader(fh).iter_messages():
            n += 1
    return time.perf_counter() - t, n, time.process_time() - c


def run_align(python: str, path: Path, out: Path, cwd: Path = REPO) -> tuple[float, float, float]:
    """``PYTHON -m joint_calib align PATH -o OUT --workers 1`` in a fresh process, exactly as a
    user runs it (imports included): its wall time (s), its own peak RSS (MB) and its CPU time
    (s, user + system: what a busy machine's load does not inflate)."""
    cmd = [python, "-m", "joint_calib", "align", str(path), "-o", str(out), "--workers", "1"]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=cwd)
    _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    _out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"{python} align {path} failed:\n{err.decode()[-2000:]}")
    return wall, usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime


def dataset_difference(a: Path, b: Path) -> dict[str, float]:
    """Largest absolute difference per column of two datasets of the same log (0 = identical;
    a different row count or column set is reported as infinite)."""
    import numpy as np

    from joint_calib.calibrate.dataset import load_dataset

    fa, fb = load_dataset(a).frames, load_dataset(b).frames
    if len(fa) != len(fb) or list(fa.columns) != list(fb.columns):
        return {"shape": float("inf")}
    out: dict[str, float] = {}
    for c in fa.columns:
        x, y = fa[c].to_numpy(), fb[c].to_numpy()
        if x.dtype.kind in "fiub":
            d = np.abs(x.astype(float) - y.astype(float))
            out[c] = float(np.nanmax(d)) if len(d) else 0.0
            if not np.array_equal(np.isnan(x.astype(float)), np.isnan(y.astype(float))):
                out[c] = float("inf")
        else:
            out[c] = 0.0 if np.array_equal(x, y) else float("inf")
    return out


def checkout_root(python: str) -> Path:
    """The checkout ``python`` imports ``joint_calib`` from (asked from outside any checkout: run
    inside one, ``-m joint_calib`` would find that one's top-level folder first). Each align
    runs from its own root."""
    code = "import joint_calib, pathlib; print(pathlib.Path(joint_calib.__file__).parents[1])"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, check=True, cwd="/")
    return Path(out.stdout.strip())


def compile_sources(python: str, top: Path) -> None:
    """Byte-compile the checkout ``top`` as an installed package is (pip compiles at install; an
    editable one caches on first import): what the project's own modules cost to import then,
    not to compile. The sandbox these benchmarks grew up in sets ``PYTHONDONTWRITEBYTECODE``,
    which otherwise recompiles ~90 modules per run (~0.6 s of CPU, a fixed cost only a short log
    notices)."""
    dirs = [str(top / d) for d in ("joint_calib", "collect", "calibrate", "train", "viz")]
    subprocess.run([python, "-m", "compileall", "-q", *dirs], check=True, capture_output=True)


def compare(args: argparse.Namespace) -> None:
    """Interleaved rounds per log length: the floor, the baseline's align, the candidate's."""
    pythons = [sys.executable] + ([args.baseline] if args.baseline else [])
    roots = {p: checkout_root(p) for p in pythons}
    for python, top in roots.items():
        if not args.no_compile:
            compile_sources(python, top)
        print(f"{python}: {top}" + ("" if args.no_compile else " (byte-compiled)"), flush=True)
    load = os.getloadavg()
    print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    rows = []
    for minutes in args.minutes:
        path = log_path(minutes, args.seed, args.cache)
        floors: list[tuple[float, float]] = []
        base: list[tuple[float, float, float]] = []
        cand: list[tuple[float, float, float]] = []
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.rounds):
                f_wall, _, f_cpu = io_floor(path)
                floors.append((f_wall, f_cpu))
                runs = [("candidate", sys.executable, cand)]
                if args.baseline:
                    runs.insert(0, ("baseline", args.baseline, base))
                for name, python, sink in runs if r % 2 == 0 else runs[::-1]:
                    out = Path(tmp) / f"{name}-{r}"
                    sink.append(run_align(python, path, out, roots[python]))
                print(
                    f"{minutes:g} min round {r + 1}: floor {floors[-1][0]:.2f} s "
                    f"(cpu {floors[-1][1]:.2f})"
                    + (
                        f", baseline {base[-1][0]:.2f} s (cpu {base[-1][2]:.2f}) "
                        f"{base[-1][1]:.0f} MB"
                        if base
                        else ""
                    )
                    + f", candidate {cand[-1][0]:.2f} s (cpu {cand[-1][2]:.2f}) "
                    f"{cand[-1][1]:.0f} MB" + f"  (load {os.getloadavg()[0]:.2f})",
                    flush=True,
                )
            diff = (
                dataset_difference(Path(tmp) / "baseline-0", Path(tmp) / "candidate-0")
                if base
                else {}
            )
        floor = statistics.median(w for w, _ in floors)
        floor_cpu = statistics.median(c for _, c in floors)
        row = {
            "minutes": minutes,
            "floor_s": floor,
            "floor_cpu_s": floor_cpu,
            "candidate_s": statistics.median(w for w, _, _ in cand),
            "candidate_ratio": statistics.median(w for w, _, _ in cand) / floor,
            "candidate_cpu_ratio": statistics.median(c for _, _, c in cand) / floor_cpu,
            "candidate_rss_mb": max(m for _, m, _ in cand),
        }
        if base:
            row.update(
                baseline_s=statistics.median(w for w, _, _ in base),
                baseline_ratio=statistics.median(w for w, _, _ in base) / floor,
                baseline_cpu_ratio=statistics.median(c for _, _, c in base) / floor_cpu,
                baseline_rss_mb=max(m for _, m, _ in base),
                max_difference={k: v for k, v in diff.items() if v},
            )
        rows.append(row)
        print(json.dumps(row), flush=True)
    load = os.getloadavg()
    print(f"load average at end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print()
    print(
        "minutes  floor s  "
        + ("baseline s (x floor, x floor's cpu, MB)  " if args.baseline else "")
        + "candidate s (x floor, x floor's cpu, MB)"
    )
    for row in rows:
        line = f"{row['minutes']:7g}  {row['floor_s']:7.2f}  "
        if args.baseline:
            line += (
                f"{row['baseline_s']:7.2f} ({row['baseline_ratio']:.2f}x, "
                f"{row['baseline_cpu_ratio']:.2f}x, {row['baseline_rss_mb']:4.0f})  "
            )
        line += (
            f"{row['candidate_s']:7.2f} ({row['candidate_ratio']:.2f}x, "
            f"{row['candidate_cpu_ratio']:.2f}x, {row['candidate_rss_mb']:4.0f})"
        )
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--minutes", type=float, nargs="+", default=[60.0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--cache", type=Path, default=CACHE, help="folder of the generated logs")
    ap.add_argument("--no-accuracy", action="store_true", help="skip the truth comparison")
    ap.add_argument(
        "--baseline",
        help="python of a baseline checkout's environment: interleaved rounds against it",
    )
    ap.add_argument("--rounds", type=int, default=1, help="interleaved rounds per log length")
    ap.add_argument(
        "--no-compile",
        action="store_true",
        help="leave the checkouts' bytecode as it is (see compile_sources)",
    )
    args = ap.parse_args()
    if args.baseline or len(args.minutes) > 1 or args.rounds > 1:
        compare(args)
        return
    path = log_path(args.minutes[0], args.seed, args.cache)
    size_mb = path.stat().st_size / 1e6

    floor_s, n_msgs, _ = io_floor(path)
    floor_s2, _, _ = io_floor(path)  # warm cache both times: take the faster
    floor_s = min(floor_s, floor_s2)

    from joint_calib.collect.log_format import read_log

    t = time.perf_counter()
    log = read_log(
        path,
        topics=[
            "/magnetic",
            "/target",
            "/tracker/relative",
            "/tracker/state",
            "/joint/orientation",
        ],
    )
    read_s = time.perf_counter() - t
    del log

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        # exactly as a user runs it: a fresh process (imports included); its peak RSS is its own
        cmd = [
            sys.executable,
            "-m",
            "joint_calib",
            "align",
            str(path),
            "-o",
            str(out),
            "--workers",
            "1",
        ]
        t = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        wall = time.perf_counter() - t
        if res.returncode != 0:
            raise SystemExit(res.stderr)
        rss_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        from joint_calib.calibrate.dataset import load_dataset

        ds = load_dataset(out)
        rows = len(ds.frames)
        entry = ds.info.calibration.logs[0]
        frames = ds.frames

    print()
    print(f"log: {path} ({size_mb:.1f} MB, {n_msgs} messages, {args.minutes[0]:g} min)")
    print(
        f"I/O floor  (mcap reader, iterate all messages, no decode): {floor_s:7.2f} s   "
        f"{n_msgs / floor_s:10.0f} msg/s"
    )
    print(f"read_log   (decode the 4 channels align needs)           : {read_s:7.2f} s")
    print(
        "align      (joint-calib align: read + health + calibrate + ground truth + write): "
        f"{wall:7.2f} s   {n_msgs / wall:10.0f} msg/s   = {wall / floor_s:.2f}x the "
        "I/O floor (goal <= 1.0x at 10 min, 0.5x at 30 min)"
    )
    print(
        f"peak memory of the align process: {rss_child:.0f} MB RSS (goal < 600 MB on an hour); "
        f"rows written {rows}"
    )
    print("align phases (s): " + ", ".join(f"{k} {v:.2f}" for k, v in entry.timings_s.items()))
    if args.no_accuracy:
        return
    from joint_calib.calibrate.evaluate import compare_with_sim_truth

    cmp = compare_with_sim_truth(path, frames, entry)
    tc = entry.truth_check
    nn, raw = cmp["nearest_receive_time_with_our_mounting"], cmp["nearest_receive_time_no_mounting"]
    print()
    print(
        f"clock offset: {entry.clock.offset_ns / 1e6:+.4f} ms ± "
        f"{entry.clock.uncertainty_ns / 1e6:.4f}, error vs truth "
        f"{tc.clock_offset_error_ms:+.4f} ms (bar: 1 ms)"
    )
    print(
        f"mounting: X error {tc.mount_base_error_deg:.4f}°, Y error "
        f"{tc.mount_moving_error_deg:.4f}° (bar: 0.3°)"
    )
    print(
        f"ground truth vs /sim/truth: median {cmp['ours']['median_deg']:.4f}°, p99 "
        f"{cmp['ours']['p99_deg']:.4f}° (tracker-noise floor median "
        f"{cmp['floor_median_deg']:.4f}°, ratio {cmp['ratio_to_floor']:.2f}; bars 1.5x, p99 < 1°)"
    )
    print(
        "nearest neighbour on receive time (robot's method), same log: with our mounting median "
        f"{nn['median_deg']:.4f}°, p99 {nn['p99_deg']:.4f}°; "
        f"with no mounting calibration median {raw['median_deg']:.2f}°"
    )
    print(
        json.dumps(
            {
                "wall_s": wall,
                "floor_s": floor_s,
                "ratio": wall / floor_s,
                "peak_rss_mb": rss_child,
                "messages": n_msgs,
                "clock_error_ms": tc.clock_offset_error_ms,
                "mount_errors_deg": [tc.mount_base_error_deg, tc.mount_moving_error_deg],
                "gt_median_deg": cmp["ours"]["median_deg"],
                "gt_p99_deg": cmp["ours"]["p99_deg"],
                "floor_deg": cmp["floor_median_deg"],
                "nn_median_deg": nn["median_deg"],
            }
        )
    )


if __name__ == "__main__":
    main()
