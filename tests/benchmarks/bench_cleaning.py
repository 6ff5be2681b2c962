"""Benchmark: the data-driven cleaning against the simulator's injected faults.

Prints, per log and fault kind, the share of readings injected and flagged as that kind, the
recall and the false flags on untouched readings, with what cleaning learned (step, noise floor,
update rate, frozen-run thresholds) beside it:

* the sample logs ``recordings/faulty.mcap`` and ``recordings/clean.mcap`` (default rig,
  0.13 mT steps, 0.1 mT noise);
* a simulated session of the faulty rig read with coarse steps (``lsb_mT = 1.56``, the 8-bit step
  of Roboy's earlier TLV493D-A1B6 boards), with frame counters as the direct path delivers them
  and, a second time, with the counters dropped (a log from a driver that has none), plus one
  sensor that reads all zeros;
* with ``--rig FILE``: a session of any rig (e.g. a legacy preset with its own delivery).

    python tests/benchmarks/bench_cleaning.py
    python tests/benchmarks/bench_cleaning.py --minutes 10 --seed 4
    python tests/benchmarks/bench_cleaning.py --rig joint_calib/rigs/sim-roboy-legacy.toml

Bars (see the project's fault-recall figures): 100 % of injected error values, spikes and frozen
runs flagged on faulty.mcap with at most 0.03 % false flags and none on clean.mcap; on coarse
steps each kind's flagged share within ±1 percentage point of its injected share, recall at least
95 % per kind, false flags under 1 % of untouched readings, and the all-zero sensor missing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def show(name: str, figures: dict, learned: dict) -> None:
    print(f"\n{name}: {figures['readings']} readings × {figures['sensors']} sensors")
    for kind in ("spike", "frozen", "error_value", "dead"):
        f = figures.get(kind)
        if not f or f["recall"] is None:
            continue
        diff = f["flagged_percent"] - f["injected_percent"]
        print(
            f"  {kind:<12} injected {f['injected_percent']:7.3f} %  flagged as {kind} "
            f"{f['flagged_percent']:7.3f} %  (diff {diff:+.3f} pp)  recall "
            f"{100 * f['recall']:6.2f} %  (as {kind}: {100 * f['recall_as_kind']:6.2f} %)"
        )
    print(f"  false flags on untouched readings: {figures['false_flag_percent']:.4f} %")
    step = np.asarray(learned["step_mT"], float)
    noise = np.asarray(learned["noise_mT"], float)
    rate = np.asarray(learned["rate_hz"], float)
    print(
        "  learned per sensor (median over axes): step "
        + ", ".join(f"{v:.3f}" for v in np.nanmedian(step, axis=1))
        + " mT; noise "
        + ", ".join(f"{v:.3f}" for v in np.nanmedian(noise, axis=1))
        + " mT; update rate "
        + ", ".join(f"{v:.1f}" for v in np.nanmedian(rate, axis=1))
        + f" Hz; frozen runs {learned.get('frozen_run')}; missing {learned.get('missing')}"
    )


def record_session(rig, path: Path, minutes: float, seed: int) -> Path:
    from joint_calib.collect.recorder import record

    t = time.perf_counter()
    record(rig, path, duration_s=minutes * 60, seed=seed, speed="max", force=True)
    print(f"(recorded {path.name}: {minutes:g} simulated min in {time.perf_counter() - t:.1f} s)")
    return path


def coarse(readings, log_path: Path, *, drop_counters: bool, dead: int | None):
    """The same readings cleaned again as a driver without counters would log them, and with one
    sensor reading all zeros."""
    from joint_calib.calibrate.cleaning import clean_readings, joint_speed
    from joint_calib.calibrate.settings import HealthSettings, SensorFacts
    from joint_calib.collect.log_format import read_log

    log = read_log(log_path)
    field = readings.field_mT.copy()
    status = readings.status.copy()
    if dead is not None:
        field[:, dead] = 0.0
    cleaning = clean_readings(
        readings.t_ns,
        field,
        status,
        None if drop_counters else readings.frame_counter,
        speed=joint_speed(log, readings.t_ns),
        facts=SensorFacts.of_log(log),
        settings=HealthSettings.of_log(log),
    )
    readings.field_mT, readings.flags, readings.cleaning = field, cleaning.flags, cleaning
    return readings


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--rig", type=Path, default=None, help="also a session of this rig")
    args = ap.parse_args()

    from joint_calib.calibrate.evaluate import fault_figures
    from joint_calib.calibrate.readings import read_readings
    from joint_calib.rig import load_rig, rig_from_dict

    out: dict[str, dict] = {}
    for name in ("faulty.mcap", "clean.mcap"):
        path = REPO / "recordings" / name
        r = read_readings(path)
        out[name] = fault_figures(path, r)
        show(name, out[name], r.cleaning.figures.to_dict())

    with tempfile.TemporaryDirectory() as tmp:
        data = load_rig(REPO / "recordings" / "rigs" / "faulty.toml").to_dict()
        data["magnetic"]["lsb_mT"] = 1.56
        data.get("magnetic", {}).pop("sensor", None)
        data.get("magnetic", {}).pop("readout_mode", None)
        rig = rig_from_dict(data, source="faulty rig with lsb_mT = 1.56")
        path = record_session(rig, Path(tmp) / "coarse.mcap", args.minutes, args.seed)
        r = read_readings(path)
        out["coarse"] = fault_figures(path, r)
        show("coarse steps (1.56 mT), frame counters", out["coarse"], r.cleaning.figures.to_dict())
        r2 = coarse(read_readings(path), path, drop_counters=True, dead=3)
        out["coarse_no_counters"] = fault_figures(path, r2, dead_sensors=(3,))
        show(
            "coarse steps (1.56 mT), no frame counters, sensor 3 all zeros",
            out["coarse_no_counters"],
            r2.cleaning.figures.to_dict(),
        )
        out["coarse_no_counters"]["dead_sensor_missing"] = bool(
            r2.cleaning.figures.missing is not None and r2.cleaning.figures.missing[3]
        )
        print(
            f"  sensor 3 (all zeros) is missing: {out['coarse_no_counters']['dead_sensor_missing']}"
        )
        if args.rig is not None:
            rig = load_rig(args.rig)
            path = record_session(rig, Path(tmp) / "rig.mcap", args.minutes, args.seed)
            r = read_readings(path)
            out[str(args.rig)] = fault_figures(path, r)
            show(str(args.rig), out[str(args.rig)], r.cleaning.figures.to_dict())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
