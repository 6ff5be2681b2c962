"""``train --max-minutes 1`` on a 10^7-row dataset: wall time and peak RSS beside the budget.

    python tests/benchmarks/bench_train_budget.py [--rows 10000000] [--cache /tmp/jc-bench]
        [--model lstm] [--max-minutes 1] [--memory-mb MB]

The dataset is real rows tiled: a simulated hour (``collect --speed max --seed 3``, aligned by
``align``) repeated, each copy its own episode (frame numbers and times as recorded, so every
episode is a valid aligned one with its train/val/test blocks), until ``--rows`` rows; written
once by the dataset's own writer into ``CACHE/tiled-<rows>``. The run is one child process under
GNU time (``%M``, the peak RSS of the command alone), with the load average beside it; the
ceiling is train's memory budget (``$JOINT_CALIB_TRAIN_MEMORY_MB`` where ``--memory-mb`` sets
it, else train's default, which its note line states).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

CLI = [sys.executable, "-m", "joint_calib.cli"]


def source_dataset(cache: Path) -> Path:
    """An aligned simulated hour (made once)."""
    ds = cache / "aligned-1h-seed3"
    if (ds / "meta" / "info.json").exists():
        return ds
    log = cache / "sim-1h-seed3.mcap"
    if not log.exists():
        subprocess.run(
            [
                *CLI,
                "collect",
                "--duration",
                "3600",
                "--seed",
                "3",
                "--speed",
                "max",
                "--quiet",
                "--force",
                "-o",
                str(log),
            ],  # fmt: skip
            check=True,
        )
    subprocess.run([*CLI, "align", str(log), "--force", "-o", str(ds)], check=True)
    return ds


def tiled_dataset(source: Path, rows: int, out: Path) -> Path:
    """``source``'s rows repeated (each copy new episodes) up to ``rows`` rows, one part file a
    copy."""
    if (out / "meta" / "info.json").exists():
        return out
    from joint_calib.calibrate.dataset import load_dataset, write_dataset

    src = load_dataset(source)
    frames = src.frames
    episodes = int(frames["episode_index"].max()) + 1
    parts: list[pd.DataFrame] = []
    left = rows
    while left > 0:
        part = frames.iloc[: min(left, len(frames))].copy()
        part["episode_index"] += episodes * len(parts)
        parts.append(part)
        left -= len(part)
    info = src.info.model_copy(deep=True)
    info.files = None
    info.row_counts = None
    write_dataset(out, parts, info)
    return out


def measured(argv: list[str], env: dict[str, str]) -> dict[str, object]:
    """Exit code, last stderr lines, wall time and peak RSS (GNU time's ``%M``) of a child."""
    report = Path(tempfile.mkstemp(suffix=".rss")[1])
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = subprocess.run(
        ["/usr/bin/time", "-o", str(report), "-f", "%M", *argv],
        capture_output=True,
        text=True,
        env=env,
    )
    wall = time.perf_counter() - t0
    peak_kb = int(report.read_text().split()[-1])
    report.unlink()
    return {
        "exit": res.returncode,
        "stdout": res.stdout.strip().splitlines()[-6:],
        "stderr": res.stderr.strip().splitlines()[-3:],
        "wall_s": round(wall, 1),
        "peak_rss_mb": round(peak_kb / 1024, 1),
        "load_before": round(load, 2),
        "load_after": round(os.getloadavg()[0], 2),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=10_000_000)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/jc-bench"))
    ap.add_argument("--source", type=Path, default=None, help="an aligned dataset to tile")
    ap.add_argument("--model", default="lstm")
    ap.add_argument("--max-minutes", type=float, default=1.0)
    ap.add_argument("--memory-mb", type=float, default=None)
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    ds = args.cache / f"tiled-{args.rows}"
    if not (ds / "meta" / "info.json").exists():
        tiled_dataset(args.source or source_dataset(args.cache), args.rows, ds)
    print(f"dataset {ds} ({args.rows} rows) ready in {time.perf_counter() - t:.0f} s")
    from joint_calib.train.training import MEMORY_ENV, memory_budget

    env = dict(os.environ)
    if args.memory_mb is not None:
        env[MEMORY_ENV] = str(args.memory_mb)
    os.environ.update(env)
    ceiling_mb = memory_budget().megabytes
    with tempfile.TemporaryDirectory(prefix="bench-train-budget-") as tmp:
        r = measured(
            [
                *CLI,
                "train",
                str(ds),
                "--model",
                args.model,
                "--max-minutes",
                str(args.max_minutes),
                "--quiet",
                "-o",
                str(Path(tmp) / "model"),
            ],  # fmt: skip
            env,
        )
    budget_s = args.max_minutes * 60
    print(json.dumps(r, indent=1))
    print(
        f"train --model {args.model} --max-minutes {args.max_minutes:g} on {args.rows} rows: "
        f"exit {r['exit']}, wall {r['wall_s']} s (budget {budget_s:.0f} s, +interpreter start), "
        f"peak RSS {r['peak_rss_mb']:.0f} MB (ceiling {ceiling_mb:.0f} MB); {os.cpu_count()} "
        f"cores, load average {r['load_before']} → {r['load_after']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
