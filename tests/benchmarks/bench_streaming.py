"""Streaming inference speed: one reading at a time on ONE CPU thread, per model and backend.

    python tests/benchmarks/bench_streaming.py [--models /tmp/jc_bench/models] [--readings 5000]
    python tests/benchmarks/bench_streaming.py --physics-only [--physics DIR] [--readings 3000]

For each of mlp, lstm, dvbf: :class:`joint_calib.train.streaming.JointEstimator` with the numpy \
engines (the
default path) and with plain torch modules, plus the exported ONNX graph in onnxruntime, each fed
readings one by one (a mix of clean, flagged and NaN readings): p50 / p99 / max latency and the
sustained rate. Uses trained models from ``--models`` when present (``bench_train.py`` writes
them); otherwise freshly initialised ones of the default architecture — latency does not depend
on the weights. Baselines beside: issue #4's target (LSTM >= 1000 Hz, p99 <= 2 ms) and the paper's
37 Hz.

The physics model (``--physics DIR``, else one trained here on a 60 s simulated session of the
default rig: collect, align, train --model physics) on a simulated trajectory of the default
rig: the streaming engine (tracked Gauss–Newton steps on the closed-form field, the full fit on a
reset or a poor fit) and the batch solver one reading at a time (the engine before, now
``backend="torch"``), interleaved reading by reading in one process: p50 / p99 / max wall
latency and CPU time per reading; the cost of a reading right after a reset; and the median
geodesic error of the streamed estimates against the simulator's truth beside the batch path's
(what ``evaluate`` runs) on the same readings. Issue #29's line: p99 <= 2 ms, accuracy within
5 %.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from joint_calib.train.export import export_model
from joint_calib.train.model_config import ModelConfig
from joint_calib.train.model_dir import load_model
from joint_calib.train.registry import build as build_model
from joint_calib.train.streaming import JointEstimator
from joint_calib.train.synthetic import make_synthetic_dataset

PAPER_HZ = 37.0


def _models(models_dir: Path | None) -> dict[str, tuple[torch.nn.Module, ModelConfig, str]]:
    out = {}
    tmp = Path(tempfile.mkdtemp(prefix="jc_bench_stream_"))
    ds = None
    for kind in ("mlp", "lstm", "dvbf"):
        d = models_dir / kind if models_dir else None
        if d is not None and (d / "config.json").exists():
            model, config = load_model(d)
            out[kind] = (model, config, f"trained ({d})")
            continue
        if ds is None:
            ds = make_synthetic_dataset(tmp / "syn", seconds=20)
        from joint_calib.train.data import Normalisation

        torch.manual_seed(0)
        model = build_model(kind, ds.sensor_count, Normalisation.from_dataset(ds)).eval()
        # the three fields the streaming estimator reads (an untrained model has no directory)
        config = ModelConfig.model_construct(sensor_count=ds.sensor_count, euler="xyz", model=kind)
        out[kind] = (model, config, "untrained, default architecture")
    return out


def _readings(
    n: int, s: int, mean: np.ndarray, std: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    field = (mean + std * rng.normal(size=(n, s, 3))).astype(np.float32)
    ok = rng.random((n, s)) > 0.02
    field[rng.random(n) < 0.005, rng.integers(s)] = np.nan
    target = rng.normal(size=(n, 3)).astype(np.float32)
    return field, ok, target


def _time(fn, n: int, warmup: int = 300) -> dict[str, float]:
    for i in range(warmup):
        fn(i)
    lat = np.empty(n)
    t_all = time.perf_counter()
    for i in range(n):
        t = time.perf_counter()
        fn(warmup + i)
        lat[i] = time.perf_counter() - t
    total = time.perf_counter() - t_all
    return {
        "p50_ms": np.percentile(lat, 50) * 1e3,
        "p99_ms": np.percentile(lat, 99) * 1e3,
        "max_ms": lat.max() * 1e3,
        "hz": n / total,
    }


def _onnx_stream(model, config, path: Path, field, ok, target):
    import onnxruntime as ort

    export_model(model, path, "onnx")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    if model.kind == "dvbf":
        state = {
            "z": np.zeros((1, model.latent), np.float32),
            "started": np.zeros((1, 1), np.float32),
            "u": np.full((1, 3), np.nan, np.float32),
        }

        def step(i):
            z_mean, _, _, rot = sess.run(
                None,
                {
                    "field_mT": field[i][None],
                    "ok": ok[i][None].astype(np.float32),
                    "target_prev": state["u"],
                    "z_prev": state["z"],
                    "started": state["started"],
                },
            )
            state["z"], state["started"][:] = z_mean, 1.0
            state["u"] = target[i][None]
            return rot

        return step
    w = model.window
    buf_f = np.zeros((1, w) + field.shape[1:], np.float32)
    buf_o = np.zeros((1, w, field.shape[1]), np.float32)

    def step(i):
        buf_f[0, :-1], buf_o[0, :-1] = buf_f[0, 1:], buf_o[0, 1:]
        buf_f[0, -1], buf_o[0, -1] = field[i], ok[i]
        return sess.run(None, {"field_mT": buf_f, "ok": buf_o})[1]

    return step


def _physics_model(path: Path | None) -> Path:
    """A physics model directory: ``path``, else one trained on a small simulated session."""
    import subprocess
    import sys

    if path is not None and (path / "config.json").exists():
        return path
    work = Path(tempfile.mkdtemp(prefix="jc_bench_physics_"))
    log, ds, out = work / "session.mcap", work / "dataset", work / "physics"
    for cmd in (
        ["collect", "--duration", "60", "--seed", "1", "--speed", "max", "--force", "-o", log],
        ["align", log, "--force", "-o", ds],
        ["train", ds, "--model", "physics", "--force", "--quiet", "-o", out],
    ):
        p = subprocess.run(
            [sys.executable, "-m", "joint_calib", *map(str, cmd)], capture_output=True, text=True
        )
        if p.returncode != 0:
            sys.exit(f"{cmd[0]} failed: {p.stderr}")
    return out


def _stats(ns: list[int]) -> dict[str, float]:
    lat = np.asarray(ns, float) / 1e6
    return {
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "mean_ms": float(lat.mean()),
    }


def bench_physics(model_dir: Path, readings: int, seed: int = 9) -> None:
    """Before (the batch solver per reading) and after (the streaming engine), interleaved."""
    from joint_calib.collect.sim import simulate
    from joint_calib.rig import load_rig
    from joint_calib.rotations import geodesic_angle_matrix, quat_to_matrix

    model, config = load_model(model_dir)
    rig = load_rig()
    run = simulate(rig, seed, readings / rig.magnetic.rate_hz + 1.0)
    field = np.asarray(run.magnetic.field_mT[:readings], np.float32)
    ok = (np.asarray(run.magnetic.status[:readings]) == 0) & np.isfinite(field).all(axis=-1)
    truth = quat_to_matrix(np.asarray(run.magnetic.truth.quat[:readings], float))
    n = len(field)
    t0 = time.perf_counter()
    after = JointEstimator(model, config, threads=1)
    t_load = time.perf_counter() - t0
    before = JointEstimator(model, config, threads=1, backend="torch")
    wall: dict[str, list[int]] = {"before": [], "after": []}
    cpu: dict[str, list[int]] = {"before": [], "after": []}
    rot = {"before": np.empty((n, 3, 3)), "after": np.empty((n, 3, 3))}
    for i in range(n):
        # alternate which goes first, so neither always runs on a warmer cache
        order = (("before", before), ("after", after))
        for name, est in order if i % 2 else order[::-1]:
            c, t = time.thread_time_ns(), time.perf_counter_ns()
            e = est.update(field[i], ok[i])
            wall[name].append(time.perf_counter_ns() - t)
            cpu[name].append(time.thread_time_ns() - c)
            rot[name][i] = e.rotation
    # right after a reset (a first reading, a gap): the full fit from the start table
    reset: dict[str, list[int]] = {"before": [], "after": []}
    for i in range(0, n, max(n // 200, 1)):
        for name, est in (("before", before), ("after", after)):
            est.update(field[i - 1], ok[i - 1])
            est.reset()
            t = time.perf_counter_ns()
            est.update(field[i], ok[i])
            reset[name].append(time.perf_counter_ns() - t)
    # an unflagged sensor off by 20 mT for 300 readings (a frozen or spiking sensor the reading
    # check has not flagged): each reading is refitted without it
    off: dict[str, list[int]] = {"before": [], "after": []}
    bad = field[: min(n, 300)].copy()
    bad[:, min(2, field.shape[1] - 1)] += np.float32(20.0 / np.sqrt(3.0))
    for est in (before, after):
        est.reset()
    for i in range(len(bad)):
        for name, est in (("before", before), ("after", after)):
            t = time.perf_counter_ns()
            est.update(bad[i], ok[i])
            off[name].append(time.perf_counter_ns() - t)
    batch = model.solve_rows(field.astype(float), ok, np.zeros(n, int)).rotation
    engine = after._engine
    print(
        f"\nphysics model {model_dir}: {n} readings of a simulated trajectory (seed {seed}), one "
        f"thread; load average {os.getloadavg()[0]:.2f}; engine set-up (start table, k-d trees) "
        f"{t_load * 1e3:.0f} ms at load"
    )
    print(f"  {'path':44} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'cpu p50':>8} {'cpu p99':>8}")
    label = {
        "before": "before: batch solver per reading (torch bk.)",
        "after": "after: streaming engine (default)",
    }
    for name in ("before", "after"):
        w, c = _stats(wall[name]), _stats(cpu[name])
        print(
            f"  {label[name]:44} {w['p50_ms']:8.3f} {w['p99_ms']:8.3f} {w['max_ms']:8.2f} "
            f"{c['p50_ms']:8.3f} {c['p99_ms']:8.3f}"
        )
    for name in ("before", "after"):
        r = _stats(reset[name])
        print(
            f"  {name:6} first reading after a reset ({len(reset[name])}×): p50 "
            f"{r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.2f} ms"
        )
    for name in ("before", "after"):
        r = _stats(off[name])
        print(
            f"  {name:6} one sensor off by 20 mT, unflagged ({len(off[name])} readings): p50 "
            f"{r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.2f} ms"
        )
    print(
        f"  after: {engine.fast_fits} readings by the tracked steps, {engine.full_fits} by the "
        "full fit (resets included)"
    )
    err = {k: np.degrees(geodesic_angle_matrix(v, truth)) for k, v in rot.items()}
    err["batch"] = np.degrees(geodesic_angle_matrix(batch, truth))
    agree = np.degrees(geodesic_angle_matrix(rot["after"], batch))
    print(
        f"  median geodesic error vs the simulator's truth: batch (evaluate's path) "
        f"{np.median(err['batch']):.4f}°, streamed before {np.median(err['before']):.4f}°, "
        f"after {np.median(err['after']):.4f}° (after / batch = "
        f"{np.median(err['after']) / np.median(err['batch']):.4f}); streamed after vs batch: "
        f"max {agree.max():.2e}°"
    )
    a = _stats(wall["after"])
    verdict = "PASS" if a["p99_ms"] <= 2.0 else "FAIL"
    print(f"  issue #29: physics p99 <= 2 ms per reading -> {verdict} ({a['p99_ms']:.3f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--models", type=Path, default=Path("/tmp/jc_bench/models"))
    ap.add_argument("--readings", type=int, default=5000)
    ap.add_argument("--physics", type=Path, default=None, help="a physics model directory")
    ap.add_argument("--physics-only", action="store_true", help="only the physics section")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(
        "one CPU thread (torch.set_num_threads(1), onnxruntime intra_op=1); machine has "
        f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} at start"
    )
    bench_physics(_physics_model(args.physics), min(args.readings, 3000))
    if args.physics_only:
        return
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="jc_bench_onnx_"))
    for kind, (model, config, origin) in _models(args.models).items():
        s = config.sensor_count
        n = args.readings + 300
        field, ok, target = _readings(n, s, model.pre.mag_mean.numpy(), model.pre.mag_std.numpy())
        for backend in ("numpy", "torch"):
            est = JointEstimator(model, config, threads=1, backend=backend)
            r = _time(
                lambda i, est=est, f=field, o=ok, u=target: est.update(f[i], o[i], u[i]),
                args.readings,
            )
            rows.append((kind, f"JointEstimator[{backend}]", origin, r))
        r = _time(
            _onnx_stream(model, config, tmp / f"{kind}.onnx", field, ok, target), args.readings
        )
        rows.append((kind, "onnxruntime graph only", origin, r))
    print(
        f"\n{'model':6} {'path':28} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
        f"{'rate Hz':>9}   weights"
    )
    for kind, path, origin, r in rows:
        print(
            f"{kind:6} {path:28} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['max_ms']:8.2f} "
            f"{r['hz']:9.0f}   {origin}"
        )
    lstm = next(r for k, p, _, r in rows if k == "lstm" and p == "JointEstimator[numpy]")
    verdict = "PASS" if lstm["hz"] >= 1000 and lstm["p99_ms"] <= 2.0 else "FAIL"
    print(
        f"\nbaseline: issue #4 target LSTM >= 1000 Hz and p99 <= 2 ms on one thread -> {verdict} "
        f"({lstm['hz']:.0f} Hz, p99 {lstm['p99_ms']:.3f} ms); the paper ran at {PAPER_HZ:.0f} Hz "
        f"(x{lstm['hz'] / PAPER_HZ:.0f}). The ONNX row is the graph alone (no "
        "quaternion/Euler conversion)."
    )


if __name__ == "__main__":
    main()
