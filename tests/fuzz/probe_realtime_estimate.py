"""What the control loop reads from ``estimate``, measured where the estimates arrive.

The robot's rosbridge (:func:`tests.fakes.rosbridge_server._robot_process`) runs in a process of
its own and is also the robot's firmware: joint 0's ``MagneticSensor`` at 65 Hz, with every
malformed kind in turn (``--garbage``: no ``x``, unknown sensor ids, 1e38 values, ``nsecs`` =
10^18, seconds near the int64 limit, 1000 s ahead, before the previous, repeated, non-JSON frames,
unknown ops, ``x`` = 10^400) or a burst of 10,000 readings; it records every ``JointState`` that
arrives on the estimate topic with its receive time. ``joint-calib estimate -o`` runs in another
process. Probes: the malformed kinds; the robot's rosbridge frozen 2 s (SIGSTOP); the burst; a
re-signed model whose weights overflow.

Counted at the robot: valid JointStates stamped like a reading with no usable sensor, valid ones
that arrived more than the watchdog time after their reading's stamp, stamps not after the
previous one, non-finite positions; at the estimate process: tracebacks, its exit code and the
summary's counts by kind.

``python -m tests.fuzz.probe_realtime_estimate [--model DIR]`` prints the table (a small model is
trained first when none is given).
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import tomli_w

from tests.fuzz.probe_realtime_receiver import ENV, Robot
from tests.helpers import REPO, overflowing_model

MAGNETIC_TOPIC = "/roboy/middleware/MagneticSensor"
LSTM_TOPIC = "/roboy/pinky/sensing/lstm_joint_states"


def small_model(folder: Path) -> Path:
    from joint_calib.calibrate.align import align_logs
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig
    from joint_calib.train.training import TrainSettings, train_model

    log = folder / "sim.mcap"
    record(load_rig(), log, duration_s=60, seed=3, speed="max")
    ds, _ = align_logs([log], folder / "dataset")
    settings = TrainSettings(model="lstm", epochs=2, steps_per_epoch=20)
    train_model(ds, folder / "lstm", settings, progress=False)
    return folder / "lstm"


def _rig(folder: Path, port: int) -> Path:
    from joint_calib.rig import load_rig, rig_from_dict

    d = load_rig().to_dict()
    d["joint"].update(name="shoulder_left", id=0)
    d["robot"]["joint_names"] = [f"shoulder_left_axis{i}" for i in range(3)]
    d["magnetic"]["source"] = "rosbridge"
    d["magnetic"]["rosbridge"] = {"host": "127.0.0.1", "port": port, "connect_timeout_s": 30.0}
    rig_from_dict(d)
    path = folder / "rig.toml"
    path.write_text(tomli_w.dumps(d))
    return path


def probe(
    label: str, model: Path, *, garbage: bool = False, burst: int = 0, stall_s: float = 0.0
) -> dict[str, Any]:
    folder = Path(tempfile.mkdtemp(prefix="rx-est-"))
    extra = ["--firmware", MAGNETIC_TOPIC, "--estimate-topic", LSTM_TOPIC]
    extra += ["--garbage"] if garbage else []
    extra += ["--burst", str(burst), "--burst-at", "3"] if burst else []
    robot = Robot(folder, extra)
    try:
        rig = _rig(folder, robot.port)
        cmd = [sys.executable, "-m", "joint_calib", "estimate", "--rig", str(rig), "--model"]
        cmd += [str(model), "--duration", "8", "--json", "-o", str(folder / "live.mcap")]
        proc = subprocess.Popen(
            cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        if stall_s:  # 2 s into the session (its log exists once everything is connected)

            def freeze() -> None:
                end = time.monotonic() + 120
                while not (folder / "live.mcap").exists() and time.monotonic() < end:
                    time.sleep(0.05)
                time.sleep(2.0)
                robot.stall(stall_s)

            threading.Thread(target=freeze, daemon=True).start()
        out, err = proc.communicate(timeout=180)
    finally:
        rec = robot.stop()
    row: dict[str, Any] = {"probe": label, "exit": proc.returncode}
    row["tracebacks"] = err.count("Traceback")
    try:
        summary = json.loads(out)
    except json.JSONDecodeError:
        summary = {}
        row["error"] = err.strip().splitlines()[-1:] if err.strip() else out[-200:]
    j = summary.get("joints", {}).get("shoulder_left", {})
    watchdog_ns = int(j.get("watchdog_s", 0.154) * 1e9)
    est = rec["estimates"]
    valid = [e for e in est if e[3]]
    unusable = set(rec.get("unusable_stamps", []))
    stamps = [e[2] for e in valid]
    row.update(
        {
            "readings sent": sum(rec.get("firmware", {}).values()),
            "JointStates": len(est),
            "valid": len(valid),
            "valid from no usable sensor": sum(e[2] in unusable for e in valid),
            "valid later than the watchdog": sum(e[1] - e[2] > watchdog_ns for e in valid),
            "stamp not after the previous": sum(
                b <= a for a, b in zip(stamps, stamps[1:], strict=False)
            ),
            "non-finite": sum(e[3] and not e[4] for e in est),
            "counted by kind": j.get("malformed", {}),
            "link frames dropped": summary.get("link_frames_dropped", {}),
            "estimates dropped stale": j.get("estimates_dropped_stale"),
            "published dropped (not draining)": summary.get("published", {}).get(
                "dropped_link_not_draining"
            ),
        }
    )
    shutil.rmtree(folder, ignore_errors=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path)
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="rx-model-"))
    model = a.model or small_model(work)
    rows = [
        probe("every malformed kind", model, garbage=True),
        *(probe(f"robot's rosbridge frozen {s:g} s", model, stall_s=s) for s in (0.5, 2.0)),
        probe("a burst of 10,000 readings", model, burst=10_000),
        probe("re-signed overflowing model", overflowing_model(model, work / "overflow")),
    ]
    for r in rows:
        print(json.dumps(r), flush=True)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.default_int_handler)
    raise SystemExit(main())
