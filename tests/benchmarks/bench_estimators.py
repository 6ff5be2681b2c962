"""Every estimator against the Cramér–Rao bound, the baselines, extrapolation and small data.

    python tests/benchmarks/bench_estimators.py [--work /tmp/jc_estimators] [--minutes 5]
        [--jobs 2] [--threads N] [--parts main,mc,extrapolation,small] [--seeds 11,4242,...]
        [--kinds physics,mlp,lstm,dvbf,...]  (every part: only these of its models)

Parts (datasets and models are cached in --work; delete it to regenerate):

* ``main`` — the default rig, 30 simulated minutes (``collect --seed 11``, ``align``; each of
  ``--seeds`` is its own session, so one run shows whether a figure holds on another trajectory).
  Each of mlp, lstm, dvbf and their ``+physics`` variants (or ``--kinds``) trains for at most
  ``--minutes`` of wall-clock time (``train --max-minutes``); the physics model is fitted on the
  train split's first 60 s. Per model: test geodesic RMSE, the one-reading bound at the same rows,
  their ratio against the target (MLP and LSTM ≤ 1.5×, DVBF ≤ 2×, physics ≤ 1.2×), kNN on the
  same rows, and the training time; with several seeds, a last table of every ratio by seed.
* ``mc`` — the bound checked by a Monte Carlo of the physics estimator (its fitted geometry, 30
  test poses, 400 noise-only perturbations each, started at the truth), and with twice the noise.
* ``extrapolation`` — the same log re-split so that the test block is the region q2 below its 15th
  percentile, absent from train (val is a time block of the rest): each model's error there and
  in the region it was trained on (val), and the physics model's ratio of the two (target ≤ 2×).
* ``small`` — 90 simulated seconds of the legacy preset (``sim-roboy-legacy`` when this version
  ships it, else the default rig): each learned model with ``--search 4`` and the physics model
  against kNN on the same test rows, with the training time.

Trainings run ``--jobs`` at a time with ``--threads`` torch threads each (default: the cores
shared out among the jobs, so ``--jobs 1`` on a 2-core machine trains each model alone on both,
as ``train --threads 2`` does); the machine's load is printed at the start and the end, since the
time budgets make the figures depend on it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

TARGET = {"mlp": 1.5, "lstm": 1.5, "dvbf": 2.0, "physics": 1.2}
LEARNED = ("mlp", "lstm", "dvbf")


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return f"load average {os.getloadavg()}"


def cli(*args: object) -> None:
    subprocess.run([sys.executable, "-m", "joint_calib", *map(str, args)], check=True)


def session(work: Path, name: str, seconds: int, seed: int, rig: str | None = None) -> Path:
    """collect → align (cached)."""
    ds = work / f"{name}-dataset"
    if (ds / "meta" / "info.json").exists():
        return ds
    log = work / f"{name}.mcap"
    rig_args = ["--rig", rig] if rig else []
    t = time.perf_counter()
    if not log.exists():
        cli("collect", *rig_args, "--duration", seconds, "--seed", seed, "--speed", "max",
            "--force", "-o", log)  # fmt: skip
    cli("align", log, "--force", "-o", ds)
    print(f"{name}: {seconds} simulated s recorded and aligned in {time.perf_counter() - t:.0f} s")
    return ds


def _train(job: dict[str, Any]) -> dict[str, Any]:
    """One training in its own process (``settings["threads"]`` torch threads), returning
    metrics.json."""
    import torch

    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.train.training import TrainSettings, train_model

    torch.set_num_threads(job["settings"].get("threads", 1))
    out = Path(job["out"])
    if (out / "metrics.json").exists() and not job.get("retrain"):
        return json.loads((out / "metrics.json").read_text())
    settings = TrainSettings(**job["settings"])
    result = train_model(load_dataset(job["dataset"]), out, settings, progress=False, force=True)
    return result.metrics


def train_all(jobs: list[dict[str, Any]], workers: int, threads: int = 1) -> list[dict[str, Any]]:
    import multiprocessing as mp

    jobs = [{**j, "settings": {**j["settings"], "threads": threads}} for j in jobs]
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(_train, jobs))


def _rmse(acc: dict[str, Any]) -> float:
    return float(acc.get("geodesic_deg", {}).get("rmse", math.nan))


def _row(name: str, m: dict[str, Any]) -> dict[str, Any]:
    refs = m.get("references", {})
    bound = refs.get("bound", {}).get("rms_deg", math.nan)
    knn = next((b for b in refs.get("baselines", []) if b["name"] == "knn"), None)
    return {
        "model": name,
        "rmse": _rmse(m["test"]),
        "bound": bound,
        "ratio": _rmse(m["test"]) / bound,
        "knn": _rmse(knn["accuracy"]) if knn else math.nan,
        "knn_label": knn["label"] if knn else "kNN",
        "seconds": m.get("train_seconds", math.nan),
        "steps": m.get("steps"),
        "stop": m.get("stop_reason", ""),
    }


def jobs_for(ds: Path, root: Path, minutes: float, kinds: list[str], **extra: Any) -> list[dict]:
    out = []
    for kind in kinds:
        st: dict[str, Any] = {"model": kind, "seed": 0}
        if kind == "physics":
            st["arch"] = {"fit_seconds": extra.get("fit_seconds", 0.0)}
        else:
            st["max_minutes"] = minutes
            if extra.get("search"):
                st["search"] = extra["search"]
        out.append({"dataset": str(ds), "out": str(root / kind.replace("+", "_")), "settings": st})
    return out


# ---- parts ----------------------------------------------------------------------------------


MAIN_KINDS = ["physics", "mlp", "lstm", "dvbf", "mlp+physics", "lstm+physics", "dvbf+physics"]
MAIN_SEED = 11  # the benchmark's own session; its dataset and models keep their cache names


def part_main(
    work: Path,
    minutes: float,
    workers: int,
    threads: int,
    seed: int = MAIN_SEED,
    kinds: list[str] | None = None,
) -> dict[str, Any]:
    tag = "" if seed == MAIN_SEED else f"-s{seed}"
    ds = session(work, f"default-30min{tag}", 1800, seed)
    kinds = kinds or MAIN_KINDS
    jobs = jobs_for(ds, work / f"main-models{tag}", minutes, kinds, fit_seconds=60.0)
    rows = [_row(k, m) for k, m in zip(kinds, train_all(jobs, workers, threads), strict=True)]
    print(f"\n== default rig, 30 simulated min (seed {seed}), ≤ {minutes:g} min training each "
          "(test split)")  # fmt: skip
    print(f"{'model':<14}{'RMSE °':>9}{'bound °':>9}{'ratio':>8}{'target':>8}  met{'kNN °':>9}"
          f"{'train s':>9}{'steps':>8}  stop")  # fmt: skip
    for r in rows:
        base = r["model"].split("+")[0]
        target = TARGET[base]
        met = "yes" if r["ratio"] <= target else "NO"
        note = " (below the one-reading bound: uses history)" if r["ratio"] < 1 else ""
        cells = [f"{r['model']:<14}", f"{r['rmse']:>9.3f}", f"{r['bound']:>9.3f}"]
        cells += [f"{r['ratio']:>7.2f}×", f"{target:>7.1f}×", f"  {met:<3}", f"{r['knn']:>9.3f}"]
        steps = f"{r['steps']:,}" if r["steps"] else "-"
        cells += [f"{r['seconds']:>9.0f}", f"{steps:>8}", f"  {r['stop']}{note}"]
        print("".join(cells))
    print("physics: geometry fitted on the first 60 s of the train split")
    return {"dataset": str(ds), "seed": seed, "rows": rows}


def print_seeds(runs: list[dict[str, Any]]) -> None:
    """Every model's ratio to the bound on every seed, the target beside it."""
    seeds = [r["seed"] for r in runs]
    print("\n== ratio to the one-reading bound by seed (default rig, 30 simulated min each)")
    print(f"{'model':<14}" + "".join(f"{f'seed {s}':>11}" for s in seeds) + f"{'target':>9}  met")
    for i, row in enumerate(runs[0]["rows"]):
        ratios = [r["rows"][i]["ratio"] for r in runs]
        target = TARGET[row["model"].split("+")[0]]
        met = "yes" if all(x <= target for x in ratios) else "NO"
        cells = "".join(f"{x:>10.2f}×" for x in ratios)
        print(f"{row['model']:<14}{cells}{target:>8.1f}×  {met}")


