"""Live estimation: latency from a reading's receive time to its estimate leaving the process.

    python tests/benchmarks/bench_estimate.py [--model DIR] [--duration 30] [--mode MODE]

``--mode sim`` (default): ``joint-calib estimate`` with five simulated joints (head,
shoulder_left, shoulder_right, hand_left, hand_right) at 65 Hz each, LSTM models, nothing
published: p50 / p99 / max latency over every reading, readings skipped.

``--mode rosbridge``: the same five joints over the local websocket rosbridge server of
``tests/fakes`` (the robot's firmware publishing every joint on one MagneticSensor topic, one
shared subscription in the estimate process, JointState published back to the server): the same
latency figures, the end-to-end time from the firmware's message to the JointState reaching the
server, and a check of every JointState (valid JSON, the rig's names, the joint's id, the
reading's stamp).

``--mode accuracy``: the live geodesic error of the simulated default against the simulator's
truth next to what ``joint-calib evaluate`` reports for the same model on a dataset of the same
rig, collected here (``--seed``, ``--duration`` seconds, the whole log as the test split): once
with the live joint on the same seed (the same trajectory), once on the next seed; with the live
session's latency overall and per model kind (``--model`` may be any kind: a physics model
directory gives issue #29's one-joint physics figures).

Baseline beside the latency: the streaming estimator alone (``JointEstimator.update`` on one
thread, the cost the loop cannot go below) and the 5 ms budget. Without ``--model`` a model of
the paper's LSTM architecture is trained for a few steps (latency does not depend on the
weights). Run it on a quiet machine: timings on a shared one measure the neighbours.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil
import tomli_w

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from joint_calib.collect.log_format import estimate_topic, read_log  # noqa: E402
from joint_calib.live.plan import default_topic  # noqa: E402
from joint_calib.rig import load_rig  # noqa: E402

PARTS = {"shoulder_left": 0, "shoulder_right": 1, "head": 2, "hand_right": 3, "hand_left": 4}
BUDGET_P99_MS = 5.0


def jc(*args: object, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "joint_calib", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def ensure_model(work: Path, seed: int) -> Path:
    model = work / "lstm"
    if (model / "config.json").exists():
        return model
    log, ds = work / "session.mcap", work / "dataset"
    for args in (
        ("collect", "--duration", 60, "--seed", seed, "--speed", "max", "--force", "-o", log),
        ("align", log, "--force", "-o", ds),
        (
            "train",
            ds,
            "--model",
            "lstm",
            "--epochs",
            2,
            "--steps-per-epoch",
            30,
            "--force",
            "--quiet",
            "-o",
            model,
        ),
    ):
        p = jc(*args)
        if p.returncode != 0:
            sys.exit(f"{args[0]} failed: {p.stderr}")
    return model


def rig_file(work: Path, name: str, *, rate_hz: float, rosbridge_port: int | None) -> Path:
    d = load_rig().to_dict()
    d["joint"].update(name=name, id=PARTS[name])
    d["robot"]["joint_names"] = [f"{name}_axis{i}" for i in range(3)]
    d["magnetic"]["rate_hz"] = rate_hz
    if rosbridge_port is not None:
        d["magnetic"]["source"] = "rosbridge"
        d["magnetic"]["rosbridge"] = {"host": "127.0.0.1", "port": rosbridge_port}
    path = work / f"{name}.toml"
    path.write_text(tomli_w.dumps(d))
    return path


def estimator_alone(model: Path, n: int = 3000) -> tuple[str, dict[str, float]]:
    """The baseline: JointEstimator.update alone, one thread, simulated readings."""
    from joint_calib.collect.sim import simulate
    from joint_calib.train.streaming import JointEstimator

    est = JointEstimator.load(model, threads=1)
    field = simulate(load_rig(), 9, n / 65 + 1).magnetic.field_mT[:n]
    ok = np.ones(field.shape[1], bool)
    lat = []
    for f in field:
        t = time.perf_counter_ns()
        est.update(f, ok=ok)
        lat.append(time.perf_counter_ns() - t)
    lat_ms = np.array(lat) / 1e6
    return est.kind, {
        "p50_ms": float(np.percentile(lat_ms, 50)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
    }


def log_latency(paths: list[Path]) -> dict[str, float]:
    """Receive → sent (ms) of every estimate with a reading, from the session's logs."""
    lat = []
    for p in paths:
        log = read_log(p)
        name = log.rig.joint.name
        est = log.stream(estimate_topic(name))
        has = est["reading_time_ns"] > 0
        lat.append((est.log_time_ns[has] - est["reading_time_ns"][has]) / 1e6)
    lat_ms = np.concatenate(lat)
    return {
        "readings": int(len(lat_ms)),
        "p50_ms": float(np.percentile(lat_ms, 50)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
        "max_ms": float(lat_ms.max()),
    }


def print_latency(summary: dict, baseline: dict, title: str) -> None:
    lat = summary["latency_ms"]
    print(f"\n{title}")
    print(
        f"  {'joint':<15} {'readings':>8} {'skipped':>7} {'rate Hz':>8} {'p50 ms':>7} "
        f"{'p99 ms':>7} {'max ms':>7} {'invalid':>7}"
    )
    for name, j in summary["joints"].items():
        jl = j["latency_ms"]
        print(
            f"  {name:<15} {j['readings_estimated']:>8} {j['readings_skipped']:>7} "
            f"{j['rate_hz']:>8.1f} {jl['p50_ms']:>7.3f} {jl['p99_ms']:>7.3f} {jl['max_ms']:>7.2f} "
            f"{j['estimates_invalid']:>7}"
        )
    ok = "within" if lat["p99_ms"] <= BUDGET_P99_MS else "OVER"
    print(
        f"  all joints: {lat['readings']} readings, p50 {lat['p50_ms']:.3f} ms, p99 "
        f"{lat['p99_ms']:.3f} ms ({ok} the {BUDGET_P99_MS:g} ms budget), max {lat['max_ms']:.2f} ms"
    )
    print(
        f"  baseline, the streaming estimator alone on one thread: p50 {baseline['p50_ms']:.3f} "
        f"ms, p99 {baseline['p99_ms']:.3f} ms"
    )


def mode_sim(model: Path, work: Path, duration: float, rate: float) -> dict:
    dep = work / "five.toml"
    rigs = [rig_file(work, p, rate_hz=rate, rosbridge_port=None) for p in PARTS]
    dep.write_text("".join(f'[[joint]]\nrig = "{r}"\nmodel = "{model}"\n' for r in rigs))
    p = jc(
        "estimate",
        "--deploy",
        dep,
        "--no-publish",
        "--duration",
        duration,
        "--json",
        timeout=duration + 120,
    )
    if p.returncode != 0:
        sys.exit(f"estimate failed: {p.stderr}")
    return json.loads(p.stdout)


def estimate_command(variant: str, baseline_repo: Path | None) -> tuple[list[str], Path]:
    """The estimate command of a variant, and where it runs: ``here`` (this checkout, joints of
    one subscription batched on one thread), ``per-joint`` (this checkout, a thread per joint),
    ``baseline`` (``--baseline-repo``'s checkout and its interpreter: its code as it stands)."""
    if variant == "baseline":
        if baseline_repo is None:
            sys.exit("--variants baseline needs --baseline-repo DIR (another checkout)")
        py = baseline_repo / ".venv" / "bin" / "python"
        return [str(py if py.exists() else sys.executable), "-m", "joint_calib", "estimate"], (
            baseline_repo
        )
    extra = ["--thread-per-joint"] if variant == "per-joint" else []
    return [sys.executable, "-m", "joint_calib", "estimate", *extra], REPO


def mode_rosbridge(
    model: Path,
    work: Path,
    duration: float,
    rate: float,
    *,
    kind: str = "lstm",
    variant: str = "here",
    baseline_repo: Path | None = None,
) -> tuple[dict, dict]:
    from joint_calib.collect.sim import simulate
    from tests.fakes.magnetic_firmware import TOPIC, FakeJoint, FakeMagneticFirmware
    from tests.fakes.rosbridge_server import RosbridgeServer

    server = RosbridgeServer().start()
    field = simulate(load_rig(), 5, 30.0).magnetic.field_mT
    rigs = [rig_file(work, p, rate_hz=rate, rosbridge_port=server.port) for p in PARTS]
    got: list[tuple[int, dict]] = []
    server.on_publish(default_topic(kind), lambda t, m: got.append((t, m)))
    firmware = FakeMagneticFirmware(
        server, [FakeJoint(PARTS[p], [0, 1, 2, 3], field) for p in PARTS], rate_hz=rate
    )
    out = work / "rb.mcap"
    command, cwd = estimate_command(variant, baseline_repo)
    args = [
        *command,
        "--duration",
        str(duration),
        "--json",
        "-o",
        str(out),
        "--force",
    ]
    for r in rigs:
        args += ["--rig", str(r), "--model", str(model)]
    # The fake server and firmware share this process with everything the benchmark keeps
    # (every message sent and received): its collector's full passes over that heap took 40-380
    # ms, stalling the "robot" and then releasing a burst of readings. The robot's rosbridge is
    # a process of its own: no collection here while the estimate runs (one now, before it).
    gc.collect()
    gc.freeze()
    gc.disable()
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd
    )
    try:
        if not server.wait_for_subscriber(TOPIC, 60):
            sys.exit(f"no subscription: {proc.stderr.read() if proc.stderr else ''}")
        firmware.start()
        # the estimate process's CPU in its steady state (its start and model loading left out)
        est_proc = psutil.Process(proc.pid)
        cpu0 = est_proc.cpu_times()
        n0 = len(firmware.sent)
        time.sleep(max(duration * 0.7, 0.5))
        cpu1 = est_proc.cpu_times()
        est_threads = est_proc.num_threads()
        n1 = len(firmware.sent)
        stdout, stderr = proc.communicate(timeout=duration + 120)
    finally:
        firmware.stop()
        server.close()
        gc.enable()
        gc.unfreeze()
    if proc.returncode != 0:
        sys.exit(f"estimate failed: {stderr}")
    summary = json.loads(stdout)
    sent = {(jid, st): t for jid, st, t in firmware.sent}
    checks = {"messages": len(got), "valid": 0, "bad_names": 0, "bad_stamps": 0, "invalid": 0}
    e2e = []
    for t, m in got:
        part = m["name"][0].rsplit("_axis", 1)[0]
        st = m["header"]["stamp"]["secs"] * 1_000_000_000 + m["header"]["stamp"]["nsecs"]
        if m["name"] != [f"{part}_axis{i}" for i in range(3)] or part not in PARTS:
            checks["bad_names"] += 1
            continue
        if not m["position"]:
            checks["invalid"] += 1
            continue
        if len(m["position"]) != 3 or (PARTS[part], st) not in sent:
            checks["bad_stamps"] += 1
            continue
        checks["valid"] += 1
        e2e.append((t - sent[(PARTS[part], st)]) / 1e6)
    # every reading the firmware sent while the joint's estimates flowed has its JointState
    published: dict[int, list[int]] = {}
    for _, m in got:
        part = m["name"][0].rsplit("_axis", 1)[0]
        if part in PARTS and m["position"]:
            st = m["header"]["stamp"]["secs"] * 1_000_000_000 + m["header"]["stamp"]["nsecs"]
            published.setdefault(PARTS[part], []).append(st)
    have = {(jid, st) for jid, sts in published.items() for st in sts}
    checks["missing"] = sum(
        1
        for jid, st, _ in firmware.sent
        if jid in published
        and min(published[jid]) <= st <= max(published[jid])
        and (jid, st) not in have
    )
    e2e_ms = np.array(e2e)
    if not len(e2e_ms):
        sys.exit(
            f"no valid JointState of {kind} reached the server ({len(got)} messages on "
            f"{default_topic(kind)}; the estimate said: {stderr.strip()[-2000:]!r})"
        )
    checks["end_to_end_ms"] = {
        "p50_ms": float(np.percentile(e2e_ms, 50)),
        "p99_ms": float(np.percentile(e2e_ms, 99)),
    }
    checks["firmware_late_periods"] = firmware.late
    cpu_s = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    checks["cpu_ms_per_reading"] = 1e3 * cpu_s / max(n1 - n0, 1)
    checks["cpu_system_share"] = (cpu1.system - cpu0.system) / max(cpu_s, 1e-9)
    checks["threads"] = est_threads
    checks["subscriptions"] = sum(1 for op in server.ops if op.get("op") == "subscribe")
    return summary, checks


