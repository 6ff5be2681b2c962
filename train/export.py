"""Deployable exports of a trained model: ONNX (onnxruntime) or TorchScript.

The graph includes the normalisation, the flag handling and Gram–Schmidt, so a deployment feeds
raw readings in mT (NaN allowed) and gets a rotation matrix back.

* MLP / LSTM — inputs ``field_mT (B, W, S, 3)`` float32 and ``ok (B, W, S)`` float32 (1 = usable),
  the last ``W`` readings oldest first; outputs ``sixd (B, 6)`` and ``rotation (B, 3, 3)``.
* DVBF — one filter update: inputs ``field_mT (B, S, 3)``, ``ok (B, S)``, ``target_prev (B, 3)``
  (rad, NaN if unknown), ``z_prev (B, Z)`` and ``started (B, 1)`` (0 for the first reading);
  outputs ``z_mean``, ``z_var`` ``(B, Z)`` (feed ``z_mean`` back as ``z_prev``), ``sixd`` and
  ``rotation``.

Every export is checked against the torch model on test inputs before it is reported written.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from joint_calib.errors import ModelError

from .models import DVBFStep
from .rotations_torch import sixd_to_matrix

FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".ts.pt"}
TOLERANCE = 1e-4


class _WindowGraph(nn.Module):
    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(
        self, field_mT: torch.Tensor, ok: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        six = self.model(field_mT, ok)
        return six, sixd_to_matrix(six)


class _DVBFGraph(nn.Module):
    def __init__(self, model: nn.Module):
        super().__init__()
        self.step = DVBFStep(model)

    def forward(self, field_mT, ok, target_prev, z_prev, started):  # noqa: ANN001 - traced
        mean, var, six = self.step(field_mT, ok, target_prev, z_prev, started)
        return mean, var, six, sixd_to_matrix(six)


def example_inputs(
    model: nn.Module, config: dict, batch: int = 3, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Plausible inputs around the train-split means (with one flagged and one NaN sensor)."""
    g = torch.Generator().manual_seed(seed)
    s = int(config["sensor_count"])
    mean, std = model.pre.mag_mean, model.pre.mag_std
    if model.kind == "dvbf":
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
    w = model.window
    field = mean + std * torch.randn(batch, w, s, 3, generator=g)
    ok = torch.ones(batch, w, s)
    ok[0, -1, 0] = 0.0
    field[-1, 0, -1] = float("nan")
    return {"field_mT": field, "ok": ok}


def _graph(model: nn.Module) -> tuple[nn.Module, list[str]]:
    if model.kind == "dvbf":
        return _DVBFGraph(model).eval(), ["z_mean", "z_var", "sixd", "rotation"]
    return _WindowGraph(model).eval(), ["sixd", "rotation"]


def export_model(model: nn.Module, config: dict, path: str | Path, fmt: str = "onnx") -> Path:
    """Write ``model`` as ``fmt`` to ``path`` and check it reproduces torch's outputs."""
    if fmt not in FORMATS:
        raise ModelError(f"--export {fmt}: expected one of {', '.join(FORMATS)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph, out_names = _graph(model.eval())
    inputs = example_inputs(model, config)
    names = list(inputs)
    args = tuple(inputs.values())
    with torch.inference_mode():
        expected = [t.numpy() for t in graph(*args)]
    if fmt == "onnx":
        dyn = {n: {0: "batch"} for n in names + out_names}
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore"
            )  # the TorchScript-based exporter is deprecated, still fine
            torch.onnx.export(
                graph,
                args,
                str(path),
                input_names=names,
                output_names=out_names,
                dynamic_axes=dyn,
                opset_version=17,
                dynamo=False,
            )
        got = run_onnx(path, {k: v.numpy() for k, v in inputs.items()})
    else:
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore"
            )  # tracer and deprecation notices: the check below decides
            with torch.no_grad():
                traced = torch.jit.trace(graph, args, check_trace=False)
            traced.save(str(path))
            loaded = torch.jit.load(str(path))
            with torch.no_grad():
                got = [t.numpy() for t in loaded(*args)]
    for name, a, b in zip(out_names, expected, got, strict=True):
        if a.shape != b.shape or not np.allclose(
            a, b, atol=TOLERANCE, rtol=TOLERANCE, equal_nan=True
        ):
            raise ModelError(
                f"exported {fmt} output {name} differs from torch by "
                f"{np.nanmax(np.abs(a - b)):.3g}; report this model",
                path=path,
            )
    return path


def run_onnx(path: str | Path, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Run an exported ONNX graph with onnxruntime (one CPU thread)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()})
