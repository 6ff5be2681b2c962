"""The model directory: what ``joint-calib train`` writes and every later command loads.

::

    MODEL_DIR/
      model.safetensors     weights and normalisation buffers (no pickle anywhere)
      config.json           format, model kind, architecture, window, normalisation, joint,
                            Euler convention, dataset fingerprint, training settings, versions,
                            sha256 of the weights file
      training_curve.csv    one row per epoch: losses, validation error in degrees, time
      metrics.json          the final evaluation (validation and test accuracy)

:func:`load_model` checks all of it and raises :class:`~joint_calib.errors.ModelError` (one
line, exit 2) for a missing, corrupted or foreign directory.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from joint_calib import __version__
from joint_calib.errors import ModelError

from .data import Normalisation
from .models import MODELS, build_model

FORMAT_NAME = "joint-calib-model"
FORMAT_VERSION = "1"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
CURVE = "training_curve.csv"
METRICS = "metrics.json"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_model(model_dir: str | Path, model: nn.Module, config: dict[str, Any]) -> Path:
    """Write weights and config (atomically per file: a Ctrl-C never leaves half a file)."""
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    tmp = model_dir / (WEIGHTS + ".tmp")
    # one metadata key: safetensors orders several keys at random, and equal weights should give
    # byte-identical files (the sha256 in config.json then names the weights)
    save_file(state, str(tmp), metadata={"format": f"{FORMAT_NAME}/{model.kind}"})
    tmp.replace(model_dir / WEIGHTS)
    config = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        **config,
        "model": model.kind,
        "architecture": dict(model.arch),
        "window": int(model.window),
        "software_version": __version__,
        "torch_version": torch.__version__,
        "weights_sha256": _sha256(model_dir / WEIGHTS),
    }
    write_json(model_dir / CONFIG, config)
    return model_dir


def write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=True) + "\n")
    tmp.replace(path)


def read_config(model_dir: str | Path) -> dict[str, Any]:
    """Read and check ``config.json`` alone."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ModelError(
            "no such model directory; create one with joint-calib train", path=model_dir
        )
    path = model_dir / CONFIG
    if not path.exists():
        raise ModelError(
            f"missing {CONFIG}; not a model directory written by joint-calib train", path=model_dir
        )
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(
            f"{CONFIG} is not valid JSON ({exc}); re-train or restore the directory", path=model_dir
        ) from None
    if not isinstance(config, dict) or config.get("format") != FORMAT_NAME:
        raise ModelError(
            f"{CONFIG}: format is not {FORMAT_NAME!r}; this is not a joint-calib model directory",
            path=model_dir,
        )
    if str(config.get("format_version")) != FORMAT_VERSION:
        raise ModelError(
            f"{CONFIG}: format_version {config.get('format_version')!r} is not supported (expected "
            f"{FORMAT_VERSION}); re-train with this joint-calib",
            path=model_dir,
        )
    for key in ("model", "architecture", "sensor_count", "normalisation", "euler"):
        if key not in config:
            raise ModelError(f"{CONFIG}: missing key {key!r}; re-train the model", path=model_dir)
    if config["model"] not in MODELS:
        raise ModelError(
            f"{CONFIG}: model {config['model']!r} is unknown; expected one of {', '.join(MODELS)}",
            path=model_dir,
        )
    return config


def load_model(model_dir: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Load a model directory (eval mode, CPU). One-line :class:`ModelError` on any problem."""
    model_dir = Path(model_dir)
    config = read_config(model_dir)
    weights = model_dir / WEIGHTS
    if not weights.exists():
        raise ModelError(
            f"missing {WEIGHTS}; the training did not finish saving, re-train", path=model_dir
        )
    expected = config.get("weights_sha256")
    if expected and _sha256(weights) != expected:
        raise ModelError(
            f"{WEIGHTS} does not match the sha256 in {CONFIG} (corrupted or replaced); re-train",
            path=model_dir,
        )
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ModelError(
            f"{WEIGHTS} is not a readable safetensors file ({exc}); re-train", path=model_dir
        ) from None
    try:
        norm = Normalisation.from_dict(config["normalisation"])
        arch = {k: v for k, v in config["architecture"].items()}
        model = build_model(config["model"], int(config["sensor_count"]), norm, **arch)
        model.load_state_dict(state, strict=True)
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(
            f"{WEIGHTS} does not fit {CONFIG} ({first}); re-train", path=model_dir
        ) from None
    model.eval()
    return model, config
