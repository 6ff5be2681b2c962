"""``joint-calib train``, ``evaluate`` and ``predict``."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import click
import numpy as np

from joint_calib.options import output_option, seed_option

from . import registry
from .schedule import DEFAULT_CLIP_RATIO, DEFAULT_KL_WEIGHT, DEFAULT_WEIGHT_DECAY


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


def _defaults(attr: str) -> str:
    """``mlp 256, lstm 256, dvbf 32``: one training default of every family that has it."""
    out = []
    for name in registry.names():
        try:
            value = getattr(registry.get(name), attr, None)
        except Exception:  # noqa: BLE001 - a broken family must not break --help
            continue
        if value is not None:
            out.append(f"{name} {value:g}")
    return ", ".join(out) or "the model's own"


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
@output_option(
    "MODEL_DIR to write.",
    required=True,
)
@click.option(
    "--epochs",
    type=int,
    default=None,
    help="Upper bound on epochs (early stopping ends sooner). Default: 300, or none with "
    "--max-minutes (the budget ends training: small datasets have short epochs).",
)
@click.option(
    "--max-minutes",
    type=float,
    default=None,
    help="Training time budget; the learning rate decays over it and the bar counts it.",
)
@seed_option("Seed for initialisation, shuffling and dropout.")
@click.option(
    "--device",
    type=click.Choice(["cpu", "cuda"]),
    default="cpu",
    show_default=True,
    help="Where torch trains (cuda: an NVIDIA GPU torch can see).",
)
@click.option(
    "--batch-size",
    type=int,
    default=None,
    help="Training batch. Default per model: " + _defaults("default_batch") + ".",
)
@click.option(
    "--lr",
    type=float,
    default=None,
    help="Adam learning rate. Default per model: " + _defaults("default_lr") + " (the paper: "
    "5e-4).",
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
    "--dropout",
    type=float,
    default=None,
    help="Dropout between the MLP's or the LSTM's layers (default 0: the paper's LSTM used 0.2, "
    "which cost 3x the error on 30 simulated minutes).",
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
    help="Torch CPU threads for training. Default: 1, the safe choice on a shared machine (on a "
    "busy 2-core one, 2 threads ran 4x slower); on a machine left to the training, 2 threads make "
    "an LSTM step about 1.4x faster.",
)
@click.option(
    "--augment-spikes",
    type=float,
    default=0.0,
    show_default=True,
    help="Probability per sensor reading of an injected unflagged jump (10–30 mT) in the training "
    "inputs, labels untouched; teaches robustness to spikes. 0 = the paper's training.",
)
@click.option(
    "--fit-seconds",
    type=float,
    default=None,
    help="physics: fit the geometry on the train split's first S seconds only (default: "
    "readings spread over the whole split).",
)
@click.option(
    "--weight-decay",
    type=float,
    default=DEFAULT_WEIGHT_DECAY,
    show_default=True,
    help="AdamW's decoupled weight decay.",
)
@click.option(
    "--input-noise",
    type=float,
    default=1.0,
    show_default=True,
    help="Uniform noise added to training readings, in quantisation steps (the step calibrate "
    "learned per sensor axis); 0 = none.",
)
@click.option(
    "--kl-weight",
    type=float,
    default=DEFAULT_KL_WEIGHT,
    show_default=True,
    help="dvbf: the KL term's weight once warmed up; 1 is the exact ELBO, lower lets the "
    "posterior sharpen to what the sensors resolve (on 30 simulated minutes, 5 minutes of "
    "training: 1 left 2.35x the bound, 0.03 1.77x).",
)
@click.option(
    "--average-epochs",
    type=float,
    default=None,
    help="Validate and keep an exponential moving average of the weights over about this many "
    "epochs (the learned models, +physics ones included); 0 = the weights as trained. Default "
    "per model: " + _defaults("default_average_epochs") + ".",
)
@click.option(
    "--clip-ratio",
    type=float,
    default=DEFAULT_CLIP_RATIO,
    show_default=True,
    help="Clip each step's gradient norm to this many times the running average of the norms "
    "before it, so that one unlucky batch cannot throw the weights out of their basin; 0 = off.",
)
@click.option(
    "--search",
    type=int,
    default=0,
    show_default=True,
    help="Random-search N settings (learning rate, weight decay, batch, input noise, width) on "
    "val within --max-minutes, then train the best on the rest of the budget.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing MODEL_DIR.")
@click.option("--quiet", is_flag=True, help="No progress display.")
def train(
    dataset: Path,
    kind: str,
    out: Path,
    epochs: int | None,
    max_minutes: float | None,
    seed: int,
    device: str,
    batch_size: int | None,
    lr: float | None,
    patience: int,
    window: int | None,
    dropout: float | None,
    steps_per_epoch: int | None,
    threads: int | None,
    augment_spikes: float,
    fit_seconds: float | None,
    weight_decay: float,
    input_noise: float,
    kl_weight: float,
    average_epochs: float | None,
    clip_ratio: float,
    search: int,
    force: bool,
    quiet: bool,
) -> None:
    """Train an orientation estimator on DATASET's train split.

    Selects on the val split (geodesic RMSE), stops early, and writes MODEL_DIR: model.safetensors,
    config.json, trained_rows.safetensors (fingerprints of the train/val rows),
    training_curve.csv and metrics.json (val and test accuracy of the best checkpoint). Ctrl-C
    stops training and keeps the best checkpoint so far. Frames with invalid ground truth never
    enter a loss or a metric; windows never cross an episode or split boundary.
    A run is seeded and reproducible when it stops by epochs or early stopping; with --max-minutes
    the learning rate follows a cosine decay over the wall-clock budget, so where it stops (and
    the schedule) depends on the machine's speed.

    The model directory is written whole when training ends: a killed run leaves none (or, with
    --force, the previous one). `joint-calib info MODEL_DIR` describes it.

    \b
    Examples:
      joint-calib train demo/dataset --model lstm --max-minutes 2 --force -o demo/lstm
      joint-calib train demo/dataset --model dvbf --max-minutes 10 -o DVBF_MODEL
      joint-calib train demo/dataset --model mlp --epochs 20 --seed 3 -o MLP_MODEL
      joint-calib train demo/dataset --model physics -o PHYSICS_MODEL
    """
    from joint_calib.calibrate.dataset import load_dataset

    from .training import TrainSettings, train_model

    arch: dict[str, Any] = {}
    for key, value in (("window", window), ("dropout", dropout), ("fit_seconds", fit_seconds)):
        if value is None:
            continue
        option = "--" + key.replace("_", "-")
        if key not in registry.get(kind).arch_options:
            takes = [n for n in registry.names() if key in registry.get(n).arch_options]
            raise click.BadParameter(
                f"{option} applies to --model {' or '.join(takes)} only", param_hint=option
            )
        arch[key] = value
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
        weight_decay=weight_decay,
        input_noise=input_noise,
        kl_weight=kl_weight,
        average_epochs=average_epochs,
        grad_clip_ratio=clip_ratio,
        search=search,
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
    "--split",
    type=click.Choice(["train", "val", "test"]),
    default="test",
    show_default=True,
    help="The dataset split to score.",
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
@seed_option("Seed for choosing and shaping the events.")
@click.option("--no-speed", is_flag=True, help="Skip the streaming/batch speed measurement.")
@click.option(
    "--speed-readings",
    type=int,
    default=3000,
    show_default=True,
    help="Readings streamed one at a time for the latency figures.",
)
@click.option("--quiet", is_flag=True, help="No progress display.")
def evaluate(
    paths: tuple[Path, ...],
    split: str,
    as_json: bool,
    events: int,
    spike_mT: float,
    seed: int,
    no_speed: bool,
    speed_readings: int,
    quiet: bool,
) -> None:
    """Evaluate one or more models on a DATASET split: accuracy, robustness, speed.

    Accuracy on valid frames only: MSE in rad² per Euler angle and combined (the paper's
    figure), RMSE in degrees, geodesic error (RMSE, mean, median, p95, max). Robustness: the
    same split with injected single-sample jumps, frozen runs and error values; the peak output
    deviation and the error increase around each event. Speed: one reading at a time on one CPU
    thread (p50/p99 latency, sustained Hz) and batch throughput. With several models the events
    are the same for all and the DVBF/LSTM peak-deviation ratio is reported.

    Under the table, in words: a model trained on another rig (joint, magnet layout), a model not
    trained on this dataset, and split rows that were the model's own training or validation rows
    (by row fingerprint; then the figures are not a test). A different sensor count, Euler
    convention or sensor ids is refused.

    \b
    Examples:
      joint-calib evaluate demo/lstm demo/dataset
      joint-calib evaluate demo/lstm DVBF_MODEL demo/dataset --json   # after training DVBF_MODEL
      joint-calib evaluate demo/lstm demo/dataset --split val --no-speed --events 0
    """
    if len(paths) < 2:
        raise click.UsageError("expected MODEL_DIR... DATASET (at least one model and one dataset)")
    _check_evaluate_options(events, spike_mT, seed, speed_readings, no_speed)
    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.errors import DatasetError

    from .data import rows_from_dataset
    from .model_dir import load_model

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
    options = dict(
        with_robustness=events > 0,
        with_speed=not no_speed,
        events_per_kind=events,
        seed=seed,
        spike_mT=spike_mT,
        speed_readings=speed_readings,
    )
    out = _evaluate_all(loaded, ds, rows, split, options, progress=not quiet)
    if as_json:
        from joint_calib.files import dumps_json

        click.echo(dumps_json(out, indent=None if len(loaded) > 1 else 2), nl=False)
    else:
        _print_table(out)


def _check_evaluate_options(
    events: int, spike_mT: float, seed: int, speed_readings: int, no_speed: bool
) -> None:
    from joint_calib.errors import UserError

    # numpy/torch would crash on these far into the run, or quietly skip what was asked for
    if events < 0:
        raise UserError(f"--events {events}: expected 0 (skip robustness) or more")
    if not spike_mT > 0 or not math.isfinite(spike_mT):
        raise UserError(f"--spike-mT {spike_mT}: expected a jump size above 0 mT")
    if seed < 0:
        raise UserError(f"--seed {seed}: expected a non-negative integer")
    if speed_readings < 1 and not no_speed:
        raise UserError(
            f"--speed-readings {speed_readings}: expected at least 1 (or pass --no-speed)"
        )


def _evaluate_all(
    loaded: list, ds: Any, rows: Any, split: str, options: dict, *, progress: bool
) -> dict[str, Any]:
    from .evaluate import evaluate as run_eval
    from .evaluate import peak_ratio
    from .progress import StepProgress

    results = []
    stages = 1 + 3 * options["with_robustness"] + options["with_speed"]
    for d, model, config in loaded:
        notes, facts = _model_notes(d, config, ds, rows, split)
        with StepProgress(f"evaluate {Path(d).name}", stages, enabled=progress) as bar:
            r = run_eval(model, config, rows, split, ds.euler, step=bar.step, **options)
        r["model_dir"] = str(d)
        r.update(facts)
        r["notes"] = notes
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
    if "dvbf" in by_kind and "lstm" in by_kind and options["with_robustness"]:
        out["dvbf_over_lstm_peak_deviation"] = {
            k: peak_ratio(by_kind["dvbf"], by_kind["lstm"], k)
            for k in ("spike", "frozen", "error_value")
        }
    return out


def _model_notes(
    model_dir: Path, config: dict, ds: Any, rows: Any, split: str
) -> tuple[list[str], dict[str, Any]]:
    """What the table must say about this model on this dataset (refusing what cannot be read)."""
    from . import model_dir as md
    from .compat import check_compatible
    from .predict import dataset_identity

    notes = check_compatible(
        config, dataset_identity(ds), ds.sensor_count, where=ds.path, what="dataset"
    )
    same = md._get(config, "dataset", "fingerprint") == ds.fingerprint
    if not same:
        notes.append("not trained on this dataset")
    ids = md.row_ids(rows.take(np.flatnonzero(rows.split == split)))
    sketches = md.read_sketches(model_dir, config)
    own = {"test": ("train", "val"), "val": ("train",), "train": ()}[split]
    overlap = {}
    for s in own:
        total = md._get(config, "trained_rows", s, "rows")
        total = total if isinstance(total, int) else len(sketches.get(s, ()))
        overlap[s] = md.overlap(ids, sketches.get(s, np.zeros(0, np.uint64)), total)
        if overlap[s] > 0:
            notes.append(
                f"{100 * overlap[s]:.1f} % of these {split} rows were the model's {s} rows (row "
                f"fingerprints): not a {split} score"
            )
    return notes, {"trained_on_this_dataset": same, "overlap_with_trained_rows": overlap}


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float) and digits == 0:
        return f"{v:.0f}"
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
    if any("pred_std_deg" in r.get("accuracy", {}) for r in models):
        row("predicted std mean (°)", lambda r: a(r)["pred_std_deg"]["mean"])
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
    for r in models:
        for note in r.get("notes", []):
            console.print(f"note: {r['model']} ({r['model_dir']}): {note}", markup=False)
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
@output_option(
    "Predictions file to write: .parquet (with metadata; viz reads it) or .csv. Required with "
    "SOURCE."
)
@click.option(
    "--export",
    "export_fmt",
    type=click.Choice(["onnx", "torchscript"]),
    default=None,
    help="Also write a deployable model (checked against torch); onnx needs the export extra.",
)
@click.option(
    "--export-path",
    type=click.Path(path_type=Path),
    default=None,
    help="Where to write the export. Default: MODEL_DIR/model.onnx or MODEL_DIR/model.ts.pt.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing -o or export file.")
@click.option("--quiet", is_flag=True, help="No progress display.")
def predict(
    model_dir: Path,
    source: Path | None,
    out: Path | None,
    export_fmt: str | None,
    export_path: Path | None,
    force: bool,
    quiet: bool,
) -> None:
    """Predict the joint's orientation for every magnetic sample of a log or a dataset.

    SOURCE is an MCAP log from joint-calib collect (no ground truth needed) or a dataset
    directory (then ground truth, split and the geodesic error are included). Each episode / log
    stream is processed like the streaming estimator would see it, one reading after another.
    --export writes an ONNX (onnxruntime) or TorchScript model whose outputs are checked against
    the torch model before it is reported; the ONNX file's metadata holds its input contract.
    Outputs are written whole, and never over an existing file without --force.

    \b
    Examples:
      joint-calib predict demo/lstm demo/session.mcap --force -o demo/predictions.parquet
      joint-calib predict demo/lstm demo/dataset -o PREDICTIONS.csv
      joint-calib predict demo/lstm --export onnx --export-path LSTM.onnx
    """
    from .model_dir import load_model

    if source is None and export_fmt is None:
        raise click.UsageError("give SOURCE (a log or dataset) with -o, or --export FORMAT")
    if source is not None and out is None:
        raise click.UsageError("-o/--output is required with SOURCE")
    if out is not None:  # before the work, not after it
        from .predictions import check_suffix

        _output_file(out, force=force, option="-o")
        check_suffix(out)
    if export_fmt is not None:
        from .export import SUFFIX

        export_path = export_path or (model_dir / ("model" + SUFFIX[export_fmt]))
        _output_file(export_path, force=force, option="--export-path")
    model, config = load_model(model_dir)
    if export_fmt is not None:
        _check_export(config, export_fmt, model_dir)
    if source is not None:
        _predict_source(model, config, model_dir, source, out, force=force, progress=not quiet)
    if export_fmt is not None:
        from joint_calib.files import atomic_output

        from .export import export_model

        with atomic_output(export_path, force=force, option="--export-path") as tmp:
            export_model(model, config, tmp, export_fmt)
        click.echo(
            f"wrote {export_path}: {export_fmt} export of {config['model']} (outputs match torch)",
            err=True,
        )


def _output_file(path: Path, *, force: bool, option: str) -> None:
    from joint_calib.errors import UserError
    from joint_calib.files import output_path

    if path.is_dir():
        raise UserError(f"is a directory; {option} names the file to write", path=path)
    output_path(path, force=force, option=option)


def _check_export(config: dict, fmt: str, model_dir: Path) -> None:
    from joint_calib.errors import ModelError

    family = registry.get(config["model"])
    if fmt not in family.export_formats:
        offered = ", ".join(family.export_formats) or "none"
        raise ModelError(
            f"model {family.name} has no {fmt} export (it exports: {offered})", path=model_dir
        )
    if fmt == "onnx":
        from joint_calib.errors import require_extra

        require_extra("onnx", extra="export", purpose="--export onnx")
        require_extra("onnxruntime", extra="export", purpose="--export onnx")


def _predict_source(
    model: Any, config: dict, model_dir: Path, source: Path, out: Path, *, force: bool,
    progress: bool,
) -> None:  # fmt: skip
    from joint_calib import __version__

    from .predict import predict_dataset, predict_log
    from .predictions import write_predictions
    from .progress import StepProgress

    warn = lambda m: click.echo(f"warning: {m}", err=True)  # noqa: E731
    with StepProgress(f"predict {Path(model_dir).name}", 3, enabled=progress) as bar:
        bar.step(f"reading {source.name}")
        if source.is_dir():
            from joint_calib.calibrate.dataset import load_dataset

            ds = load_dataset(source)
            bar.step("predicting")
            df, notes = predict_dataset(model, config, ds)
            kind = "dataset"
        else:
            bar.step("predicting")
            df, notes = predict_log(model, config, source, warn=warn)
            kind = "log"
        bar.step(f"writing {out.name}")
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
            "notes": notes,
        }
        write_predictions(out, df, meta, force=force)
    for note in notes:
        warn(f"{config['model']} ({model_dir}): {note}")
    extra = ""
    if kind == "dataset":
        test = df[(df["split"] == "test") & df["gt_valid"]]
        if len(test):
            extra = f"; test rows median geodesic error {test['error_deg'].median():.3f}°"
    click.echo(f"wrote {out}: {len(df)} predictions from {kind} {source}{extra}", err=True)


def model_info(path: Path, as_json: bool) -> None:
    """``joint-calib info MODEL_DIR``: what the model is, what it was trained on, how it scored."""
    from joint_calib.files import dumps_json

    from .model_dir import describe

    d = describe(path)
    if as_json:
        click.echo(dumps_json(d), nl=False)
        return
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
        f"{_fmt(d['training']['train_seconds'], 0)} s",
    ]
    for s in ("val", "test"):
        lines.append(
            f"  {s}: geodesic RMSE {_fmt(m[s]['geodesic_rmse_deg'])}°, median "
            f"{_fmt(m[s]['geodesic_median_deg'])}°, MSE {_fmt(m[s]['mse_rad2'])} rad² over "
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
    click.echo("\n".join(lines))
