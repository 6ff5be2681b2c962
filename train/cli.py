"""``joint-calib train``, ``evaluate`` and ``predict``."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import click

from . import registry


class ModelKind(click.ParamType):
    """``--model``: any registered family (checked when parsed, so a family registered after
    import is accepted; a typo gets "did you mean")."""

    name = "model"

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return "[" + "|".join(registry.names()) + "]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        from joint_calib.errors import UserError

        try:
            return registry.get(value, error=UserError).name
        except UserError as exc:
            self.fail(str(exc), param, ctx)


def _model_help() -> str:
    lines = []
    for name in registry.names():
        try:
            lines.append(f"{name}: {registry.get(name).summary}")
        except Exception:  # noqa: BLE001 - a broken family must not break --help
            lines.append(name)
    return "; ".join(lines) + "."


@click.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "--model",
    "kind",
    type=ModelKind(),
    default=registry.DEFAULT,
    show_default=True,
    help=_model_help(),
)
@click.option(
    "-o",
    "--output",
    "out",
    type=click.Path(path_type=Path),
    required=True,
    help="MODEL_DIR to write.",
)
@click.option(
    "--epochs",
    type=int,
    default=300,
    show_default=True,
    help="Upper bound on epochs (early stopping ends sooner).",
)
@click.option(
    "--max-minutes",
    type=float,
    default=None,
    help="Stop after this much training time (best checkpoint kept).",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed for initialisation, shuffling and dropout.",
)
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option(
    "--batch-size",
    type=int,
    default=None,
    help="Default: 256 windows (mlp, lstm), 32 chunks of 64 rows (dvbf).",
)
@click.option(
    "--lr",
    type=float,
    default=None,
    help="Adam learning rate. Default: 2e-3 (mlp), 3e-3 (lstm), 1e-3 (dvbf); the paper used 5e-4.",
)
@click.option(
    "--patience",
    type=int,
    default=15,
    show_default=True,
    help="Epochs without a better validation error before stopping.",
)
@click.option(
    "--window",
    type=int,
    default=None,
    help="LSTM window (readings); the paper's 5 by default. Same in training and inference.",
)
@click.option(
    "--steps-per-epoch",
    type=int,
    default=None,
    help="Cap on optimiser steps per epoch (quick trials).",
)
@click.option(
    "--threads",
    type=int,
    default=None,
    help="Torch CPU threads for training. Default: 1 (faster than 2 on a shared 2-core machine).",
)
@click.option(
    "--augment-spikes",
    type=float,
    default=0.0,
    show_default=True,
    help="Probability per sensor reading of an injected unflagged jump (10–30 mT) in the training "
    "inputs, labels untouched; teaches robustness to spikes. 0 = the paper's training.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing MODEL_DIR.")
@click.option("--quiet", is_flag=True, help="No progress display.")
def train(
    dataset: Path,
    kind: str,
    out: Path,
    epochs: int,
    max_minutes: float | None,
    seed: int,
    device: str,
    batch_size: int | None,
    lr: float | None,
    patience: int,
    window: int | None,
    steps_per_epoch: int | None,
    threads: int | None,
    augment_spikes: float,
    force: bool,
    quiet: bool,
) -> None:
    """Train an orientation estimator on DATASET's train split.

    Selects on the val split (geodesic RMSE), stops early, and writes MODEL_DIR: model.safetensors,
    config.json, training_curve.csv and metrics.json (val and test accuracy of the best
    checkpoint). Ctrl-C stops training and keeps the best checkpoint so far. Frames with invalid
    ground truth never enter a loss or a metric; windows never cross an episode or split boundary.
    A run is seeded and reproducible when it stops by epochs or early stopping; with --max-minutes
    the learning rate follows a cosine decay over the wall-clock budget, so where it stops (and
    the schedule) depends on the machine's speed.

    \b
    Examples:
      joint-calib train data/session --model lstm -o models/lstm
      joint-calib train data/session --model dvbf --max-minutes 10 -o models/dvbf
      joint-calib train data/session --model mlp --epochs 20 --seed 3 -o models/mlp
    """
    from joint_calib.calibrate.dataset import load_dataset

    from .training import TrainSettings, train_model

    arch: dict[str, Any] = {}
    if window is not None:
        takes = [n for n in registry.names() if "window" in registry.get(n).arch_options]
        if "window" not in registry.get(kind).arch_options:
            raise click.BadParameter(
                f"--window applies to --model {' or '.join(takes)} only", param_hint="--window"
            )
        arch["window"] = window
    settings = TrainSettings(
        model=kind,
        epochs=epochs,
        max_minutes=max_minutes,
        seed=seed,
        device=device,
        batch_size=batch_size,
        lr=lr,
        patience=patience,
        steps_per_epoch=steps_per_epoch,
        threads=threads,
        arch=arch,
        augment_spikes=augment_spikes,
    )
    settings.check()  # before reading the dataset
    from .model_dir import check_output

    check_output(out, force=force)
    ds = load_dataset(dataset)
    result = train_model(ds, out, settings, progress=not quiet, force=force)
    m = result.metrics
    test = m["test"].get("geodesic_deg", {})
    click.echo(
        f"wrote {out}: {kind}, best epoch {m['best_epoch']}/{m['epochs_run']} "
        f"({m['stop_reason']}), {m['train_seconds']:.0f} s; test geodesic RMSE "
        f"{test.get('rmse', math.nan):.3f}°, MSE "
        f"{m['test'].get('mse_rad2', {}).get('combined', math.nan):.3g} rad²" + _standing(kind, m),
        err=True,
    )


def _standing(kind: str, metrics: dict[str, Any]) -> str:
    from .references import standing_text

    text = standing_text(kind, metrics.get("test", {}), metrics.get("references", {}))
    return f"; {text}" if text else ""


@click.command()
@click.argument(
    "paths",
    nargs=-1,
    required=True,
    type=click.Path(path_type=Path),
    metavar="MODEL_DIR... DATASET",
)
@click.option(
    "--split", type=click.Choice(["train", "val", "test"]), default="test", show_default=True
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object with every figure.")
@click.option(
    "--events",
    type=int,
    default=20,
    show_default=True,
    help="Injected events per fault kind (0 = skip robustness).",
)
@click.option(
    "--spike-mT",
    "spike_mT",
    type=float,
    default=20.0,
    show_default=True,
    help="Size of the injected single-sample jumps.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed for choosing and shaping the events.",
)
@click.option("--no-speed", is_flag=True, help="Skip the streaming/batch speed measurement.")
@click.option("--speed-readings", type=int, default=3000, show_default=True)
def evaluate(
    paths: tuple[Path, ...],
    split: str,
    as_json: bool,
    events: int,
    spike_mT: float,
    seed: int,
    no_speed: bool,
    speed_readings: int,
) -> None:
    """Evaluate one or more models on a DATASET split: accuracy, robustness, speed.

    Accuracy on valid frames only: MSE in rad² per Euler angle and combined (the paper's
    figure), RMSE in degrees, geodesic error (RMSE, mean, median, p95, max). Robustness: the
    same split with injected single-sample jumps, frozen runs and error values; the peak output
    deviation and the error increase around each event. Speed: one reading at a time on one CPU
    thread (p50/p99 latency, sustained Hz) and batch throughput. With several models the events
    are the same for all and the DVBF/LSTM peak-deviation ratio is reported.

    \b
    Examples:
      joint-calib evaluate models/lstm data/session
      joint-calib evaluate models/lstm models/dvbf data/session --json
      joint-calib evaluate models/mlp data/session --split val --no-speed --events 0
    """
    if len(paths) < 2:
        raise click.UsageError("expected MODEL_DIR... DATASET (at least one model and one dataset)")
    from joint_calib.errors import DatasetError, UserError

    # numpy/torch would crash on these far into the run, or quietly skip what was asked for
    if events < 0:
        raise UserError(f"--events {events}: expected 0 (skip robustness) or more")
    if not spike_mT > 0:
        raise UserError(f"--spike-mT {spike_mT}: expected a jump size above 0 mT")
    if seed < 0:
        raise UserError(f"--seed {seed}: expected a non-negative integer")
    if speed_readings < 1 and not no_speed:
        raise UserError(
            f"--speed-readings {speed_readings}: expected at least 1 (or pass --no-speed)"
        )
    import numpy as np

    from joint_calib.calibrate.dataset import load_dataset

    from .data import rows_from_dataset
    from .evaluate import evaluate as run_eval
    from .evaluate import peak_ratio
    from .model_dir import load_model
    from .predict import _check_sensors

    *model_dirs, dataset = paths
    loaded = [(d, *load_model(d)) for d in model_dirs]  # fail on a bad model before any work
    ds = load_dataset(dataset)
    rows = rows_from_dataset(ds)
    if not np.any((rows.split == split) & rows.gt_valid):
        raise DatasetError(
            f"the {split} split holds no rows with valid ground truth; choose another --split "
            "or re-split the dataset with joint-calib align --fractions",
            path=ds.path,
        )
    results = []
    for d, model, config in loaded:
        _check_sensors(config, ds.sensor_count, ds.path, "dataset")
        r = run_eval(
            model,
            config,
            rows,
            split,
            ds.euler,
            with_robustness=events > 0,
            with_speed=not no_speed,
            events_per_kind=events,
            seed=seed,
            spike_mT=spike_mT,
            speed_readings=speed_readings,
        )
        r["model_dir"] = str(d)
        r["trained_on_this_dataset"] = (
            config.get("dataset", {}).get("fingerprint") == ds.fingerprint
        )
        results.append(r)
    out: dict[str, Any] = {
        "dataset": str(ds.path),
        "fingerprint": ds.fingerprint,
        "split": split,
        "models": results,
    }
    from .references import references, standing

    out["references"] = references(ds, rows, split)
    for r in results:
        r["standing"] = standing(r.get("accuracy", {}), out["references"])
    by_kind = {r["model"]: r for r in results}
    if "dvbf" in by_kind and "lstm" in by_kind and events > 0:
        out["dvbf_over_lstm_peak_deviation"] = {
            k: peak_ratio(by_kind["dvbf"], by_kind["lstm"], k)
            for k in ("spike", "frozen", "error_value")
        }
    if as_json:
        click.echo(json.dumps(out, indent=None if len(results) > 1 else 2, default=float))
    else:
        _print_table(out)


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        if abs(v) >= 100:  # rates and throughputs: decimals there are noise
            return f"{v:.0f}"
        return f"{v:.{digits}g}" if abs(v) < 1e-2 and v != 0 else f"{v:.{digits}f}"
    return str(v)


def _print_table(out: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    models = out["models"]
    table = Table(title=f"{out['dataset']} — split {out['split']}", title_justify="left")
    table.add_column("figure")
    for r in models:
        name = Path(r["model_dir"]).name
        table.add_column(
            r["model"] if name == r["model"] else f"{r['model']}\n{name}", justify="right"
        )

    def row(label: str, getter) -> None:  # noqa: ANN001
        vals = []
        for r in models:
            try:
                vals.append(_fmt(getter(r)))
            except (KeyError, TypeError):
                vals.append("–")
        table.add_row(label, *vals)

    a = lambda r: r["accuracy"]  # noqa: E731
    row("frames scored", lambda r: a(r)["frames"])
    for q in ("q0", "q1", "q2", "combined"):
        row(f"MSE {q} (rad²)", lambda r, q=q: a(r)["mse_rad2"][q])
    for q in ("q0", "q1", "q2"):
        row(f"RMSE {q} (°)", lambda r, q=q: a(r)["rmse_deg"][q])
    for k in ("rmse", "mean", "median", "p95", "max"):
        row(f"geodesic {k} (°)", lambda r, k=k: a(r)["geodesic_deg"][k])
    row("DVBF std mean (°)", lambda r: a(r)["pred_std_deg"]["mean"])
    for kind in ("spike", "frozen", "error_value"):
        row(
            f"{kind}: peak deviation mean (°)",
            lambda r, kind=kind: r["robustness"][kind]["peak_deviation_deg"]["mean"],
        )
        row(
            f"{kind}: peak deviation max (°)",
            lambda r, kind=kind: r["robustness"][kind]["peak_deviation_deg"]["max"],
        )
        row(
            f"{kind}: error increase near event (°)",
            lambda r, kind=kind: r["robustness"][kind]["event_error_increase_deg"],
        )
    row("stream p50 (ms, 1 thread)", lambda r: r["speed"]["latency_ms"]["p50"])
    row("stream p99 (ms, 1 thread)", lambda r: r["speed"]["latency_ms"]["p99"])
    row("stream sustained (Hz)", lambda r: r["speed"]["sustained_hz"])
    row("batch (readings/s, 1 thread)", lambda r: r["speed"]["batch_readings_per_s"])
    # piped into a file or a CI log: no 80-column wrapping of the labels and the ratio line
    console = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 160)
    console.print(table)
    ratio = out.get("dvbf_over_lstm_peak_deviation")
    if ratio:
        parts = [
            f"{k}: {v['mean_peak_ratio']:.2f} (median per event {v['median_event_ratio']:.2f}, "
            f"{v['events']} events)"
            for k, v in ratio.items()
            if v
        ]
        console.print("DVBF / LSTM peak output deviation — " + "; ".join(parts))
    from .references import print_references

    print_references(console, out)


@click.command()
@click.argument("model_dir", type=click.Path(path_type=Path))
@click.argument("source", type=click.Path(path_type=Path), required=False)
@click.option(
    "-o",
    "--output",
    "out",
    type=click.Path(path_type=Path),
    default=None,
    help="Predictions file to write (.parquet). Required with SOURCE.",
)
@click.option(
    "--export",
    "export_fmt",
    type=click.Choice(["onnx", "torchscript"]),
    default=None,
    help="Also write a deployable model (checked against torch).",
)
@click.option(
    "--export-path",
    type=click.Path(path_type=Path),
    default=None,
    help="Where to write the export. Default: MODEL_DIR/model.onnx or MODEL_DIR/model.ts.pt.",
)
def predict(
    model_dir: Path,
    source: Path | None,
    out: Path | None,
    export_fmt: str | None,
    export_path: Path | None,
) -> None:
    """Predict the joint's orientation for every magnetic sample of a log or a dataset.

    SOURCE is an MCAP log from joint-calib collect (no ground truth needed) or a dataset
    directory (then ground truth, split and the geodesic error are included). Each episode / log
    stream is processed like the streaming estimator would see it, one reading after another.
    --export writes an ONNX (onnxruntime) or TorchScript model whose outputs are checked against
    the torch model before it is reported.

    \b
    Examples:
      joint-calib predict models/lstm session.mcap -o predictions.parquet
      joint-calib predict models/dvbf data/session -o dvbf.parquet
      joint-calib predict models/lstm --export onnx
    """
    from joint_calib import __version__

    from .model_dir import load_model

    if source is None and export_fmt is None:
        raise click.UsageError("give SOURCE (a log or dataset) with -o, or --export FORMAT")
    if source is not None and out is None:
        raise click.UsageError("-o/--output is required with SOURCE")
    from joint_calib.calibrate.dataset import check_output_file

    if out is not None:  # before the work, not after it
        check_output_file(out)
    if export_path is not None:
        check_output_file(export_path, "--export-path")
    model, config = load_model(model_dir)
    if source is not None:
        from .predict import predict_dataset, predict_log
        from .predictions import write_predictions

        if source.is_dir():
            from joint_calib.calibrate.dataset import load_dataset

            ds = load_dataset(source)
            df = predict_dataset(model, config, ds)
            kind = "dataset"
        else:
            df = predict_log(
                model, config, source, warn=lambda m: click.echo(f"warning: {m}", err=True)
            )
            kind = "log"
        meta = {
            "model": config["model"],
            "model_dir": str(model_dir),
            "source": str(source),
            "source_kind": kind,
            "euler": config["euler"],
            "software_version": __version__,
            "time_source": "dataset time_ns"
            if kind == "dataset"
            else "magnetic log_time (host receive)",
            "model_dataset_fingerprint": config.get("dataset", {}).get("fingerprint"),
        }
        write_predictions(out, df, meta)
        extra = ""
        if kind == "dataset":
            test = df[(df["split"] == "test") & df["gt_valid"]]
            if len(test):
                extra = f"; test rows median geodesic error {test['error_deg'].median():.3f}°"
        click.echo(f"wrote {out}: {len(df)} predictions from {kind} {source}{extra}", err=True)
    if export_fmt is not None:
        from .export import SUFFIX, export_model

        path = export_path or (model_dir / ("model" + SUFFIX[export_fmt]))
        export_model(model, config, path, export_fmt)
        click.echo(
            f"wrote {path}: {export_fmt} export of {config['model']} (outputs match torch)",
            err=True,
        )