def accuracy_pair(model: Path, work: Path, duration: float, seed: int, live_seed: int) -> None:
    """evaluate on a dataset of ``duration`` s of the default rig (seed ``seed``, the whole log
    as the test split) beside the live session on the simulated default (seed ``live_seed``)."""
    log, dataset = work / f"eval-seed{seed}.mcap", work / f"eval-seed{seed}-{duration:g}s"
    for args in (
        ("collect", "--duration", duration, "--seed", seed, "--speed", "max", "--force", "-o", log),
        ("align", log, "--force", "--fractions", "0,0,1", "-o", dataset),
    ):
        p = jc(*args)
        if p.returncode != 0:
            sys.exit(f"{args[0]} failed: {p.stderr}")
    ev = jc("evaluate", model, dataset, "--json", "--events", 0, "--no-speed", "--quiet")
    if ev.returncode != 0:
        sys.exit(f"evaluate failed: {ev.stderr}")
    ref = json.loads(ev.stdout)["models"][0]["accuracy"]
    out = work / f"live-seed{live_seed}.mcap"
    p = jc(
        "estimate", "--model", model, "--no-publish", "--duration", duration,
        "--seed", live_seed, "-o", out, "--force", "--report", "--json",
        timeout=duration + 300,
    )  # fmt: skip
    if p.returncode != 0:
        sys.exit(f"estimate failed: {p.stderr}")
    session = json.loads(p.stdout)
    accuracy = session["joints"]["shoulder_left"]["accuracy"]
    live = accuracy["vs_simulator_truth"]
    # evaluate's reference is the dataset's ground truth (the trackers through align's
    # calibration): the live log's estimates against its own trackers, calibrated the same way,
    # are the like-for-like figure; the simulator's truth has no tracker or calibration error
    live_trk = accuracy.get("vs_trackers") or {}
    same = "the same trajectory" if seed == live_seed else "another trajectory"
    print(
        f"\nlive vs evaluate, {duration:g} s each: dataset seed {seed}, live seed {live_seed} "
        f"({same}); model {model}"
    )
    print(f"  {'':<34} {'median °':>9} {'rmse °':>9} {'p95 °':>9} {'MSE rad²':>10} {'frames':>7}")
    rows = [("evaluate (dataset, all test)", ref)]
    if live_trk.get("frames"):
        rows.append(("estimate (live, vs trackers, calib.)", live_trk))
    rows.append(("estimate (live, vs sim truth)", live))
    for what, acc in rows:
        g = acc["geodesic_deg"]
        print(
            f"  {what:<34} {g['median']:>9.3f} {g['rmse']:>9.3f} {g['p95']:>9.3f} "
            f"{acc['mse_rad2']['combined']:>10.3g} {acc['frames']:>7}"
        )
    for label, acc in (("vs trackers", live_trk), ("vs sim truth", live)):
        if not acc.get("frames"):
            continue
        for k in ("median", "rmse"):
            r = acc["geodesic_deg"][k] / ref["geodesic_deg"][k]
            print(
                f"  geodesic {k}: live ({label}) / evaluate = {r:.3f} (within 5 %: "
                f"{abs(r - 1) <= 0.05}, 10 %: {abs(r - 1) <= 0.10})"
            )
    lat = session["latency_ms"]
    print(
        f"  live latency (receive -> estimate handed on), {lat['readings']} readings: p50 "
        f"{lat['p50_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms, max {lat['max_ms']:.2f} ms"
    )
    for kind, k_lat in (session.get("latency_by_model_ms") or {}).items():
        print(
            f"    {kind}: p50 {k_lat['p50_ms']:.3f} ms, p99 {k_lat['p99_ms']:.3f} ms, max "
            f"{k_lat['max_ms']:.2f} ms"
        )


