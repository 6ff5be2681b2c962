"""The physics model calibrating itself: figures for a joint built off its drawing.

A legacy-style joint (``sim-roboy-legacy``: three TLV493D in 8-bit mode, 1.56 mT steps) whose
magnets are moved by up to 3 mm and turned by up to 5°, whose sensors carry offsets of up to
2 mT, gains off by up to 5 % and a cross-axis coupling of up to 1 %; readings from the field
model plus 0.1 mT noise, quantised. Ten simulated minutes at 65 Hz, then ``train --model physics``
(a) from the nominal layout (the dataset's rig), (b) with no layout at all (a dataset without a
rig), (c) with ``--rig sim-roboy-legacy`` on that rig-less dataset; the test RMSE against the
bound from the TRUE geometry and against kNN on the same rows. Then every legacy-style log in
recordings/ through import/align and ``train --model physics``.

    python tests/benchmarks/bench_physics_selfcal.py [--seconds 600] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def run(*args: str) -> subprocess.CompletedProcess:
    t = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "joint_calib", *map(str, args)], capture_output=True, text=True
    )
    took = time.monotonic() - t
    print(f"$ joint-calib {' '.join(map(str, args))}  ({took:.0f} s, rc {p.returncode})")
    for line in (p.stderr.strip().splitlines())[-14:]:
        print("   ", line)
    return p


def standing(model: Path) -> dict:
    m = json.loads((model / "metrics.json").read_text())
    refs = m["references"]
    base = {b["name"]: b["accuracy"]["geodesic_deg"]["rmse"] for b in refs["baselines"]}
    return {
        "test_rmse_deg": m["test"]["geodesic_deg"]["rmse"],
        "knn_deg": base.get("knn"),
        "train_mean_deg": base.get("train-mean"),
        "bound_row_deg": refs.get("bound", {}).get("rms_deg"),
        "bound_layout": refs.get("bound", {}).get("geometry"),
        "train_seconds": m["train_seconds"],
        "layout": m.get("fit_report", {}).get("layout"),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_physics"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip", default="", help="comma list of parts to skip: a,b,c,logs")
    a = ap.parse_args()
    skip = set(a.skip.split(","))
    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.field import Geometry
    from joint_calib.rig import load_rig
    from joint_calib.train.bound import ReadingNoise, bound_at
    from joint_calib.train.data import rows_from_dataset
    from joint_calib.train.references import scored_rows
    from tests.physics_data import built_off_drawing, make_physics_dataset

    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    rig = load_rig("sim-roboy-legacy")
    true = built_off_drawing(Geometry.from_rig(rig), np.random.default_rng(a.seed))
    results: dict = {}
    for name, with_rig in (("with-rig", True), ("no-rig", False)):
        path = out / f"ds-{name}"
        if not path.exists():
            make_physics_dataset(
                path, a.seconds, rig=rig, with_rig=with_rig, geometry=true, seed=a.seed + 10
            )
    ds = load_dataset(out / "ds-with-rig")
    sub, idx = scored_rows(rows_from_dataset(ds), "test")
    noise = ReadingNoise.constant(3, 0.1, rig.magnetic.lsb_mT, "the simulated noise and step")
    b = bound_at(true, sub.rotation[idx].astype(np.float64), noise, sub.ok[idx])
    true_bound = math.degrees(math.sqrt(np.mean(b.rms_rad[np.isfinite(b.rms_rad)] ** 2)))
    print(f"bound from the TRUE geometry on the {len(idx)} test rows: {true_bound:.3f}°")
    results["true_bound_deg"] = true_bound
    parts = {
        "a": ("with-rig", ()),
        "b": ("no-rig", ()),
        "c": ("no-rig", ("--rig", "sim-roboy-legacy")),
    }
    for part, (dsname, extra) in parts.items():
        if part in skip:
            continue
        model = out / f"physics-{part}"
        p = run("train", out / f"ds-{dsname}", "--model", "physics", "-o", model, "--force", *extra)
        if p.returncode == 0:
            s = standing(model)
            s["over_true_bound"] = s["test_rmse_deg"] / true_bound
            results[part] = s
            print("   ", json.dumps(s))
        else:
            results[part] = {"refused": p.stderr.strip().splitlines()[-1]}
    if "logs" not in skip:
        logs = {"legacy.mcap": ROOT / "recordings/legacy.mcap"}
        rviz = out / "legacy-rviz.mcap"
        run("import", ROOT / "recordings/legacy-rviz.log", "-o", rviz, "--force")
        logs["legacy-rviz.log"] = rviz
        for name, log in logs.items():
            dsp, model = out / f"ds-{name}", out / f"physics-{name}"
            run("align", log, "-o", dsp, "--force")
            p = run("train", dsp, "--model", "physics", "-o", model, "--force")
            if p.returncode == 0:
                results[name] = standing(model)
                print("   ", json.dumps(results[name]))
            else:
                results[name] = {"refused": p.stderr.strip().splitlines()[-1]}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
