"""Tampered model directories through ``predict``, ``evaluate`` and ``info``.

Each input is a trained model directory (an MLP, an LSTM or a DVBF on a small synthetic dataset)
with one mutation: weights truncated or byte-flipped; the row sketch, curve or metrics flipped;
config.json edited (a value of the wrong type, an absurd size, a deleted or added key, a flipped
byte, invalid UTF-8, deep nesting, a huge file); a file missing, an extra one; a file replaced by
a symlink (to ``/dev/zero``, a directory, itself, nowhere, another model's file), a FIFO or a
directory; and edits whose checksums were all recomputed (NaN weights, weights of another shape,
an absurd size), which the checks behind the checksums must still catch.

The oracle: a run that exits 0 must give exactly what the untouched model gives (the same
predictions, the same evaluation, the same description); otherwise it is ``silent_wrong``. A clean
error is exit 2 with one line; anything else is a traceback, and a run past the time limit (a FIFO
read) a hang.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tests.fuzz.campaign import Outcome, Probe, run_cli

KINDS = ("mlp", "lstm", "dvbf")
BAD_VALUES: list[Any] = [
    None, True, "4", "", [], {}, [1, 2], {"a": 1}, -1, 0, 10**9, 2**63, 1e308, -1e308, 1.5,
    "NaN", "x" * 10_000,
]  # fmt: skip
CONFIG_KEYS = [
    ("model",), ("sensor_count",), ("euler",), ("window",), ("architecture",),
    ("architecture", "hidden"), ("architecture", "layers"), ("architecture", "window"),
    ("architecture", "dropout"), ("architecture", "latent"), ("architecture", "bases"),
    ("normalisation",), ("normalisation", "mag_mean"), ("normalisation", "mag_std"),
    ("normalisation", "target_std"), ("files",), ("files", "model.safetensors"),
    ("weights_sha256",), ("config_sha256",), ("format",), ("format_version",), ("rig",),
    ("rig", "sensor_ids"), ("rig", "joint"), ("joint",), ("dataset",), ("dataset", "fingerprint"),
    ("trained_rows",), ("trained_rows", "train", "rows"),
]  # fmt: skip
FILES = (
    "model.safetensors",
    "config.json",
    "metrics.json",
    "training_curve.csv",
    "trained_rows.safetensors",
)
MUTATIONS = (
    "truncate_weights",
    "flip_weights",
    "flip_other_file",
    "config_bad_value",
    "config_absurd_size",
    "config_delete_key",
    "config_add_key",
    "config_flip_byte",
    "config_not_utf8",
    "config_deep",
    "config_huge",
    "missing_file",
    "extra_file",
    "reformatted_config",
    "symlink",
    "fifo",
    "dir_in_place",
    "resigned_nan_weights",
    "resigned_other_shape",
    "resigned_absurd_size",
    "resigned_other_weights",
    "not_a_dir",
)
BENIGN = {"extra_file", "reformatted_config"}  # the model is the same: an exit 0 is right


@dataclass
class Case:
    index: int
    kind: str
    mutation: str
    command: str  # predict | evaluate | info
    seed: int


class _Base:
    """A dataset and one trained model per kind, made once per process, and their baselines."""

    def __init__(self) -> None:
        from joint_calib.train.synthetic import make_synthetic_dataset
        from joint_calib.train.training import TrainSettings, train_model

        self.root = Path(tempfile.mkdtemp(prefix="jc_fuzz_model_dir_"))
        atexit.register(shutil.rmtree, self.root, True)
        self.ds = make_synthetic_dataset(self.root / "ds", seconds=20, seed=5)
        self.models: dict[str, Path] = {}
        for kind in KINDS:
            out = self.root / "models" / kind
            settings = TrainSettings(model=kind, epochs=1, steps_per_epoch=3, kl_anneal_steps=1)
            train_model(self.ds, out, settings, progress=False)
            self.models[kind] = out
        self.expected: dict[tuple[str, str], Any] = {}
        for kind in KINDS:
            for command in ("predict", "evaluate", "info"):
                work = self.root / "baseline" / kind / command
                work.mkdir(parents=True)
                outcome, value = _run(command, self.models[kind], self.ds.path, work)
                assert outcome is None, f"untouched {kind} model: {outcome}"
                self.expected[(kind, command)] = value


_BASE: _Base | None = None


def base() -> _Base:
    global _BASE
    if _BASE is None:
        _BASE = _Base()
    return _BASE


def _run(command: str, model_dir: Path, dataset: Path, work: Path) -> tuple[Outcome | None, Any]:
    """Run one command; returns (outcome if it failed, a comparable value if it succeeded)."""
    if command == "predict":
        out = work / "p.parquet"
        outcome, _, _ = run_cli(["predict", str(model_dir), str(dataset), "-o", str(out)], 20)
        if outcome is not None:
            return outcome, None
        from joint_calib.train.predictions import read_predictions

        df, _ = read_predictions(out)
        return None, df.drop(columns=["split"]).to_numpy(np.float64)
    if command == "evaluate":
        args = ["evaluate", str(model_dir), str(dataset), "--json", "--events", "0", "--no-speed"]
        outcome, stdout, _ = run_cli(args, 20)
        if outcome is not None:
            return outcome, None
        return None, json.loads(stdout)["models"][0]["accuracy"]
    outcome, stdout, _ = run_cli(["info", str(model_dir), "--json"], 20)
    if outcome is not None:
        return outcome, None
    d = json.loads(stdout)
    d.pop("path")
    return None, d


def cases(seed: int, n: int):
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        yield Case(
            index=i,
            kind=KINDS[(i // len(MUTATIONS)) % len(KINDS)],
            mutation=MUTATIONS[i % len(MUTATIONS)],
            command=str(rng.choice(["predict", "predict", "evaluate", "info"])),
            seed=int(rng.integers(2**31)),
        )


# ---- the mutations ------------------------------------------------------------------------------


def _config(d: Path) -> dict:
    return json.loads((d / "config.json").read_text())


def _write_config(d: Path, c: dict) -> None:
    (d / "config.json").write_text(json.dumps(c))


def _flip(path: Path, rng: np.random.Generator, count: int) -> None:
    data = bytearray(path.read_bytes())
    for _ in range(count):
        i = int(rng.integers(len(data)))
        data[i] ^= int(rng.integers(1, 256))
    path.write_bytes(bytes(data))


def _set(c: dict, keys: tuple[str, ...], value: Any) -> None:
    node = c
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[keys[-1]] = value


def _resign(d: Path, c: dict | None = None) -> None:
    from joint_calib.train import model_dir as md

    c = _config(d) if c is None else c
    c["files"] = {name: md.sha256_file(d / name) for name in md.FILES}
    c["weights_sha256"] = c["files"]["model.safetensors"]
    c["config_sha256"] = md.config_digest(c)
    _write_config(d, c)


def _state(d: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    return load_file(str(d / "model.safetensors"))


def _save_state(d: Path, state: dict[str, np.ndarray]) -> None:
    from safetensors.numpy import save_file

    save_file(state, str(d / "model.safetensors"))


def mutate(case: Case, d: Path, other: Path) -> Path:
    """Apply ``case.mutation`` to the copy ``d`` (``other``: another kind's model dir); returns
    the path to hand to the command."""
    rng = np.random.default_rng(case.seed)
    m = case.mutation
    w = d / "model.safetensors"
    if m == "truncate_weights":
        data = w.read_bytes()
        w.write_bytes(data[: int(rng.integers(0, len(data)))])
    elif m == "flip_weights":
        _flip(w, rng, int(rng.integers(1, 9)))
    elif m == "flip_other_file":
        name = str(rng.choice(["metrics.json", "training_curve.csv", "trained_rows.safetensors"]))
        _flip(d / name, rng, int(rng.integers(1, 5)))
    elif m == "config_bad_value":
        c = _config(d)
        keys = CONFIG_KEYS[int(rng.integers(len(CONFIG_KEYS)))]
        _set(c, keys, BAD_VALUES[int(rng.integers(len(BAD_VALUES)))])
        _write_config(d, c)
    elif m in ("config_absurd_size", "resigned_absurd_size"):
        c = _config(d)
        key = str(rng.choice(sorted(c["architecture"])))
        c["architecture"][key] = int(rng.choice([10**9, 2**40, -5, 0]))
        if key == "window":
            c["window"] = c["architecture"][key]
        _resign(d, c) if m.startswith("resigned") else _write_config(d, c)
    elif m == "config_delete_key":
        c = _config(d)
        del c[str(rng.choice(sorted(c)))]
        _write_config(d, c)
    elif m == "config_add_key":
        c = _config(d)
        c[f"extra_{int(rng.integers(100))}"] = BAD_VALUES[int(rng.integers(len(BAD_VALUES)))]
        _write_config(d, c)
    elif m == "config_flip_byte":
        _flip(d / "config.json", rng, 1)
    elif m == "config_not_utf8":
        (d / "config.json").write_bytes(b'{"format": "\xff\xfe joint-calib-model"}')
    elif m == "config_deep":
        depth = int(rng.integers(40, 100_000))
        (d / "config.json").write_text("[" * depth + "]" * depth)
    elif m == "config_huge":
        with open(d / "config.json", "ab") as fh:
            fh.truncate(int(rng.choice([64 << 20 | 1, 1 << 31])))  # sparse: no disk used
    elif m == "missing_file":
        (d / FILES[int(rng.integers(len(FILES)))]).unlink()
    elif m == "extra_file":
        (d / "model.onnx").write_bytes(rng.bytes(100))
    elif m == "reformatted_config":
        c = _config(d)
        (d / "config.json").write_text(json.dumps(dict(reversed(list(c.items()))), indent=7))
    elif m == "symlink":
        name = FILES[int(rng.integers(len(FILES)))]
        target = str(
            rng.choice(
                ["/dev/zero", "/dev/null", "/", "self", "nowhere", "other", "/proc/self/mem"]
            )
        )
        (d / name).unlink()
        target = {
            "self": str(d / name),
            "nowhere": str(d / "nowhere"),
            "other": str(other / name),
        }.get(target, target)
        os.symlink(target, d / name)
    elif m == "fifo":
        name = FILES[int(rng.integers(len(FILES)))]
        (d / name).unlink()
        os.mkfifo(d / name)
    elif m == "dir_in_place":
        name = FILES[int(rng.integers(len(FILES)))]
        (d / name).unlink()
        (d / name).mkdir()
    elif m == "resigned_nan_weights":
        state = _state(d)
        k = str(rng.choice(sorted(k for k, v in state.items() if v.dtype == np.float32)))
        state[k].reshape(-1)[int(rng.integers(state[k].size))] = float(
            rng.choice([np.nan, np.inf, -np.inf])
        )
        _save_state(d, state)
        _resign(d)
    elif m == "resigned_other_shape":
        state = _state(d)
        k = str(rng.choice(sorted(state)))
        state[k] = np.zeros(tuple(s + 1 for s in state[k].shape) or (2,), state[k].dtype)
        _save_state(d, state)
        _resign(d)
    elif m == "resigned_other_weights":
        shutil.copy(other / "model.safetensors", w)
        _resign(d)
    elif m == "not_a_dir":
        shutil.rmtree(d)
        d.write_bytes(b"not a model")
    return d


def check(case: Case) -> Outcome:
    b = base()
    work = Path(tempfile.mkdtemp(prefix=f"case{case.index}_", dir=b.root))
    try:
        d = shutil.copytree(b.models[case.kind], work / "model")
        other = b.models[KINDS[(KINDS.index(case.kind) + 1) % len(KINDS)]]
        target = mutate(case, Path(d), other)
        outcome, value = _run(case.command, target, b.ds.path, work)
        label = f"{case.kind}/{case.mutation}/{case.command}"
        if outcome is not None:
            outcome.detail = f"{label}: {outcome.detail}"
            return outcome
        expected = b.expected[(case.kind, case.command)]
        same = (
            np.array_equal(value, expected, equal_nan=True)
            if isinstance(expected, np.ndarray)
            else value == expected
        )
        if same:
            return Outcome("ok", label)
        return Outcome("silent_wrong", f"{label}: exit 0 with other results than the model's")
    finally:
        shutil.rmtree(work, ignore_errors=True)


PROBE = Probe(name="model_dir", cases=cases, check=check, timeout_s=30.0)
