"""Deployable exports of a trained model: ONNX (onnxruntime) or TorchScript.

The graph includes the normalisation, the flag handling and Gram–Schmidt, so a deployment feeds
raw readings in mT (NaN allowed) and gets a rotation matrix back. The contract (written into the
ONNX file's metadata as ``joint_calib.contract``, JSON):

* window models (MLP, LSTM) — inputs ``field_mT (B, W, S, 3)`` float32 and ``ok (B, W, S)``
  float32 (1 = usable, 0 = flagged), the last ``W`` readings **oldest first** (at a stream's start,
  repeat the first reading until ``W`` have arrived); outputs ``sixd (B, 6)`` and
  ``rotation (B, 3, 3)``.
* DVBF — one filter update: inputs ``field_mT (B, S, 3)``, ``ok (B, S)``, ``target_prev (B, 3)``
  (the command sent before this reading, rad, NaN if unknown), ``z_prev (B, Z)`` and
  ``started (B, 1)``; outputs ``z_mean``, ``z_var`` ``(B, Z)``, ``sixd`` and ``rotation``. The
  feedback state: feed ``z_mean`` back as the next ``z_prev``; ``started`` is 0 for a stream's
  first reading (``z_prev`` is then ignored: the N(0, I) prior) and 1 afterwards.

A flagged or non-finite sensor is never used as a value (it is zeroed and its flag cleared, or
left out of the DVBF's fusion). Every export is checked against the torch model on test inputs
before it is reported written.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from joint_calib.errors import ModelError, require_extra

from .models import DVBFStep, FusionDVBF, LSTMEstimator, MLPEstimator
from .rotations_torch import sixd_to_matrix

FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".ts.pt"}
TOLERANCE = 1e-4
CONTRACT_KEY = "joint_calib.contract"

WindowModel = MLPEstimator | LSTMEstimator


class WindowGraph(nn.Module):
    """MLP / LSTM: a window of raw readings → 6D and the rotation."""

    def __init__(self, model: WindowModel):
        super().__init__()
        self.model: WindowModel = model
        self.outputs: list[str] = ["sixd", "rotation"]

    def forward(
        self, field_mT: torch.Tensor, ok: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        six = self.model(field_mT, ok)
        return six, sixd_to_matrix(six)

    def contract(self) -> dict[str, Any]:
        m = self.model
        s = int(m.pre.mag_mean.shape[0])
        return {
            "model": m.kind,
            "window": int(m.window),
            "sensor_count": s,
            "inputs": {
                "field_mT": f"(B, {m.window}, {s}, 3) float32 mT, the last {m.window} readings "
                "oldest first (repeat the first reading until the window fills); NaN allowed",
                "ok": f"(B, {m.window}, {s}) float32, 1 = usable, 0 = flagged",
            },
            "outputs": {
                "sixd": "(B, 6) first two columns of R, [R00,R10,R20,R01,R11,R21]",
                "rotation": "(B, 3, 3) Gram-Schmidt of sixd, a rotation",
            },
        }


class DVBFGraph(nn.Module):
    """DVBF: one filter update with its feedback state."""

    def __init__(self, model: FusionDVBF):
        super().__init__()
        self.step = DVBFStep(model)
        self.outputs: list[str] = ["z_mean", "z_var", "sixd", "rotation"]

    def forward(self, field_mT, ok, target_prev, z_prev, started):  # noqa: ANN001 - traced
        mean, var, six = self.step(field_mT, ok, target_prev, z_prev, started)
        return mean, var, six, sixd_to_matrix(six)

    def contract(self) -> dict[str, Any]:
        m = self.step.model
        s, z = m.sensor_count, m.latent
        return {
            "model": m.kind,
            "window": 1,
            "sensor_count": s,
            "latent": z,
            "inputs": {
                "field_mT": f"(B, {s}, 3) float32 mT, this reading; NaN allowed",
                "ok": f"(B, {s}) float32, 1 = usable, 0 = flagged (left out of the fusion)",
                "target_prev": "(B, 3) float32 rad, the command sent before this reading; "
                "NaN if unknown",
                "z_prev": f"(B, {z}) float32, the previous update's z_mean",
                "started": "(B, 1) float32, 0 for a stream's first reading (prior N(0, I), "
                "z_prev ignored), 1 afterwards",
            },
            "outputs": {
                "z_mean": f"(B, {z}) posterior mean: feed back as the next z_prev",
                "z_var": f"(B, {z}) posterior variance",
                "sixd": "(B, 6) first two columns of R, [R00,R10,R20,R01,R11,R21]",
                "rotation": "(B, 3, 3) Gram-Schmidt of sixd, a rotation",
            },
        }


def window_inputs(model: WindowModel, batch: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """Plausible window inputs around the train-split means (one flagged, one NaN sensor)."""
    g = torch.Generator().manual_seed(seed)
    s = int(model.pre.mag_mean.shape[0])
    mean, std = model.pre.mag_mean, model.pre.mag_std
    w = model.window
    field = mean + std * torch.randn(batch, w, s, 3, generator=g)
    ok = torch.ones(batch, w, s)
    ok[0, -1, 0] = 0.0
    field[-1, 0, -1] = float("nan")
    return {"field_mT": field, "ok": ok}


def dvbf_inputs(model: FusionDVBF, batch: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """Plausible filter-step inputs (one flagged, one NaN sensor, one first reading)."""
    g = torch.Generator().manual_seed(seed)
    s = model.sensor_count
    mean, std = model.pre.mag_mean, model.pre.mag_std
    field = mean + std * torch.randn(batch, s, 3, generator=g)
    ok = torch.ones(batch, s)
    ok[0, 0] = 0.0
    field[-1, -1] = float("nan")
    return {
        "field_mT": field,
        "ok": ok,
        "target_prev": model.pre.target_mean
        + model.pre.target_std * torch.randn(batch, 3, generator=g),
        "z_prev": torch.randn(batch, model.latent, generator=g),
        "started": torch.tensor([[0.0]] + [[1.0]] * (batch - 1)),
    }


def export_graph(
    graph: WindowGraph | DVBFGraph, inputs: dict[str, torch.Tensor], path: Path, fmt: str
) -> Path:
    """Write ``graph`` as ``fmt`` to ``path`` (whole or not at all: the caller's atomic temporary
    path) and check it reproduces torch's outputs on ``inputs``."""
    if fmt not in FORMATS:
        raise ModelError(f"--export {fmt}: expected one of {', '.join(FORMATS)}")
    path = Path(path)
    graph = graph.eval()
    names, args = list(inputs), tuple(inputs.values())
    with torch.inference_mode():
        expected = [t.numpy() for t in graph(*args)]
    if fmt == "onnx":
        require_extra("onnx", extra="export", purpose="--export onnx")
        require_extra("onnxruntime", extra="export", purpose="--export onnx")
        _write_onnx(graph, args, names, path)
        got = run_onnx(path, {k: v.numpy() for k, v in inputs.items()})
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer and deprecation notices: the check decides
            with torch.no_grad():
                traced = torch.jit.trace(graph, args, check_trace=False)
            traced.save(str(path))
            loaded = torch.jit.load(str(path))
            with torch.no_grad():
                got = [t.numpy() for t in loaded(*args)]
    for name, a, b in zip(graph.outputs, expected, got, strict=True):
        if a.shape != b.shape or not np.allclose(
            a, b, atol=TOLERANCE, rtol=TOLERANCE, equal_nan=True
        ):
            raise ModelError(
                f"exported {fmt} output {name} differs from torch by "
                f"{np.nanmax(np.abs(a - b)):.3g}; report this model",
                path=path,
            )
    return path


