"""The physics model calibrating itself: figures for a joint built off its drawing.

A legacy-style joint (``sim-roboy-legacy``: three TLV493D in 8-bit mode, 1.56 mT steps) whose
magnets are moved by up to 3 mm and turned by up to 5°, whose sensors carry offsets of up to
2 mT, gains off by up to 5 % and a cross-axis coupling of up to 1 %; readings from the field
model plus 0.1 mT noise, quantised. Ten simulated minutes at 65 Hz, then ``train --model physics``
(a) from the nominal layout (the dataset's rig), (b) with no layout at all (a dataset without a
rig), (c) with ``--rig sim-roboy-legacy`` on that rig-less dataset; the test RMSE against the
bound from the TRUE geometry and against kNN on the same rows. Then every legacy-style log in
recordings/ through import/align and ``train --model physics``.

Then the issue's must-shows through the whole CLI (parts ``lab`` and ``lab-norig``): the legacy
preset collected with ``[sim.imperfections]`` (magnets moved ≤ 3 mm, turned ≤ 5°, offsets
≤ 2 mT, gains ±5 %) and its random mounting rotations, written as the robot's rviz text log,
imported (``lab``: ``--rig sim-roboy-legacy``, the nominal layout; ``lab-norig``: no rig, no
layout at all), aligned, ``train --model physics``. ``lab`` judges the mounting rotations in the
ball frame the drawing best fits to the true magnets (``ball_frame_turn``: the one frame the
readings identify) and raw, and physics against the bound from the TRUE geometry on the same test
rows; ``lab-norig`` against kNN on the same rows, and the frame the model says it works in.

Then (part ``short``) two 90 s legacy text logs with no rig, one where the joint barely moves.

    python tests/benchmarks/bench_physics_selfcal.py [--seconds 600] [--out DIR] [--skip a,b,c,logs]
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


def perturbed_legacy_preset() -> str:
    """The legacy preset's text with the issue's imperfections: magnets moved ≤ 3 mm and turned
    ≤ 5°, sensors offset ≤ 2 mT, gains ±5 %."""
    preset = (ROOT / "joint_calib/rigs/sim-roboy-legacy.toml").read_text()
    imp = preset[preset.index("[sim.imperfections]") :]
    return preset.replace(
        imp,
        "[sim.imperfections]\nmagnet_displacement_m = 0.003\nmagnet_turn_deg = 5.0\n"
        "sensor_offset_mT = 2.0\nsensor_gain = 0.05\n",
    )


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


def _deg(a, b) -> float:
    return float(np.degrees((a.inv() * b).magnitude()))


def per_row(model: Path, ds_path: Path) -> tuple:
    """The model's test predictions, the test rows and their indices (scored_rows)."""
    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.train.data import rows_from_dataset
    from joint_calib.train.model_dir import load_model
    from joint_calib.train.physics_family import PHYSICS
    from joint_calib.train.references import scored_rows

    sub, idx = scored_rows(rows_from_dataset(load_dataset(ds_path)), "test")
    est, _ = load_model(model)
    pred = PHYSICS.predict(est, sub, np.zeros(len(sub), dtype=np.int64), idx)
    return pred.rotation[idx], sub, idx


