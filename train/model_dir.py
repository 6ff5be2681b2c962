"""The model directory: what ``joint-calib train`` writes and every later command loads.

::

    MODEL_DIR/
      model.safetensors         the model's arrays (weights, normalisation buffers; no pickle)
      config.json               format, model kind, architecture, window, normalisation, joint and
                                rig identity, Euler convention, dataset fingerprint, what it
                                trained on, training settings, versions, the sha256 of every
                                other file ("files") and of its own content ("config_sha256")
      trained_rows.safetensors  fingerprints of the train and val rows (see below)
      training_curve.csv        one row per epoch: losses, validation error in degrees, time
      metrics.json              the final evaluation (validation and test accuracy)

``config.json`` is read and written as :class:`~joint_calib.train.model_config.ModelConfig`
(:func:`read_config` returns it; format :data:`FORMAT_VERSION`, an older format brought to it by
:func:`migrate` in memory, the file left as written; its digest is of the file's own content).

The directory is written whole or not at all (:func:`writing`: a hidden temporary sibling renamed
into place under a lock), so a killed ``train`` leaves no model and a killed ``train --force`` the
old one. :func:`load_model` refuses with one :class:`~joint_calib.errors.ModelError` line a
directory that is missing, incomplete, corrupted (any file whose sha256 differs from the manifest;
a config without the manifest), foreign, of another format version, or whose config holds a value
of the wrong type or an absurd size; only regular files are read, each within a size bound.

Row fingerprints: each row is named by a 64-bit hash of its time and raw readings
(:func:`row_ids`). ``config.json`` holds, per split, the row count and the sha256 of the sorted ids
(the exact identity); ``trained_rows.safetensors`` a bottom-k sketch (the ``SKETCH_ROWS`` smallest
ids), from which :func:`overlap` estimates what fraction of other rows (``evaluate``'s test rows)
the model trained or selected on, in memory bounded whatever the dataset's size.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from joint_calib import __version__, versions
from joint_calib.errors import ModelError, validation_line
from joint_calib.files import (
    atomic_output,
    check_output_target,
    check_regular_file,
    dumps_json,
    load_json,
    output_path,
)
from joint_calib.provenance import command_line, host, sha256_file, user
from joint_calib.rotations import check_euler_sequence

from .data import Rows
from .family import ModelFamily
from .fit_records import ArchValue
from .model_config import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_SENSORS,
    Created,
    ModelConfig,
    SplitRows,
    TrainingRecord,
)
from .registry import get

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
CURVE = "training_curve.csv"
METRICS = "metrics.json"
ROWS = "trained_rows.safetensors"
FILES = (WEIGHTS, ROWS, CURVE, METRICS)  # every one is listed in config.json's "files"

MAX_WEIGHTS_BYTES = 1 << 30  # far above any model here (the LSTM is ~0.5 MB)
MAX_FILE_BYTES = 64 << 20  # the curve, the metrics, the row sketch
SKETCH_ROWS = 16384  # 128 KiB of ids per split


# ---- row fingerprints -----------------------------------------------------------------------


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser, vectorised (uint64 arithmetic wraps, as it should)."""
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def row_ids(rows: Rows) -> np.ndarray:
    """A 64-bit id per row from its ``time_ns`` and raw readings (NaN canonical): the same row in
    a re-split or re-written dataset gets the same id, another row almost surely another."""
    n = len(rows)
    f = np.ascontiguousarray(rows.field_mT.reshape(n, -1), dtype=np.float32)
    f = np.where(np.isnan(f), np.float32(np.nan), f)
    bits = f.view(np.uint32).astype(np.uint64)
    h = _mix(rows.time_ns.astype(np.int64).view(np.uint64) + np.uint64(0x9E3779B97F4A7C15))
    with np.errstate(over="ignore"):
        for j in range(bits.shape[1]):
            h = _mix(h ^ (bits[:, j] + np.uint64(j + 1) * np.uint64(0x9E3779B97F4A7C15)))
    return h


def split_fingerprint(rows: Rows, split: str) -> tuple[SplitRows, np.ndarray]:
    """``(SplitRows(rows, sha256), sketch)`` of one split's rows."""
    ids = np.unique(row_ids(rows.take(np.flatnonzero(rows.split == split))))
    return (
        SplitRows(rows=int(len(ids)), sha256=hashlib.sha256(ids.tobytes()).hexdigest()),
        ids[:SKETCH_ROWS],
    )


