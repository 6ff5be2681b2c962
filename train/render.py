"""What the train stage's commands print: figures, the evaluation tables, a model's description,
the bound's map. Shared by ``train``, ``evaluate``, ``info`` and ``bound`` (library code, so that
no module needs a CLI module to say a number)."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .references import flags, standing_text


def figure(v: Any, digits: int = 3) -> str:
    """A figure in a table cell: ``–`` for none or not finite, rates without decimals."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float) and digits == 0:
        return f"{v:.0f}"
    if isinstance(v, float):
        if abs(v) >= 100:  # rates and throughputs: decimals there are noise
            return f"{v:.0f}"
        return f"{v:.{digits}g}" if abs(v) < 1e-2 and v != 0 else f"{v:.{digits}f}"
    return str(v)


def console() -> Console:
    """Piped into a file or a CI log: no 80-column wrapping of the labels and the ratio lines."""
    return Console(soft_wrap=True, width=None if sys.stdout.isatty() else 160)


# ---- train ----------------------------------------------------------------------------------


def train_line(out: Path, kind: str, m: dict[str, Any]) -> str:
    """``train``'s closing line: where it stopped, the test error, where the model stands."""
    test = m["test"].get("geodesic_deg", {})
    text = standing_text(kind, m.get("test", {}), m.get("references", {}))
    # a figure on a subsample says so where it is read
    part = m["test"].get("rows_available")
    on = f" (on {m['test']['frames']} of {part} rows)" if part else ""
    return (
        f"wrote {out}: {kind}, best epoch {m['best_epoch']}/{m['epochs_run']} "
        f"({m['stop_reason']}), {m['train_seconds']:.0f} s; test geodesic RMSE "
        f"{test.get('rmse', math.nan):.3f}°{on}, MSE "
        f"{m['test'].get('mse_rad2', {}).get('combined', math.nan):.3g} rad²"
        + (f"; {text}" if text else "")
    )


# ---- evaluate -------------------------------------------------------------------------------

Figure = tuple[str, tuple[str, ...]]
"""A table row: its label and where its figure is in a model's result."""


def _accuracy_rows() -> list[Figure]:
    rows: list[Figure] = [("frames scored", ("accuracy", "frames"))]
    for q in ("q0", "q1", "q2", "combined"):
        rows.append((f"MSE {q} (rad²)", ("accuracy", "mse_rad2", q)))
    for q in ("q0", "q1", "q2"):
        rows.append((f"RMSE {q} (°)", ("accuracy", "rmse_deg", q)))
    for k in ("rmse", "mean", "median", "p95", "max"):
        rows.append((f"geodesic {k} (°)", ("accuracy", "geodesic_deg", k)))
    return rows


def _robustness_and_speed_rows() -> list[Figure]:
    rows: list[Figure] = []
    for kind in ("spike", "frozen", "error_value"):
        rows += [
            (
                f"{kind}: peak deviation mean (°)",
                ("robustness", kind, "peak_deviation_deg", "mean"),
            ),
            (f"{kind}: peak deviation max (°)", ("robustness", kind, "peak_deviation_deg", "max")),
            (
                f"{kind}: error increase near event (°)",
                ("robustness", kind, "event_error_increase_deg"),
            ),
        ]
    rows += [
        ("stream p50 (ms, 1 thread)", ("speed", "latency_ms", "p50")),
        ("stream p99 (ms, 1 thread)", ("speed", "latency_ms", "p99")),
        ("stream sustained (Hz)", ("speed", "sustained_hz")),
        ("batch (readings/s, 1 thread)", ("speed", "batch_readings_per_s")),
    ]
    return rows


def _cell(r: dict[str, Any], keys: tuple[str, ...]) -> str:
    """The figure at ``keys`` in one model's result, ``–`` where it has none."""
    node: Any = r
    try:
        for k in keys:
            node = node[k]
    except (KeyError, TypeError):
        return "–"
    return figure(node)


def evaluation_table(out: dict[str, Any]) -> Table:
    """One column per model, one row per figure (``–`` where a model has none)."""
    models = out["models"]
    frame = out.get("ground_truth_frame") or "joint"
    table = Table(
        title=f"{out['dataset']} — split {out['split']} — ground truth in the "
        + ("joint's frame" if frame == "joint" else f"tracker's frame ({frame}), not joint angles"),
        title_justify="left",
    )
    table.add_column("figure")
    for r in models:
        name = Path(r["model_dir"]).name
        table.add_column(
            r["model"] if name == r["model"] else f"{r['model']}\n{name}", justify="right"
        )
    rows = _accuracy_rows()
    if any("pred_std_deg" in r.get("accuracy", {}) for r in models):
        rows.append(("predicted std mean (°)", ("accuracy", "pred_std_deg", "mean")))
    for label, keys in rows + _robustness_and_speed_rows():
        table.add_row(label, *(_cell(r, keys) for r in models))
    return table


