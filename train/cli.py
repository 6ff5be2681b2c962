"""``joint-calib train``, ``evaluate`` and ``predict``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

import click

from joint_calib.options import output_option, rig_option, seed_option

from . import registry
from .fit_records import ArchValue, FillMode
from .schedule import DEFAULT_CLIP_RATIO, DEFAULT_KL_WEIGHT, DEFAULT_WEIGHT_DECAY

if TYPE_CHECKING:
    from .settings import TrainSettings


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
@rig_option(
    "physics models: the rig file (or shipped rig's name) whose [[sim.magnets]] and "
    "[[sim.sensors]] the geometry fit starts from, for a dataset whose rig has none. Default: "
    "the dataset's rig, else a layout fitted from the data (multi-start, chosen on val).",
    dest="rig",
)
@click.option(
    "--physics-fill",
    type=click.Choice(list(get_args(FillMode))),
    default="auto",
    show_default=True,
    help="mlp, lstm, dvbf: also train on readings at poses the session did not reach, made from "
    "the train split's own readings and the physics model fitted to it (auto: where the rig has a "
    "magnet/sensor layout and that model beats kNN on val; the fit costs ~10 s of the budget). "
    "On 30 simulated minutes the MLP's error at test poses 5° or more from every train pose was "
    "3.2-3.8x the bound without it.",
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
@click.option(
    "--keep-partial",
    is_flag=True,
    help="On Ctrl-C, replace an existing MODEL_DIR (--force) with the best epoch so far "
    "(default: the existing model is kept).",
)
@click.option("--quiet", is_flag=True, help="No progress display.")
def train(
    dataset: Path, out: Path, force: bool, keep_partial: bool, quiet: bool, **options: Any
) -> None:
    """Train an orientation estimator on DATASET's train split.

    Selects on the val split (geodesic RMSE), stops early, and writes MODEL_DIR: model.safetensors,
    config.json, trained_rows.safetensors (fingerprints of the train/val rows),
    training_curve.csv and metrics.json (val and test accuracy of the best checkpoint). Ctrl-C
    stops training (exit 130): the best checkpoint so far is written, marked interrupted, where
    no model was; an existing model (--force) is kept unless --keep-partial. Frames with invalid
    ground truth never enter a loss or a metric; windows never cross an episode or split boundary.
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
      joint-calib train LEGACY_DATASET --model physics --rig sim-roboy-legacy -o PHYSICS_MODEL
    """
    import time

    started = time.monotonic()  # --max-minutes counts from here, before torch is imported
    from .render import train_line
    from .training import train_dataset

    settings = _settings(options)
    result = train_dataset(
        dataset,
        out,
        settings,
        progress=not quiet,
        force=force,
        keep_partial=keep_partial,
        started=started,
    )
    for note in result.notes:
        click.echo(f"note: {note}", err=True)
    click.echo(train_line(out, settings.model, result.metrics), err=True)
    if result.interrupted:
        from joint_calib.errors import Interrupted

        raise Interrupted(
            f"training stopped by Ctrl-C; {out} holds the best epoch so far "
            f"({result.metrics['best_epoch']} of {result.metrics['epochs_run']}), marked "
            "interrupted in its config.json"
        )


ARCH_OPTIONS = ("window", "dropout", "fit_seconds")
"""``train``'s options that set a family's architecture (each family names those it takes)."""


def _settings(options: dict[str, Any]) -> TrainSettings:
    """The options as :class:`TrainSettings`; an architecture option the model does not take is
    a usage error naming the models that do."""
    from .training import TrainSettings

    kind = options.pop("kind")
    arch: dict[str, ArchValue] = {}
    for key in ARCH_OPTIONS:
        value = options.pop(key)
        if value is None:
            continue
        option = "--" + key.replace("_", "-")
        if key not in registry.get(kind).arch_options:
            takes = [n for n in registry.names() if key in registry.get(n).arch_options]
            raise click.BadParameter(
                f"{option} applies to --model {' or '.join(takes)} only", param_hint=option
            )
        arch[key] = value
    rig = options.pop("rig")
    return TrainSettings(
        model=kind,
        arch=arch,
        grad_clip_ratio=options.pop("clip_ratio"),
        rig=str(rig) if rig is not None else None,
        **options,
    )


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
    from .evaluation import EvaluateOptions, evaluate_models

    *model_dirs, dataset = paths
    options = EvaluateOptions(events, spike_mT, seed, not no_speed, speed_readings)
    out = evaluate_models(model_dirs, dataset, split, options, progress=not quiet)
    if as_json:
        from joint_calib.files import dumps_json

        click.echo(dumps_json(out, indent=None if len(model_dirs) > 1 else 2), nl=False)
    else:
        from .render import print_evaluation

        print_evaluation(out)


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
    if source is None and export_fmt is None:
        raise click.UsageError("give SOURCE (a log or dataset) with -o, or --export FORMAT")
    if source is not None and out is None:
        raise click.UsageError("-o/--output is required with SOURCE")
    from .predict import predict_command

    predict_command(
        model_dir,
        source,
        out,
        export_fmt,
        export_path,
        force=force,
        progress=not quiet,
        say=lambda line: click.echo(line, err=True),
        warn=lambda note: click.echo(f"warning: {note}", err=True),
    )


def model_info(path: Path, as_json: bool) -> None:
    """``joint-calib info MODEL_DIR``: what the model is, what it was trained on, how it scored."""
    from joint_calib.files import dumps_json

    from .model_dir import describe
    from .render import model_info_text

    d = describe(path)
    if as_json:
        click.echo(dumps_json(d), nl=False)
        return
    click.echo(model_info_text(d))