def overlap(ids: np.ndarray, sketch: np.ndarray, total: int) -> float:
    """Estimated fraction of ``ids`` that are in the set ``sketch`` was drawn from (``total``
    rows). Exact while the set fitted the sketch; otherwise measured on the ids below the sketch's
    largest (a uniform sample of both sets)."""
    if len(ids) == 0 or len(sketch) == 0:
        return 0.0
    ids = np.unique(ids)
    if total > len(sketch):
        ids = ids[ids <= sketch[-1]]
        if len(ids) == 0:
            return 0.0
    return float(np.isin(ids, sketch, assume_unique=True).mean())


# ---- writing --------------------------------------------------------------------------------


def is_model_dir(path: str | Path) -> bool:
    """Whether ``path`` looks like a model directory (a folder holding config.json or
    model.safetensors; it may still be incomplete or damaged, which loading then says)."""
    path = Path(path)
    return path.is_dir() and any(os.path.lexists(path / name) for name in (CONFIG, WEIGHTS))


def check_output(path: str | Path, *, force: bool) -> Path:
    """Cheap checks of a MODEL_DIR output before any work (one line each); takes the output's
    lock, held until the model is written, so a second ``train -o`` of it is refused at once."""
    path = Path(path)
    check_output_target(path, directory=True)
    if path.exists() and not path.is_dir():
        raise ModelError("exists and is not a directory; choose another -o", path=path)
    if (path / "meta" / "info.json").exists() or (path / "data").is_dir():
        raise ModelError("is a dataset directory, not a MODEL_DIR; choose another -o", path=path)
    if path.is_dir() and any(path.iterdir()):
        if not force:
            raise ModelError(
                "MODEL_DIR exists and is not empty; choose another -o or pass --force", path=path
            )
        if not is_model_dir(path):
            # --force replaces a model, never a folder of something else
            raise ModelError(
                "is a non-empty folder that is not a model directory; --force replaces only a "
                "MODEL_DIR, choose another -o",
                path=path,
            )
    output_path(path, force=True, directory=True)  # the parent folder and the lock
    return path


@contextmanager
def writing(path: str | Path, *, force: bool) -> Iterator[Path]:
    """A temporary folder to write the model into, renamed to ``path`` whole on success."""
    path = check_output(path, force=force)
    # an empty folder (made by hand, or by mkdir -p) is replaced like a missing one
    with atomic_output(path, force=force or path.is_dir(), directory=True) as tmp:
        yield tmp


def _file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def save_model(
    tmp_dir: Path,
    family: ModelFamily,
    model: Any,
    record: TrainingRecord,
    *,
    arch: dict[str, ArchValue],
    curve: list[dict[str, Any]],
    metrics: dict[str, Any],
    sketches: dict[str, np.ndarray],
) -> ModelConfig:
    """Write every file of a model directory into ``tmp_dir`` (from :func:`writing`); config.json
    last, with the sha256 of the others. Returns the config as a reader will read it."""
    tmp_dir = Path(tmp_dir)
    state = {k: np.ascontiguousarray(v) for k, v in family.state(model).items()}
    # one metadata key: safetensors orders several keys at random, and equal weights should give
    # byte-identical files (the sha256 in config.json then names the weights)
    save_file(state, str(tmp_dir / WEIGHTS), metadata={"format": f"{FORMAT_NAME}/{family.name}"})
    save_file(
        {k: np.ascontiguousarray(v, dtype=np.uint64) for k, v in sketches.items()},
        str(tmp_dir / ROWS),
        metadata={"format": f"{FORMAT_NAME}/rows"},
    )
    for name in (WEIGHTS, ROWS):  # safetensors writes 0600; the others are 0644 by the umask
        os.chmod(tmp_dir / name, _file_mode())
    write_curve(tmp_dir / CURVE, curve)
    (tmp_dir / METRICS).write_text(dumps_json(metrics), encoding="utf-8")
    files = {name: sha256_file(tmp_dir / name) for name in FILES}
    config = ModelConfig(
        **dict(record),
        model=family.name,
        architecture=dict(arch),
        window=int(family.window(arch)),
        software_version=__version__,
        created=Created(
            utc=datetime.now(UTC).isoformat(timespec="seconds"),
            user=user(),
            host=host(),
            command=command_line(),
        ),
        weights_sha256=files[WEIGHTS],
        files=files,
        config_sha256="",
    )
    # what a reader will parse (NaN → null); a family's record with nothing in it is left out
    absent = {k for k in _OPTIONAL_RECORDS if getattr(config, k) is None}
    raw = json.loads(dumps_json(config.model_dump(exclude=absent)))
    raw["config_sha256"] = config_digest(raw)
    (tmp_dir / CONFIG).write_text(dumps_json(raw), encoding="utf-8")
    return parse_config(raw)


