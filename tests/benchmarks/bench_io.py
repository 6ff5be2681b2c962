"""Reading and writing logs, side by side with the floors and with Rerun's own converter.

On one simulated log (1 hour by default), interleaved (each repeat runs every task once, in
turn), medians of ``--repeats`` runs, each task in a fresh process as a user runs it:

* ``read_log`` (vectorised), and ``read_log(vectorised=False)``: every message through protobuf,
  one at a time, the way the reader worked before (the baseline),
* the ``mcap`` library's raw iteration over every message (no decoding),
* the zstd floor: reading every chunk record and decompressing it, nothing else,
* ``rerun mcap convert`` (Rerun's own MCAP → RRD converter) and ``joint-calib viz LOG --save``,
* ``joint-calib align LOG`` (with its peak RSS),
* ``joint-calib collect --speed max`` of the same length (simulated seconds per wall second).

It prints the figures and the ratios the log format promises (read ≤ 8× the zstd floor, viz ≤
1.0× Rerun's converter, align ≤ 0.5× mcap's raw iteration with < 600 MB peak, collect ≥ 200
simulated s per wall s), with the machine's load beside them.

    python tests/benchmarks/bench_io.py [--duration 3600] [--repeats 3] [--log PATH] \
[--skip collect,rerun]

The log is generated once at ``--speed max`` into ``/tmp/jc-bench/io-<duration>s.mcap``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BENCH_DIR = Path("/tmp/jc-bench")
PY = sys.executable

# Each in-process task prints {"s": seconds} for the part it measures (imports excluded).
_READ = """
import json, sys, time
from joint_calib.collect.log_format import read_log
t = time.perf_counter(); log = read_log(sys.argv[1], vectorised=sys.argv[2] == "1")
print(json.dumps({"s": time.perf_counter() - t, "messages": sum(map(len, log.streams.values()))}))
"""
_MCAP = """
import json, sys, time
from mcap.reader import make_reader
t = time.perf_counter()
with open(sys.argv[1], "rb") as fh:
    n = sum(1 for _ in make_reader(fh).iter_messages())
print(json.dumps({"s": time.perf_counter() - t, "messages": n}))
"""
_FLOOR = """
import json, struct, sys, time, zstandard
t = time.perf_counter()
dc, total = zstandard.ZstdDecompressor(), 0
with open(sys.argv[1], "rb") as fh:
    fh.seek(8)
    while True:
        head = fh.read(9)
        if len(head) < 9:
            break
        op, length = struct.unpack("<BQ", head)
        body = fh.read(length)
        if op == 0x06:  # a chunk: its records are after 3 u64, a u32 CRC and the compression
            n = struct.unpack_from("<I", body, 28)[0]
            size = struct.unpack_from("<Q", body, 32 + n)[0]
            total += len(dc.decompress(body[40 + n : 40 + n + size]))
        if op == 0x0F:
            break
print(json.dumps({"s": time.perf_counter() - t, "bytes": total}))
"""


def run(cmd: list[str]) -> tuple[float, int, dict]:
    """Wall seconds, peak RSS (bytes) and the JSON it printed (if any) of one command."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out, err = proc.stdout.read(), proc.stderr.read()  # type: ignore[union-attr]
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{err[-2000:]}")
    printed: dict = {}
    for line in reversed(out.strip().splitlines()):
        try:
            printed = json.loads(line)
            break
        except ValueError:
            continue
    return wall, usage.ru_maxrss * 1024, printed


def ensure_log(path: Path, duration_s: float) -> Path:
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mcap")
    print(f"generating a {duration_s:.0f} s simulated log at {path} (once) …", flush=True)
    run([PY, "-m", "joint_calib", "collect", "--duration", f"{duration_s:g}", "--seed", "1",
         "--speed", "max", "-o", str(tmp), "--force"])  # fmt: skip
    os.replace(tmp, path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--duration", type=float, default=3600.0, help="log length, simulated s")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--log", type=Path, default=None, help="use this log (collect still runs)")
    ap.add_argument("--skip", default="", help="comma-separated tasks to leave out")
    args = ap.parse_args()
    log = args.log or ensure_log(BENCH_DIR / f"io-{args.duration:.0f}s.mcap", args.duration)
    rerun = shutil.which("rerun") or str(Path(PY).parent / "rerun")
    work = Path(tempfile.mkdtemp(prefix="bench-io-"))
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    tasks = {
        "read_log": [PY, "-c", _READ, str(log), "1"],
        "read_log per message": [PY, "-c", _READ, str(log), "0"],
        "mcap raw iteration": [PY, "-c", _MCAP, str(log)],
        "zstd floor": [PY, "-c", _FLOOR, str(log)],
        "rerun": [rerun, "mcap", "convert", str(log), "-o", "{out}.rrd"],
        "viz --save": [PY, "-m", "joint_calib", "viz", str(log), "--save", "{out}.rrd"],
        "align": [PY, "-m", "joint_calib", "align", str(log), "-o", "{out}"],
        "collect": [PY, "-m", "joint_calib", "collect", "--duration", f"{args.duration:g}",
                    "--seed", "2", "--speed", "max", "-o", "{out}.mcap"],
    }  # fmt: skip
    tasks = {k: v for k, v in tasks.items() if k not in skip}
    times: dict[str, list[float]] = {k: [] for k in tasks}
    rss: dict[str, list[int]] = {k: [] for k in tasks}
    print(f"log {log} ({log.stat().st_size / 1e6:.0f} MB); load {os.getloadavg()}", flush=True)
    try:
        for r in range(args.repeats):
            for k, (name, cmd) in enumerate(tasks.items()):
                out = str(work / f"r{r}-{k}")  # a fresh output each time: nothing to overwrite
                wall, peak, printed = run([c.replace("{out}", out) for c in cmd])
                times[name].append(printed.get("s", wall))
                rss[name].append(peak)
                print(f"  [{r + 1}/{args.repeats}] {name}: {times[name][-1]:.2f} s", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    peak = {k: max(v) for k, v in rss.items()}
    print(f"\nmedians of {args.repeats}, load after: {os.getloadavg()}")
    print("| task | seconds | peak RSS MB |\n|---|---|---|")
    for k in tasks:
        print(f"| {k} | {med[k]:.2f} | {peak[k] / 1e6:.0f} |")

    def ratio(a: str, b: str, want: str) -> None:
        if a in med and b in med:
            print(f"| {a} / {b} | {med[a] / med[b]:.2f} | {want} |")

    print("\n| ratio | value | promise |\n|---|---|---|")
    ratio("read_log", "zstd floor", "≤ 8")
    ratio("read_log per message", "read_log", "≥ 4 (the per-message path is the old way)")
    ratio("viz --save", "rerun", "≤ 1.0 (1 h), ≤ 1.5 (10 min)")
    ratio("align", "mcap raw iteration", "≤ 0.5")
    if "align" in peak:
        print(f"| align peak RSS MB | {peak['align'] / 1e6:.0f} | < 600 |")
    if "collect" in med:
        print(f"| collect simulated s per wall s | {args.duration / med['collect']:.0f} | ≥ 200 |")


if __name__ == "__main__":
    main()