def print_evaluation(out: dict[str, Any]) -> None:
    """``evaluate``'s table, its notes, the DVBF/LSTM ratio and the references."""
    con = console()
    con.print(evaluation_table(out))
    for r in out["models"]:
        for note in r.get("notes", []):
            con.print(f"note: {r['model']} ({r['model_dir']}): {note}", markup=False)
    ratio = out.get("dvbf_over_lstm_peak_deviation")
    if ratio:
        parts = [
            f"{k}: {v['mean_peak_ratio']:.2f} (median per event {v['median_event_ratio']:.2f}, "
            f"{v['events']} events)"
            for k, v in ratio.items()
            if v
        ]
        con.print("DVBF / LSTM peak output deviation — " + "; ".join(parts))
    print_references(con, out)


# ---- references -----------------------------------------------------------------------------


def print_references(con: Console, out: dict[str, Any]) -> None:
    """The models beside the baselines and the bound, one row each, then the flags."""
    refs = out.get("references")
    if not refs:
        return
    table = Table(
        title=f"beside the baselines and the bound — {refs['frames']} rows of split "
        f"{refs['split']}",
        title_justify="left",
    )
    for col in ("estimator", "geodesic RMSE (°)", "median (°)", "p95 (°)", "MSE (rad²)", "/ bound"):
        table.add_column(col, justify="left" if col == "estimator" else "right")
    bound = refs.get("bound", {})
    b_rms = bound.get("rms_deg") if bound.get("available") else None

    def add(name: str, acc: dict[str, Any]) -> None:
        g = acc.get("geodesic_deg", {})
        ratio = g.get("rmse") / b_rms if b_rms and g.get("rmse") is not None else None
        table.add_row(
            name,
            figure(g.get("rmse")),
            figure(g.get("median")),
            figure(g.get("p95")),
            figure(acc.get("mse_rad2", {}).get("combined")),
            "–" if ratio is None else f"{ratio:.2f}×",
        )

    for r in out["models"]:
        name = Path(r["model_dir"]).name if "model_dir" in r else r["model"]
        add(r["model"] if name == r["model"] else f"{r['model']} ({name})", r.get("accuracy", {}))
    for b in refs.get("baselines", []):
        add(f"baseline: {b['label']}", b["accuracy"])
    if b_rms:
        table.add_row(
            "bound: Cramér–Rao, one reading",
            figure(b_rms),
            figure(bound.get("median_deg")),
            figure(bound.get("p95_deg")),
            "–",
            "1.00×",
        )
    con.print(table)
    if b_rms:
        con.print(escape(f"bound: noise {bound['noise']}; layout: {bound['geometry']}"))
    for line in flags(out["models"], refs):
        con.print(escape(line))


# ---- info -----------------------------------------------------------------------------------


def model_info_text(d: dict[str, Any]) -> str:
    """``joint-calib info MODEL_DIR``'s lines, from :func:`~.model_dir.describe`."""
    m = d["metrics"]
    joint = d["joint"] if isinstance(d["joint"], dict) else {}
    lines = [
        f"{d['path']}: model {d['model']} ({d['summary']})",
        f"  architecture: {', '.join(f'{k} {v}' for k, v in d['architecture'].items())}; "
        f"window {d['window']}",
        f"  joint {joint.get('name')!r} id {joint.get('id')}, Euler {d['euler']!r}, "
        f"{d['sensor_count']} sensors (ids {d['sensor_ids']}), magnet layout "
        f"{d['magnet_layout'] or 'not described'}",
        f"  trained on dataset {d['dataset']['path']} (fingerprint {d['dataset']['fingerprint']}): "
        f"{d['trained_rows']['train']} train rows, {d['trained_rows']['val']} val rows",
        f"  training: stop {d['training']['stop_reason']}, best epoch "
        f"{d['training']['best_epoch']}/{d['training']['epochs_run']}, "
        f"{figure(d['training']['train_seconds'], 0)} s"
        + (
            " — INTERRUPTED by Ctrl-C: the best epoch so far, not a finished run"
            if d["training"].get("interrupted")
            else ""
        ),
    ]
    if d["training"].get("coverage_fill"):
        lines.append(f"  {d['training']['coverage_fill']}")
    for s in ("val", "test"):
        lines.append(
            f"  {s}: geodesic RMSE {figure(m[s]['geodesic_rmse_deg'])}°, median "
            f"{figure(m[s]['geodesic_median_deg'])}°, MSE {figure(m[s]['mse_rad2'])} rad² over "
            f"{m[s]['frames']} frames"
        )
    uses = ["commanded targets"] if d["needs_targets"] else []
    lines.append(
        f"  inputs: readings and flags{' + ' + uses[0] if uses else ''}; uncertainty: "
        f"{'yes' if d['has_uncertainty'] else 'no'}; exports: {', '.join(d['exports']) or 'none'}"
    )
    created = d["created"] if isinstance(d["created"], dict) else {}
    lines.append(
        f"  written by joint-calib {d['software_version']} at {created.get('utc')}; every file "
        "matches its sha256"
    )
    return "\n".join(lines)