def _write_onnx(graph: WindowGraph | DVBFGraph, args: tuple, names: list[str], path: Path) -> None:
    import onnx

    dyn = {n: {0: "batch"} for n in names + graph.outputs}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter is deprecated, still fine
        torch.onnx.export(
            graph,
            args,
            str(path),
            input_names=names,
            output_names=graph.outputs,
            dynamic_axes=dyn,
            opset_version=17,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    entry = proto.metadata_props.add()
    entry.key, entry.value = CONTRACT_KEY, json.dumps(graph.contract())
    onnx.save(proto, str(path))


def read_contract(path: str | Path) -> dict[str, Any]:
    """The contract stored in an exported ONNX file's metadata."""
    onnx = require_extra("onnx", extra="export", purpose="reading an ONNX export")
    proto = onnx.load(str(path), load_external_data=False)
    for entry in proto.metadata_props:
        if entry.key == CONTRACT_KEY:
            return json.loads(entry.value)
    raise ModelError(f"no {CONTRACT_KEY} metadata; not exported by joint-calib", path=path)


def run_onnx(path: str | Path, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Run an exported ONNX graph with onnxruntime (one CPU thread)."""
    ort = require_extra("onnxruntime", extra="export", purpose="running an ONNX export")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()})


def export_model(model: Any, path: str | Path, fmt: str = "onnx") -> Path:
    """Export through the model's family (an error if the family has no such export)."""
    from .registry import family_of

    family = family_of(model)
    if fmt not in family.export_formats:
        offered = ", ".join(family.export_formats) or "none"
        raise ModelError(f"model {family.name} has no {fmt} export (it exports: {offered})")
    return family.export(model, Path(path), fmt)