def part_mc(work: Path) -> None:
    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.field import field_mT
    from joint_calib.rotations import geodesic_angle_matrix
    from joint_calib.train.bound import bound_at, noise_for_dataset
    from joint_calib.train.data import rows_from_dataset
    from joint_calib.train.model_dir import load_model
    from joint_calib.train.references import scored_rows

    ds = load_dataset(session(work, "default-30min", 1800, 11))
    model_dir = work / "main-models" / "physics"
    if not (model_dir / "metrics.json").exists():
        train_all(jobs_for(ds.path, work / "main-models", 0, ["physics"], fit_seconds=60.0), 1)
    model, _ = load_model(model_dir)
    est = model.estimator
    noise = noise_for_dataset(ds)
    sub, idx = scored_rows(rows_from_dataset(ds), "test")
    pick = idx[np.linspace(0, len(idx) - 1, 30).round().astype(int)]
    rot = sub.rotation[pick].astype(np.float64)
    draws = 400
    print("\n== the bound checked by a Monte Carlo of the physics estimator (noise only)")
    print(f"{'noise':>8}{'bound RMS °':>13}{'MC RMS °':>10}{'MC/bound':>10}")
    figures = []
    for factor in (1.0, 2.0):
        sigma = noise.sigma_mT * factor
        rng = np.random.default_rng(int(factor * 10))
        clean = field_mT(est.geometry, rot)
        y = clean[:, None] + sigma * rng.normal(size=(len(rot), draws) + clean.shape[1:])
        truth = np.repeat(rot, draws, axis=0)
        est.sigma_mT = sigma
        usable = np.ones((len(truth), clean.shape[1]), bool)
        usable = np.ones((len(truth), clean.shape[1]), bool)
        sol = est.solve(y.reshape(-1, *clean.shape[1:]), usable, truth.copy())
        mc = math.degrees(math.sqrt(np.mean(geodesic_angle_matrix(sol.rotation, truth) ** 2)))
        b = bound_at(est.geometry, rot, noise.scaled(factor)).rms_rad
        bound = math.degrees(math.sqrt(np.mean(b**2)))
        figures.append((bound, mc))
        print(f"{factor:>7g}×{bound:>13.4f}{mc:>10.4f}{mc / bound:>10.3f}")
    print(f"doubling the noise: bound ×{figures[1][0] / figures[0][0]:.3f}, "
          f"Monte Carlo ×{figures[1][1] / figures[0][1]:.3f}")  # fmt: skip