# ---- bound ----------------------------------------------------------------------------------


def deg(v: float) -> str:
    return f"{v:.3f}°" if math.isfinite(v) else "∞"


def pose(q: list[float]) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in q) + ") rad"


def print_bound(r: dict[str, Any]) -> None:
    """``bound``'s report: the map over the limits, its regions, the dataset's poses."""
    con = console()
    lim = r["limits"]
    say = lambda s: con.print(escape(s))  # noqa: E731
    say(
        f"Cramér–Rao bound of the joint's orientation from one reading — {r['magnets']} magnets, "
        f"{r['sensors']} sensors; layout: {r['layout']}"
    )
    say(f"noise: {r['noise']['text']}")
    say(
        f"over the limits ({lim['poses']} poses on a {lim['grid_step_deg']:.3g}° "
        f"grid in joint-angle space): geodesic RMS bound median {deg(lim['median_deg'])}, "
        f"p95 {deg(lim['p95_deg'])}, worst {deg(lim['max_deg'])} at q = "
        f"{pose(lim['worst_pose_rad'])}; RMS over the limits {deg(lim['rms_deg'])}"
    )
    share = lim["weakest_axis_share"]
    top = max(share, key=share.get)
    say(
        "hardest direction to observe: a turn about the ball's "
        + ", ".join(
            f"{a} in {100 * share[a]:.0f} %" for a in sorted(share, key=lambda a: -share[a])
        )
        + f" of the poses (mostly {top})"
    )
    say(
        f"badly observable (bound > {lim['bad_factor']:g} × median = "
        f"{deg(lim['bad_threshold_deg'])}): {100 * lim['bad_fraction']:.1f} % of the limits"
        + (f", {lim['unobservable']} poses not observable at all" if lim["unobservable"] else "")
    )
    con.print(_regions_table(lim["regions"]))
    d = r.get("dataset")
    if d:
        if d.get("available"):
            say(
                f"at {d['path']}'s {d['split']} poses ({d['poses']} rows): RMS "
                f"{deg(d['rms_deg'])}, median {deg(d['median_deg'])}, "
                f"p95 {deg(d['p95_deg'])}, worst "
                f"{deg(d['max_deg'])}"
                + (
                    f"; {d['unobservable']} rows with fewer than 2 usable sensors left out"
                    if d["unobservable"]
                    else ""
                )
            )
        else:
            say(f"at the dataset's poses: no bound ({d['reason']})")
    if r.get("map_file"):
        say(f"wrote {r['map_file']}: {lim['poses']} poses")


def _regions_table(regions: list[dict[str, Any]]) -> Table:
    """The worst five regions of the limits, then the best (the rest elided)."""
    table = Table(
        title="regions (a 3×3×3 partition of the limits), worst first", title_justify="left"
    )
    for col in ("q0 (rad)", "q1 (rad)", "q2 (rad)", "poses", "median (°)", "p95 (°)", "bad"):
        table.add_column(col, justify="right")
    for reg in regions[:5] + ([None] + regions[-1:] if len(regions) > 6 else regions[5:]):
        if reg is None:
            table.add_row("…", "", "", "", "", "", "")
            continue
        lo, hi = reg["q_min_rad"], reg["q_max_rad"]
        table.add_row(
            *(f"{a:+.2f} … {b:+.2f}" for a, b in zip(lo, hi, strict=True)),
            str(reg["poses"]),
            f"{reg['median_deg']:.3f}",
            f"{reg['p95_deg']:.3f}",
            f"{100 * reg['bad_fraction']:.0f} %",
        )
    return table