def lab_parts(out: Path, seconds: float, seed: int, skip: set[str]) -> dict:
    from scipy.spatial.transform import Rotation, Slerp

    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.calibrate.mounting import ball_frame_turn, magnets_turned
    from joint_calib.collect.log_format import read_log
    from joint_calib.field import Geometry
    from joint_calib.rig import load_rig
    from joint_calib.rotations import euler_to_quat, geodesic_angle_matrix
    from joint_calib.train.bound import ReadingNoise, bound_at

    res: dict = {}
    perturbed = perturbed_legacy_preset()
    rig_file = out / "perturbed-legacy.toml"
    rig_file.write_text(perturbed)
    mcap, text = out / "lab.mcap", out / "lab.log"
    if not mcap.exists():
        run("collect", "--rig", rig_file, "--duration", seconds, "--speed", "max", "--seed", seed,
            "-o", mcap)  # fmt: skip
    subprocess.run([sys.executable, "-m", "joint_calib.collect.text_log", str(mcap), "-o",
                    str(text), "--style", "rviz"], check=True, capture_output=True)  # fmt: skip
    sim = read_log(mcap, topics=[]).meta_json("sim_truth")
    rig = load_rig("sim-roboy-legacy")
    nominal = Geometry.from_rig(rig)
    true = Geometry.from_dict(sim["imperfections"]["geometry"])
    r_true = Rotation.identity() if true is None else ball_frame_turn(nominal, true)
    lab_geometry = magnets_turned(true, r_true.inv())  # the true joint in the lab's ball frame
    x_true = Rotation.from_quat(sim["mount_base_quat"])
    y_true = Rotation.from_quat(sim["mount_moving_quat"])
    noise = ReadingNoise.constant(3, 0.1, rig.magnetic.lsb_mT, "the simulated noise and step")
    shift = np.linalg.norm(true.magnet_position_m - nominal.magnet_position_m, axis=1)
    turn = Rotation.from_matrix(true.magnet_rotation @ np.swapaxes(nominal.magnet_rotation, 1, 2))
    res["lab_truth"] = {
        "magnet_shift_mm": (1e3 * shift).round(2).tolist(),
        "magnet_turn_deg": np.degrees(turn.magnitude()).round(2).tolist(),
        "ball_frame_turn_deg": float(np.degrees(r_true.magnitude())),
        "sensor_offset_mT_max": float(np.abs(true.sensor_offset_mT).max()),
        "sensor_gain_off_max": float(np.abs(true.sensor_gain - 1).max()),
    }
    print("truth:", json.dumps(res["lab_truth"]))
    for part, rig_args in (("lab", ("--rig", "sim-roboy-legacy")), ("lab-norig", ())):
        if part in skip:
            continue
        log, ds_path, model = out / f"{part}-imp.mcap", out / f"ds-{part}", out / f"physics-{part}"
        p = run("import", text, "-o", log, "--force", *rig_args)
        frame_note = [ln for ln in p.stderr.splitlines() if "ground truth frame" in ln]
        p = run("align", log, "-o", ds_path, "--force")
        aligned = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ""
        info = json.loads((ds_path / "meta/info.json").read_text())
        r: dict = {"import_frame_note": frame_note[:1], "align_says": aligned,
                   "dataset_frame": info["ground_truth"].get("frame")}  # fmt: skip
        if part == "lab":
            m = info["calibration"]["logs"][0]["mounting"]
            fit = m.get("field_fit") or {}
            x_est, y_est = (
                Rotation.from_quat(m["mount_base_quat"]),
                Rotation.from_quat(m["mount_moving_quat"]),
            )
            r_fit = Rotation.from_rotvec(np.radians(fit.get("ball_frame_turn_deg", [0, 0, 0])))
            r |= {
                "X_error_deg": _deg(x_true, x_est),
                "Y_error_deg_ball_frame": _deg(r_true.inv() * y_true, y_est),
                "Y_raw_error_deg": _deg(y_true, r_fit * y_est),
                "Y_std_deg": m.get("mount_moving_std_deg"),
                "fitted_ball_frame_turn_deg": float(np.degrees(r_fit.magnitude())),
                "layout_fitted": fit.get("layout_fitted"),
            }
            # aligned ground truth against the simulator's joint orientation in the lab frame
            lg = read_log(mcap, topics=["/sim/tracker_truth"])
            tt = lg.stream("/sim/tracker_truth")
            t, first = np.unique(tt.log_time_ns, return_index=True)
            joint = Rotation.from_quat(euler_to_quat(tt["q"], sim["euler"]))[first] * r_true
            f = load_dataset(ds_path).frames
            ft = f["time_ns"].to_numpy()
            ok = f["gt_valid"].to_numpy() & (ft >= t[0]) & (ft <= t[-1])
            got = Rotation.from_quat(f[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy()[ok])
            err = np.degrees((got.inv() * Slerp(t, joint)(ft[ok])).magnitude())
            r["aligned_gt_error_deg_median"] = float(np.median(err))
        p = run("train", ds_path, "--model", "physics", "-o", model, "--force")
        if p.returncode != 0:
            r["refused"] = p.stderr.strip().splitlines()[-1]
            res[part] = r
            continue
        r |= standing(model)
        r["beats_knn"] = r["test_rmse_deg"] < r["knn_deg"]  # evaluate's rows: the same for both
        r["train_says"] = [
            ln for ln in p.stderr.splitlines() if "no layout" in ln or "frame" in ln
        ][:3]
        cfg = json.loads((model / "config.json").read_text())
        r["model_frame"] = cfg.get("dataset", {}).get("ground_truth_frame")
        rot_hat, sub, idx = per_row(model, ds_path)
        e = np.degrees(geodesic_angle_matrix(rot_hat, sub.rotation[idx].astype(np.float64)))
        r["test_rows"] = int(len(idx))
        r["physics_rmse_deg_all_rows"] = float(np.sqrt(np.mean(e**2)))
        if part == "lab":
            b = bound_at(lab_geometry, sub.rotation[idx].astype(np.float64), noise, sub.ok[idx])
            fin = np.isfinite(b.rms_rad)
            bound = float(np.degrees(np.sqrt(np.mean(b.rms_rad[fin] ** 2))))
            phys = float(np.sqrt(np.mean(e[fin] ** 2)))
            r |= {
                "rows_with_a_bound": int(fin.sum()),
                "true_bound_deg": bound,
                "physics_rmse_deg_rows_with_a_bound": phys,
                "over_true_bound": phys / bound,
                "physics_rmse_deg_rows_without": float(np.sqrt(np.mean(e[~fin] ** 2)))
                if (~fin).any() else None,
            }  # fmt: skip
        res[part] = r
        print("   ", json.dumps(r))
    return res


def short_parts(out: Path, seed: int) -> dict:
    """Must-show (c): legacy-style text logs of 90 s with no rig (a tracker's frame, no layout),
    one where the joint moves and one where it barely does (``max_speed`` 0.003 rad/s): physics
    beats kNN on the same test rows or says in one line why it cannot be fitted."""
    res: dict = {}
    perturbed = perturbed_legacy_preset()
    still = perturbed.replace("max_speed = 0.6 ", "max_speed = 0.003 ")
    assert still != perturbed
    for part, text in (("90s", perturbed), ("90s-still", still)):
        rig_file = out / f"{part}.toml"
        rig_file.write_text(text)
        mcap, log = out / f"{part}.mcap", out / f"{part}.log"
        imp_log, ds_path, model = (
            out / f"{part}-imp.mcap",
            out / f"ds-{part}",
            out / f"physics-{part}",
        )
        run("collect", "--rig", rig_file, "--duration", 90, "--speed", "max", "--seed", seed,
            "-o", mcap, "--force", "--quiet")  # fmt: skip
        subprocess.run([sys.executable, "-m", "joint_calib.collect.text_log", str(mcap), "-o",
                        str(log), "--style", "rviz"], check=True, capture_output=True)  # fmt: skip
        run("import", log, "-o", imp_log, "--force")
        run("align", imp_log, "-o", ds_path, "--force")
        p = run("train", ds_path, "--model", "physics", "-o", model, "--force")
        if p.returncode != 0:
            res[part] = {"refused": p.stderr.strip().splitlines()[-1]}
        else:
            res[part] = standing(model)
            s = res[part]
            s["beats_knn"] = s["test_rmse_deg"] < s["knn_deg"]
            s["beats_train_mean"] = s["test_rmse_deg"] < s["train_mean_deg"]
        print("   ", json.dumps(res[part]))
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_physics"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--skip", default="", help="comma list of parts to skip: a,b,c,logs,lab,lab-norig,short"
    )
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
    if "short" not in skip:
        results |= short_parts(out, a.seed)
    if "lab" not in skip or "lab-norig" not in skip:
        results |= lab_parts(out, a.seconds, a.seed, skip)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