def print_rosbridge_checks(checks: dict) -> None:
    print(
        f"  JointState messages at the server: {checks['messages']} ({checks['valid']} "
        f"valid with the joint's names and a reading's stamp of its id, "
        f"{checks['invalid']} invalid, {checks['bad_names']} with wrong names, "
        f"{checks['bad_stamps']} with a stamp no reading of that id had); "
        f"subscriptions: {checks['subscriptions']}"
    )
    e = checks["end_to_end_ms"]
    print(
        f"  end to end, firmware's message sent -> JointState at the server: p50 "
        f"{e['p50_ms']:.2f} ms, p99 {e['p99_ms']:.2f} ms (the fake firmware was late "
        f"{checks['firmware_late_periods']} periods); the estimate process's CPU "
        f"{checks['cpu_ms_per_reading']:.3f} ms per reading ({checks['cpu_system_share']:.0%} "
        f"in the kernel), {checks['threads']} threads"
    )


def rosbridge_line(kind: str, variant: str, s: dict, checks: dict) -> str:
    """One interleaved run as one line of the comparison."""
    lat, e = s["latency_ms"], checks["end_to_end_ms"]
    skipped = sum(j["readings_skipped"] or 0 for j in s["joints"].values())
    stale = sum(j["estimates_dropped_stale"] for j in s["joints"].values())
    estimated = sum(j["readings_estimated"] for j in s["joints"].values())
    return (
        f"  {kind:<8} {variant:<10} {os.getloadavg()[0]:>5.2f} {estimated:>6} {skipped:>4} "
        f"{stale:>5} {checks['missing']:>7} {lat['p50_ms']:>7.2f} {lat['p99_ms']:>7.2f} "
        f"{lat['max_ms']:>7.1f} {e['p50_ms']:>7.2f} {e['p99_ms']:>7.2f} "
        f"{checks['valid']:>6}/{checks['messages']:<6} {checks['cpu_ms_per_reading']:>6.3f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=["sim", "rosbridge", "accuracy", "all"], default="sim")
    ap.add_argument(
        "--model",
        type=Path,
        action="append",
        default=None,
        help="a model directory (repeat for several kinds; default: a small LSTM trained here)",
    )
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per session")
    ap.add_argument("--rate", type=float, default=65.0, help="readings per second per joint")
    ap.add_argument("--seed", type=int, default=7, help="--mode accuracy: the sim seed")
    ap.add_argument("--work", type=Path, default=None, help="keep files here")
    ap.add_argument(
        "--variants",
        default="here",
        help="--mode rosbridge: comma-separated, run interleaved: here (this checkout, joints "
        "batched on one thread), per-joint (this checkout, --thread-per-joint), baseline "
        "(--baseline-repo's checkout)",
    )
    ap.add_argument("--baseline-repo", type=Path, default=None, help="another checkout")
    ap.add_argument("--rounds", type=int, default=1, help="--mode rosbridge: rounds of variants")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-estimate-"))
    work.mkdir(parents=True, exist_ok=True)
    models = args.model or [ensure_model(work, 1)]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not set(variants) <= {"here", "per-joint", "baseline"}:
        sys.exit(f"--variants {args.variants}: expected here, per-joint, baseline")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} (1 min)")
    for model in models:
        kind, baseline = estimator_alone(model)
        print(
            f"{kind} ({model}): the streaming estimator alone on one thread, p50 "
            f"{baseline['p50_ms']:.3f} ms, p99 {baseline['p99_ms']:.3f} ms"
        )
        if args.mode in ("sim", "all"):
            s = mode_sim(model, work, args.duration, args.rate)
            print_latency(
                s,
                baseline,
                f"five simulated joints at {args.rate:g} Hz, in one process, nothing published",
            )
    if args.mode in ("rosbridge", "all"):
        runs = [(m, v) for m in models for v in variants]
        single = len(runs) == 1 and args.rounds == 1
        lines = []
        for r in range(args.rounds):
            for model, variant in runs:
                kind, baseline = estimator_alone(model, 300)
                s, checks = mode_rosbridge(
                    model,
                    work,
                    args.duration,
                    args.rate,
                    kind=kind,
                    variant=variant,
                    baseline_repo=args.baseline_repo,
                )
                if single:
                    print_latency(
                        s,
                        baseline,
                        f"five joints over the local rosbridge server at {args.rate:g}"
                        " Hz, one MagneticSensor subscription, JointState published",
                    )
                    print_rosbridge_checks(checks)
                lines.append(rosbridge_line(kind, variant, s, checks))
                print(f"round {r + 1}: {lines[-1].strip()}", flush=True)
        print(
            f"\nfive joints over the local rosbridge server at {args.rate:g} Hz, "
            f"{args.duration:g} s per run, runs interleaved in this order; latency in ms:"
        )
        print(
            f"  {'kind':<8} {'variant':<10} {'load':>5} {'estim.':>6} {'skip':>4} {'stale':>5} "
            f"{'missing':>7} "
            f"{'p50':>7} {'p99':>7} {'max':>7} {'e2e p50':>7} {'e2e p99':>7} "
            f"{'valid/JointStates':<13} {'CPU ms/reading':>6}"
        )
        for line in lines:
            print(line)
    if args.mode in ("accuracy", "all"):
        for model in models:
            accuracy_pair(model, work, args.duration, args.seed, args.seed)
            accuracy_pair(model, work, args.duration, args.seed, args.seed + 1)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    from joint_calib.errors import UserError

    try:
        main()
    except UserError as exc:  # a bad --model or --work: one line, as the command would say it
        sys.exit(f"error: {exc}")