def region_split(work: Path) -> Path:
    """The 30-min dataset re-split: test = q2 below its 15th percentile (absent from train)."""
    from joint_calib.calibrate.dataset import load_dataset, write_dataset

    out = work / "extrapolation-dataset"
    if (out / "meta" / "info.json").exists():
        return out
    ds = load_dataset(session(work, "default-30min", 1800, 11))
    f = ds.frames.sort_values(["episode_index", "frame_index"]).reset_index(drop=True)
    q2 = f["q2"].to_numpy()
    region = q2 < np.nanquantile(q2, 0.15)
    split = np.where(region, "test", "train").astype(object)
    rest = np.flatnonzero(~region)
    split[rest[int(0.82 * len(rest)) :]] = "val"  # a time block of the trained region
    # guard: a second either side of every change of split
    change = np.flatnonzero(split[1:] != split[:-1])
    guard = np.zeros(len(f), bool)
    for c in change:
        guard[max(0, c - 64) : c + 66] = True
    split[guard] = "guard"
    f["split"] = split
    keep = ("joint", "rig", "source_logs", "calibration")
    info = {k: v for k, v in ds.info.to_json_dict().items() if k in keep}
    info["split"] = {"kind": "region", "rule": "test: q2 below its 15th percentile"}
    write_dataset(out, f, info)
    return out


