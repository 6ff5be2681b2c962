"""Bounded resources: peak memory of a decompression-bomb log and of ``info`` on a 10^7-row dataset.

``python -m tests.benchmarks.bench_bounds [--rows 10000000] [--bomb-messages 32000000]``

Each figure runs in a fresh child process and reports its peak RSS (``ru_maxrss``) and wall time:

* ``bomb``: a ~2 MB log of one magnetic message repeated (zstd shrinks it thousands of times),
  read by ``joint-calib info``: refused in one line, memory bounded by the decoded-size budget;
* ``info``: ``joint-calib info`` of a dataset of ``--rows`` rows: metadata and a sample only;
* ``train``: ``train --max-minutes 1`` on it under a memory budget (``--train-memory-mb``).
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

import numpy as np


def make_bomb(path: Path, messages: int) -> None:
    """One magnetic message repeated ``messages`` times in big zstd chunks, without message
    indexes: a few MB on disk."""
    from joint_calib.collect.log_format import LogWriter
    from joint_calib.collect.log_format import payloads as pl
    from joint_calib.collect.log_format.encode import Masked
    from joint_calib.collect.log_format.schema import TOPIC_MAGNETIC

    w = LogWriter(path, chunk_size=64 << 20)
    cid = w._channel(TOPIC_MAGNETIC)
    block_writer = w._writer
    finalize = block_writer._finalize_chunk

    def without_index() -> None:  # a bomb carries no message index (16 bytes a message)
        block_writer._index = {}
        finalize()

    block_writer._finalize_chunk = without_index  # type: ignore[method-assign]
    one = pl.magnetic(
        0,
        [0, 1, 2, 3],
        np.ones((1, 4, 3), np.float32),
        np.zeros((1, 4), np.int32),
        np.zeros((1, 4), np.float32),
        np.zeros((1, 4), np.uint32),
    )
    block = 1_000_000
    for start in range(0, messages, block):
        n = min(block, messages - start)
        mat = np.repeat(one.mat, n, axis=0)
        mask = None if one.mask is None else np.repeat(one.mask, n, axis=0)
        t = np.full(n, 1_000_000_000, np.int64)
        w._writer.add_messages(np.full(n, cid), t, t, Masked(mat, mask))
    w.close()


def make_dataset(path: Path, rows: int) -> None:
    """A dataset of ``rows`` rows (one episode), written by the dataset's own writer."""
    import pandas as pd

    from joint_calib.calibrate.dataset import (
        ANGLE_COLUMNS,
        QUAT_COLUMNS,
        TARGET_COLUMNS,
        write_dataset,
    )

    rng = np.random.default_rng(0)
    cols: dict[str, np.ndarray] = {
        "episode_index": np.zeros(rows, np.int32),
        "frame_index": np.arange(rows, dtype=np.int64),
        "time_ns": np.arange(rows, dtype=np.int64) * 15_000_000,
        "timestamp": np.arange(rows) * 0.015,
        "split": np.array(["train"] * 7 + ["val", "test", "test"], dtype=object)[
            (np.arange(rows) // 10_000) % 10  # contiguous runs, as align splits
        ],
    }
    for k in range(4):
        for a in "xyz":
            cols[f"mag_s{k}_{a}"] = rng.normal(0, 20, rows).astype(np.float32)
        cols[f"mag_s{k}_ok"] = np.ones(rows, bool)
    for c in TARGET_COLUMNS + ANGLE_COLUMNS:
        cols[c] = rng.uniform(-1, 1, rows)
    q = rng.normal(size=(rows, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for i, c in enumerate(QUAT_COLUMNS):
        cols[c] = q[:, i]
    cols["gt_valid"] = np.ones(rows, bool)
    write_dataset(path, pd.DataFrame(cols), {})


def measured(argv: list[str]) -> dict[str, object]:
    """Run ``argv`` in a child; its exit code, last stderr line, wall time and peak RSS (GNU
    time's ``%M``: ``ru_maxrss`` of a child forked from this big process would count the
    parent's pages it inherited before the exec)."""
    report = Path(tempfile.mkstemp(suffix=".rss")[1])
    t0 = time.perf_counter()
    res = subprocess.run(
        ["/usr/bin/time", "-o", str(report), "-f", "%M", *argv], capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    peak_kb = int(report.read_text().split()[-1])
    report.unlink()
    return {
        "exit": res.returncode,
        "stderr": (res.stderr.strip().splitlines() or [""])[-1][:300],
        "wall_s": round(wall, 2),
        "peak_rss_mb": round(peak_kb / 1024, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000_000)
    parser.add_argument("--bomb-messages", type=int, default=32_000_000)
    parser.add_argument("--only", choices=["bomb", "info", "train"], default=None)
    parser.add_argument("--train-memory-mb", type=float, default=2048)
    parser.add_argument("--keep", type=Path, default=None)
    args = parser.parse_args(argv)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench-bounds-"))
    root.mkdir(parents=True, exist_ok=True)
    out: dict[str, object] = {}
    cli = [sys.executable, "-m", "joint_calib.cli"]
    if args.only in (None, "bomb"):
        bomb = root / "bomb.mcap"
        if not bomb.exists():
            make_bomb(bomb, args.bomb_messages)
        out["bomb_file_mb"] = round(bomb.stat().st_size / 2**20, 2)
        out["bomb_info"] = measured([*cli, "info", str(bomb)])
    if args.only in (None, "info"):
        ds = root / "dataset"
        if not ds.exists():
            make_dataset(ds, args.rows)
        out["rows"] = args.rows
        out["dataset_info"] = measured([*cli, "info", str(ds)])
    if args.only in (None, "train"):
        ds = root / "dataset"
        if not ds.exists():
            make_dataset(ds, args.rows)
        os.environ["JOINT_CALIB_TRAIN_MEMORY_MB"] = str(args.train_memory_mb)
        out["train_memory_mb"] = args.train_memory_mb
        out["train_max_minutes_1"] = measured(
            [
                *cli,
                "train",
                str(ds),
                "--model",
                "mlp",
                "--max-minutes",
                "1",
                "--quiet",
                "--force",
                "-o",
                str(root / "model"),
            ]  # fmt: skip
        )
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
