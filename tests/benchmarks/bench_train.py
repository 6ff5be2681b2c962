"""Train MLP, LSTM and Fusion DVBF on 30 simulated minutes of the default rig; side by side.

    python tests/benchmarks/bench_train.py [--cache /tmp/jc_bench] [--lstm-minutes 5]
        [--mlp-minutes 3] [--dvbf-minutes 10] [--events 20]

Pipeline (cached in --cache; delete it to regenerate): ``record(load_rig(), …, duration_s=1800,
seed=11, speed="max")`` → ``joint_calib.calibrate.align.align_logs`` (calibrated clock offset \
and mounting
rotations, tracker ground truth, contiguous 70/15/15 splits with guard gaps) → one dataset. Each
model trains on the train split with a wall-clock budget (cosine learning-rate decay over it),
selected on val; figures are on the test split: the paper's MSE (rad², Euler angles), RMSE in
degrees, geodesic RMSE/median, training wall time; robustness to injected single-sample jumps
(the simulator's 20 mT spike size), frozen runs and error values, with the DVBF/LSTM ratio of the
peak output deviation on the same events; streaming latency on one thread.

Baselines beside: the paper (LSTM "MSE" 0.0362, DVBF 0.0382, 10 min vs 2.5 h of training, 37 Hz)
and issue #4's targets (LSTM test geodesic RMSE < 1° in < 5 min of training on this 2-core CPU).
Models are kept in CACHE/models/{mlp,lstm,dvbf} (bench_streaming.py uses them).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import torch

from joint_calib.calibrate.dataset import load_dataset
from joint_calib.train.data import rows_from_dataset
from joint_calib.train.evaluate import evaluate, peak_ratio
from joint_calib.train.training import TrainSettings, train_model

PAPER = {"lstm": {"mse": 0.0362, "train": "10 min"}, "dvbf": {"mse": 0.0382, "train": "2.5 h"}}


def dataset(cache: Path) -> Path:
    ds_dir = cache / "dataset_sim30min_seed11"
    if (ds_dir / "meta" / "info.json").exists():
        return ds_dir
    from joint_calib.calibrate.align import align_logs
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    log = cache / "sim30min_seed11.mcap"
    t = time.perf_counter()
    if not log.exists():
        record(load_rig(), log, duration_s=1800, seed=11, speed="max")
        print(f"recorded {log} in {time.perf_counter() - t:.0f} s")
    t = time.perf_counter()
    align_logs([log], ds_dir, workers=1)
    print(f"aligned {ds_dir} in {time.perf_counter() - t:.0f} s")
    return ds_dir


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--cache", type=Path, default=Path("/tmp/jc_bench"))
    ap.add_argument("--mlp-minutes", type=float, default=3.0)
    ap.add_argument(
        "--lstm-minutes",
        type=float,
        default=4.75,
        help="under 5 min including the last validation pass",
    )
    ap.add_argument("--dvbf-minutes", type=float, default=10.0)
    ap.add_argument("--events", type=int, default=20)
    ap.add_argument(
        "--retrain", action="store_true", help="Train again even if CACHE/models holds models."
    )
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(dataset(args.cache))
    rc = ds.info.row_counts
    print(
        f"dataset {ds.path}: {rc.total} rows (train {rc.train}, val {rc.val}, test "
        f"{rc.test}), gt valid {rc.gt_valid}; {os.cpu_count()} CPU cores, "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    rows = rows_from_dataset(ds)
    budgets = {"mlp": args.mlp_minutes, "lstm": args.lstm_minutes, "dvbf": args.dvbf_minutes}
    results = {}
    for kind, minutes in budgets.items():
        out = args.cache / "models" / kind
        if args.retrain or not (out / "metrics.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            load0 = os.getloadavg()[0]
            r = train_model(
                ds, out, TrainSettings(model=kind, max_minutes=minutes, seed=0), progress=True
            )
            train_s, epochs, stop = (
                r.metrics["train_seconds"],
                r.metrics["epochs_run"],
                r.metrics["stop_reason"],
            )
            model, config = r.model, r.config
            print(
                f"{kind}: trained {train_s:.0f} s, {epochs} epochs, stop {stop}, load average "
                f"{load0:.2f} → {os.getloadavg()[0]:.2f}"
            )
        else:
            from joint_calib.train.model_dir import load_model

            model, config = load_model(out)
            m = json.loads((out / "metrics.json").read_text())
            train_s, epochs, stop = m["train_seconds"], m["epochs_run"], m["stop_reason"]
        torch.set_num_threads(1)
        ev = evaluate(model, config, rows, "test", ds.euler, events_per_kind=args.events, seed=0)
        results[kind] = {"eval": ev, "train_s": train_s, "epochs": epochs, "stop": stop}

    def fig(kind, *keys):
        v = results[kind]["eval"]
        for k in keys:
            v = v[k]
        return v

    print(f"\ntest split, {fig('lstm', 'accuracy', 'frames')} scored frames (valid gt only)")
    print(f"{'':38}" + "".join(f"{k:>12}" for k in budgets) + "   paper (LSTM / DVBF)")
    lines = [
        (
            "MSE combined (rad², Euler angles)",
            ("accuracy", "mse_rad2", "combined"),
            '0.0362 / 0.0382 ("MSE", unit unclear)',
        ),
        ("RMSE q0 (deg)", ("accuracy", "rmse_deg", "q0"), ""),
        ("RMSE q1 (deg)", ("accuracy", "rmse_deg", "q1"), ""),
        ("RMSE q2 (deg)", ("accuracy", "rmse_deg", "q2"), ""),
        ("geodesic RMSE (deg)", ("accuracy", "geodesic_deg", "rmse"), ""),
        ("geodesic median (deg)", ("accuracy", "geodesic_deg", "median"), ""),
        ("geodesic p95 (deg)", ("accuracy", "geodesic_deg", "p95"), ""),
        (
            "spike peak deviation mean (deg)",
            ("robustness", "spike", "peak_deviation_deg", "mean"),
            "",
        ),
        (
            "spike error increase near event (deg)",
            ("robustness", "spike", "event_error_increase_deg"),
            "",
        ),
        (
            "frozen peak deviation mean (deg)",
            ("robustness", "frozen", "peak_deviation_deg", "mean"),
            "",
        ),
        (
            "error-value peak deviation mean (deg)",
            ("robustness", "error_value", "peak_deviation_deg", "mean"),
            "",
        ),
        ("stream p50 (ms, 1 thread)", ("speed", "latency_ms", "p50"), ""),
        ("stream p99 (ms, 1 thread)", ("speed", "latency_ms", "p99"), ""),
        ("stream sustained (Hz, 1 thread)", ("speed", "sustained_hz"), "37 Hz"),
    ]
    for label, keys, paper in lines:
        print(f"{label:38}" + "".join(f"{fig(k, *keys):12.4g}" for k in budgets) + f"   {paper}")
    print(
        f"{'training wall time (s)':38}"
        + "".join(f"{results[k]['train_s']:12.0f}" for k in budgets)
        + "   600 / 9000 s"
    )
    print(
        f"{'epochs (stop reason)':38}"
        + "".join(
            f"{str(results[k]['epochs']) + ' ' + results[k]['stop'][:5]:>12}" for k in budgets
        )
    )
    for kind in ("spike", "frozen", "error_value"):
        r = peak_ratio(results["dvbf"]["eval"], results["lstm"]["eval"], kind)
        if r:
            print(
                f"DVBF/LSTM peak output deviation, {kind:11}: mean-of-peaks ratio "
                f"{r['mean_peak_ratio']:.3f}, median per-event ratio {r['median_event_ratio']:.3f} "
                f"over {r['events']} events (paper's claim: well below 1)"
            )
    lstm_rmse = fig("lstm", "accuracy", "geodesic_deg", "rmse")
    ok = lstm_rmse < 1.0 and results["lstm"]["train_s"] < 300
    print(
        f"issue #4 target: LSTM test geodesic RMSE < 1° in < 5 min → {'PASS' if ok else 'FAIL'} "
        f"({lstm_rmse:.3f}° after {results['lstm']['train_s']:.0f} s)"
    )
    (args.cache / "bench_train.json").write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