def part_extrapolation(
    work: Path, minutes: float, workers: int, threads: int, only: list[str] | None = None
) -> None:
    from scipy.spatial import cKDTree

    from joint_calib.calibrate.dataset import load_dataset

    ds_path = region_split(work)
    ds = load_dataset(ds_path)
    f = ds.frames
    quat = f[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy().copy()
    quat *= np.sign(quat[:, 3:4] + 1e-12)
    tr, te = quat[f["split"] == "train"], quat[f["split"] == "test"]
    d, _ = cKDTree(tr).query(te, k=1)
    far = float(np.mean(np.degrees(4 * np.arcsin(np.clip(d / 2, 0, 1))) > 5.0))
    kinds = ["physics", "mlp", "lstm", "dvbf", "mlp+physics", "lstm+physics", "dvbf+physics"]
    kinds = [k for k in kinds if only is None or k in only]
    jobs = jobs_for(ds_path, work / "extrapolation-models", minutes, kinds)
    metrics = train_all(jobs, workers, threads)
    print("\n== extrapolation: test = q2 below its 15th percentile, absent from train "
          f"({100 * far:.0f} % of test poses farther than 5° from every train pose)")  # fmt: skip
    print(f"{'model':<14}{'in region (val) °':>19}{'outside (test) °':>18}{'ratio':>8}")
    for k, m in zip(kinds, metrics, strict=True):
        a, b = _rmse(m["val"]), _rmse(m["test"])
        target = "  (target ≤ 2×)" if k == "physics" else ""
        print(f"{k:<14}{a:>19.3f}{b:>18.3f}{b / a:>7.2f}×{target}")


def part_small(
    work: Path, minutes: float, workers: int, threads: int, only: list[str] | None = None
) -> None:
    from joint_calib.rig import default_rig_path

    legacy = default_rig_path().parent / "sim-roboy-legacy.toml"
    rig = "sim-roboy-legacy" if legacy.exists() else None
    name = "legacy-90s" if rig else "default-90s"
    ds = session(work, name, 90, 5, rig)
    kinds = [k for k in ["physics", "mlp", "lstm", "dvbf"] if only is None or k in only]
    jobs = jobs_for(ds, work / f"{name}-models", minutes, kinds, search=4)
    metrics = train_all(jobs, workers, threads)
    which = "the legacy preset (TLV493D 8-bit, 1.56 mT steps, 3 sensors)" if rig else "default rig"
    print(f"\n== small data: 90 simulated s of {which}, learned models with --search 4 in ≤ "
          f"{minutes:g} min")  # fmt: skip
    print(f"{'model':<10}{'RMSE °':>9}{'kNN °':>9}{'beats kNN':>11}{'bound °':>9}{'train s':>9}")
    for k, m in zip(kinds, metrics, strict=True):
        r = _row(k, m)
        beat = "yes" if r["rmse"] < r["knn"] else "NO"
        print(f"{k:<10}{r['rmse']:>9.3f}{r['knn']:>9.3f}{beat:>11}{r['bound']:>9.3f}"
              f"{r['seconds']:>9.0f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/jc_estimators"))
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--jobs", type=int, default=2, help="trainings at a time")
    ap.add_argument(
        "--threads", type=int, default=None, help="torch threads per training (default: cores/jobs)"
    )
    ap.add_argument("--parts", default="main,mc,extrapolation,small")
    ap.add_argument(
        "--seeds",
        default=str(MAIN_SEED),
        help="the main part's sessions, comma-separated (one 30-min session each)",
    )
    ap.add_argument(
        "--kinds",
        default=None,
        help="the models to train (default: every kind a part has), comma-separated",
    )
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    parts = args.parts.split(",")
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.jobs)
    print(f"start: {uptime()}")
    print(f"trainings: {args.jobs} at a time, {threads} torch thread(s) each")
    t = time.perf_counter()
    only = [k for k in args.kinds.split(",") if k] if args.kinds else None
    if "main" in parts:
        kinds = [k for k in (args.kinds or ",".join(MAIN_KINDS)).split(",") if k]
        seeds = [int(x) for x in args.seeds.split(",") if x]
        runs = [part_main(args.work, args.minutes, args.jobs, threads, s, kinds) for s in seeds]
        if len(runs) > 1:
            print_seeds(runs)
    if "mc" in parts:
        part_mc(args.work)
    if "extrapolation" in parts:
        part_extrapolation(args.work, args.minutes, args.jobs, threads, only)
    if "small" in parts:
        part_small(args.work, args.minutes, args.jobs, threads, only)
    print(f"\nend: {uptime()}; {time.perf_counter() - t:.0f} s in all")


if __name__ == "__main__":
    main()