_OPTIONAL_RECORDS = (
    "migrated_from",
    "clipped_steps",
    "geometry_fit",
    "prior",
    "search",
    "coverage_fill",
)
"""Keys written only where they hold something (another family's record is not written as null)."""


def config_digest(config: dict[str, object]) -> str:
    """sha256 of the config's content without its own digest (canonical JSON: key order and
    whitespace do not matter, any value does). Of the JSON object as written, before any
    migration: the digest names the file's content."""
    body = {k: v for k, v in config.items() if k != "config_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


def write_curve(path: Path, curve: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as fh:
        if curve:
            w = csv.DictWriter(fh, fieldnames=list(curve[0]))
            w.writeheader()
            w.writerows(curve)


# ---- reading --------------------------------------------------------------------------------


def _fail(message: str, model_dir: Path) -> ModelError:
    return ModelError(message, path=model_dir)


def _regular(model_dir: Path, name: str, max_bytes: int) -> Path:
    path = model_dir / name
    try:
        st = path.lstat()
    except FileNotFoundError:
        raise _fail(
            f"incomplete model directory: {name} is missing (training did not finish, or a file "
            "was removed); re-train",
            model_dir,
        ) from None
    if stat.S_ISLNK(st.st_mode):
        try:
            target = path.resolve(strict=True)
        except (OSError, RuntimeError):  # dangling, or a loop
            raise _fail(
                f"{name} is a link to nothing readable; restore the file", model_dir
            ) from None
        if not target.is_relative_to(model_dir.resolve()):
            raise _fail(f"{name} is a link out of the model directory; restore the file", model_dir)
    try:
        check_regular_file(path, what=f"model file {name}", max_bytes=max_bytes, error=ModelError)
    except ModelError as exc:
        raise _fail(str(exc).removeprefix(f"{path}: "), model_dir) from None
    return path


def _migrate_v2(raw: dict[str, object]) -> dict[str, object]:
    """Format 2 → 3: the rig identity became required (older 2s hold only the dataset's joint)."""
    out = {**raw, "format_version": "3", "migrated_from": "2"}
    if "rig" not in out:
        joint = raw.get("joint")
        name = joint if isinstance(joint, dict) else {}
        out["rig"] = {
            "joint": {"name": name.get("name"), "id": name.get("id")},
            "euler": raw.get("euler"),
        }
    return out


MIGRATIONS: dict[str, Callable[[dict[str, object]], dict[str, object]]] = {"2": _migrate_v2}
"""Per older version, the step to the next one; applied in turn until :data:`FORMAT_VERSION`."""


def migrate(raw: dict[str, object], where: Path) -> dict[str, object]:
    """``raw`` brought to :data:`FORMAT_VERSION`, or one line naming both versions."""

    def refuse(version: str, software_version: object) -> Exception:
        return _fail(
            f"{CONFIG}: written in model format {raw.get('format_version')!r:.20}, this "
            f"joint-calib reads {', '.join([*MIGRATIONS, FORMAT_VERSION])}; re-train with "
            "this joint-calib",
            where,
        )

    return versions.migrate(raw, current=FORMAT_VERSION, steps=MIGRATIONS, refuse=refuse)


_UNKNOWN = ("extra_forbidden", "unexpected_keyword_argument")
_TAGS = {"int", "float", "str", "bool", "none"}


def _field(loc: tuple[int | str, ...]) -> str:
    """``rig.joint.id``: the key path the user wrote (pydantic's union tags left out)."""
    return ".".join(str(k) for k in loc if not (isinstance(k, str) and k in _TAGS))


def _config_error(err: ValidationError, model_dir: Path) -> ModelError:
    """One line naming config.json and the field: ``missing key 'x'``, ``x is str '4'; expected
    a valid integer``, ``x: unknown key``."""
    first = err.errors()[0]
    key, kind = _field(first["loc"]), first["type"]
    if kind == "missing":
        text = f"missing key {key!r}"
    elif kind in _UNKNOWN:
        text = f"{key}: unknown key, not one this joint-calib writes"
    elif kind.endswith("_type") or kind.endswith("_parsing") or kind == "literal_error":
        value = first.get("input")
        want = first["msg"].removeprefix("Input should be ")
        text = f"{key} is {type(value).__name__} {value!r:.40}; expected {want}"
    else:
        text = validation_line(err, unknown_key=lambda loc: "unknown key")
    return _fail(f"{CONFIG}: {text}; re-train the model", model_dir)


def parse_config(raw: dict[str, object]) -> ModelConfig:
    """The typed config of a JSON object of the current format (strict: ``"4"`` is no integer,
    as in the file). Raises pydantic's ValidationError."""
    return ModelConfig.model_validate_json(json.dumps(raw), strict=True)


def _raw_config(model_dir: Path) -> dict[str, object]:
    """config.json as JSON (a regular file within its size bound, an object of this format)."""
    if not model_dir.is_dir():
        if model_dir.exists():
            raise _fail(
                "is not a directory; expected a MODEL_DIR from joint-calib train", model_dir
            )
        raise _fail("no such model directory; create one with joint-calib train", model_dir)
    path = _regular(model_dir, CONFIG, MAX_FILE_BYTES)
    raw = load_json(path, what=f"model {CONFIG}", error=ModelError)
    if not isinstance(raw, dict) or raw.get("format") != FORMAT_NAME:
        raise _fail(
            f"{CONFIG}: format is not {FORMAT_NAME!r}; this is not a joint-calib model directory",
            model_dir,
        )
    return raw


def _check_family(config: ModelConfig, model_dir: Path) -> None:
    """What the types cannot say: a registered family, its architecture's keys and bounds, the
    window it implies, the Euler sequence, the normalisation's shapes."""
    family = get(config.model, where=f"{model_dir}: {CONFIG}")
    if not 1 <= config.sensor_count <= MAX_SENSORS:
        raise _fail(
            f"{CONFIG}: sensor_count {config.sensor_count} is outside 1..{MAX_SENSORS}", model_dir
        )
    try:
        check_euler_sequence(config.euler)
        arch = family.arch(config.architecture)
        config.normalisation.check(config.sensor_count)
    except ValueError as exc:
        raise _fail(f"{CONFIG}: {exc}; re-train the model", model_dir) from None
    if config.window != family.window(arch):
        raise _fail(
            f"{CONFIG}: window {config.window} does not match the architecture's "
            f"{family.window(arch)}; re-train the model",
            model_dir,
        )


def read_config(model_dir: str | Path) -> ModelConfig:
    """Read and check ``config.json`` (types, bounds, the file manifest) without the weights; an
    older format is migrated (in memory: the files stay as written)."""
    model_dir = Path(model_dir)
    raw = _raw_config(model_dir)
    try:
        config = parse_config(migrate(raw, model_dir))
    except ValidationError as exc:
        if exc.errors()[0]["type"] in _UNKNOWN and raw.get("config_sha256") != config_digest(raw):
            raise _edited(model_dir) from None  # an edit, not a config from another joint-calib
        raise _config_error(exc, model_dir) from None
    _check_family(config, model_dir)
    _check_manifest(config, model_dir)
    # last, so a value of the wrong type or size is named above; here any other edit is caught
    if config.config_sha256 != config_digest(raw):
        raise _edited(model_dir)
    return config


def _edited(model_dir: Path) -> ModelError:
    return _fail(
        f"{CONFIG} was edited after training (its content does not match config_sha256); "
        "restore it or re-train",
        model_dir,
    )


def _check_manifest(config: ModelConfig, model_dir: Path) -> None:
    files = config.files
    for name in FILES:
        if name not in files:
            raise _fail(
                f"{CONFIG}: files lacks the sha256 of {name}; the directory is incomplete or "
                "edited, re-train",
                model_dir,
            )
    if files[WEIGHTS] != config.weights_sha256:
        raise _fail(f"{CONFIG}: weights_sha256 and files disagree; re-train", model_dir)
    for name in FILES:
        limit = MAX_WEIGHTS_BYTES if name == WEIGHTS else MAX_FILE_BYTES
        if sha256_file(_regular(model_dir, name, limit)) != files[name]:
            raise _fail(
                f"{name} does not match the sha256 in {CONFIG} (corrupted or replaced); re-train",
                model_dir,
            )


def _arrays(model_dir: Path, name: str) -> dict[str, np.ndarray]:
    try:
        return load_file(str(model_dir / name))
    except (SafetensorError, OSError, ValueError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _fail(
            f"{name} is not a readable safetensors file ({first}); re-train", model_dir
        ) from None


MAX_WEIGHT = 1e6  # beyond any weight, bias or fitted parameter of our families (float32 range)


def load_model(model_dir: str | Path) -> tuple[Any, ModelConfig]:
    """Load a model directory (eval mode, CPU). One-line :class:`ModelError` on any problem."""
    model_dir = Path(model_dir)
    if (model_dir / "meta" / "info.json").is_file() and not is_model_dir(model_dir):
        raise _fail(
            "is a dataset, not a MODEL_DIR: the model comes first (joint-calib evaluate "
            "MODEL_DIR DATASET, predict MODEL_DIR SOURCE); are the arguments swapped?",
            model_dir,
        )
    config = read_config(model_dir)
    family = get(config.model)
    arch = family.arch(config.architecture)
    state = _arrays(model_dir, WEIGHTS)
    for k, v in state.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise _fail(f"{WEIGHTS}: tensor {k} holds NaN or infinite values; re-train", model_dir)
        if v.dtype.kind == "f" and v.size:
            big = np.abs(v) > MAX_WEIGHT
            if big.any():  # no trained network or fitted geometry holds such values
                raise _fail(
                    f"{WEIGHTS}: tensor {k}: {int(big.sum())} of {v.size} values beyond "
                    f"±{MAX_WEIGHT:g} (e.g. {float(v[big].flat[0]):.3g}); damaged, re-train",
                    model_dir,
                )
    try:
        model = family.from_state(config.sensor_count, config.norm(), arch, state)
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _fail(
            f"{WEIGHTS} does not fit {CONFIG} ({first:.200}); re-train", model_dir
        ) from None
    return model, config


def read_sketches(model_dir: str | Path, config: ModelConfig) -> dict[str, np.ndarray]:
    """The train/val row sketches (checked: sorted uint64, within the sketch size)."""
    model_dir = Path(model_dir)
    out = {}
    for split, a in _arrays(model_dir, ROWS).items():
        if a.dtype != np.uint64 or a.ndim != 1 or len(a) > SKETCH_ROWS or (np.diff(a) <= 0).any():
            raise _fail(f"{ROWS}: {split} is not a row sketch; re-train", model_dir)
        out[split] = a
    return out


def read_metrics(model_dir: str | Path) -> dict[str, Any]:
    model_dir = Path(model_dir)
    metrics = load_json(
        _regular(model_dir, METRICS, MAX_FILE_BYTES), what=f"model {METRICS}", error=ModelError
    )
    if not isinstance(metrics, dict):
        raise _fail(f"{METRICS} is not a JSON object; re-train", model_dir)
    return metrics


def _figure(metrics: dict[str, Any], *keys: str) -> Any:
    """A figure in metrics.json (None where that split or figure is absent)."""
    node: Any = metrics
    for k in keys:
        if not isinstance(node, dict):
            return None
        node = node.get(k)
    return node


def describe(model_dir: str | Path) -> dict[str, Any]:
    """What ``joint-calib info MODEL_DIR`` shows: kind, rig, dataset, training, metrics (after
    the same checks as loading, so a described model is one that loads)."""
    model_dir = Path(model_dir)
    _, config = load_model(model_dir)
    metrics = read_metrics(model_dir)
    family = get(config.model)
    return {
        "path": str(model_dir),
        "model": family.name,
        "summary": family.summary,
        "architecture": config.architecture,
        "window": config.window,
        "sensor_count": config.sensor_count,
        "euler": config.euler,
        "needs_targets": family.needs_targets,
        "has_uncertainty": family.has_uncertainty,
        "exports": list(family.export_formats),
        "joint": config.rig.joint.model_dump(),
        "sensor_ids": config.rig.sensor_ids,
        "magnet_layout": config.rig.magnet_layout,
        "dataset": {"path": config.dataset.path, "fingerprint": config.dataset.fingerprint},
        "trained_rows": {s: config.trained_row_count(s) for s in ("train", "val")},
        "training": {
            "stop_reason": config.stop_reason,
            "interrupted": config.interrupted,
            "best_epoch": config.best_epoch,
            "epochs_run": metrics.get("epochs_run"),
            "train_seconds": config.train_seconds,
            "coverage_fill": (
                config.coverage_fill.line() if config.coverage_fill is not None else None
            ),
        },
        "metrics": {
            s: {
                "frames": _figure(metrics, s, "frames"),
                "geodesic_rmse_deg": _figure(metrics, s, "geodesic_deg", "rmse"),
                "geodesic_median_deg": _figure(metrics, s, "geodesic_deg", "median"),
                "mse_rad2": _figure(metrics, s, "mse_rad2", "combined"),
            }
            for s in ("val", "test")
        },
        "software_version": config.software_version,
        "created": config.created.model_dump(),
        "files_checked": list(FILES) + [CONFIG],
    }
