"""Learned models on a physics prior: ``--model mlp+physics``, ``lstm+physics``, ``dvbf+physics``.

The physics model (:mod:`joint_calib.train.physics_family`) is fitted first; its per-reading
estimate ``R_p`` then enters the learned model as an input feature and as its starting point:

* input — two pseudo-sensors carry ``R_p``'s first two columns (the 6D representation), flagged
  unusable where the physics model had no usable sensor; they are normalised and masked exactly
  like the real sensors, so the MLP and LSTM see them as features and the DVBF fuses them like any
  sensor;
* output — the network predicts the correction ``R_c = R_pᵀ R`` and the estimate is ``R_p R_c``.
  Every network's head starts at the identity, so training starts from the physics estimate; a
  network whose best val error is not below the physics estimate's own is switched off (the model
  then answers with the prior alone, and ``config.json`` says so), so the composite is never worse
  on val than the physics model it started from.

Nothing else changes: the base family's training loop, streaming engine and checks run on the
augmented readings. Exports are refused (the prior is not a graph).
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np

from .data import Normalisation, Rows
from .family import FitContext, Fitted, ModelFamily, Prediction
from .fit_records import PriorRecord
from .physics_family import PHYSICS, PhysicsEngine, PhysicsModel

PRIOR_SENSORS = 2
PRIOR_SCALE = 10.0
"""The pseudo-readings are the prior's matrix entries × this, before normalisation: the same
order as the real readings (mT), so a flagged pseudo-sensor's zero sits at a plausible value."""


class PriorModel:
    """A physics model and a network that corrects its estimate."""

    window: int

    def __init__(self, base: str, physics: PhysicsModel, net: Any, use_net: bool = True):
        self.kind = f"{base}+physics"
        self.base = base
        self.physics = physics
        self.net = net
        self.use_net = bool(use_net)  # False: val said the network does not improve on the prior
        self.window = int(net.window)
        self._cache: OrderedDict[bytes, Any] = OrderedDict()

    def eval(self) -> PriorModel:
        if hasattr(self.net, "eval"):
            self.net.eval()
        return self

    def prior(
        self, rows: Rows, run_ids: np.ndarray, rows_wanted: np.ndarray | None = None
    ) -> Prediction:
        """The physics estimate for ``rows`` (cached by content: training scores the same val
        rows every epoch)."""
        h = hashlib.blake2b(digest_size=16)
        for a in (rows.field_mT, rows.ok, run_ids, rows_wanted if rows_wanted is not None else b""):
            h.update(np.ascontiguousarray(a).tobytes() if isinstance(a, np.ndarray) else a)
        key = h.digest()
        if key not in self._cache:
            self._cache[key] = PHYSICS.predict(self.physics, rows, run_ids, rows_wanted)
            if len(self._cache) > 4:
                self._cache.popitem(last=False)
        return self._cache[key]


def _pseudo(rotation: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` → ``(N, 2, 3)`` float32 pseudo-readings: the first two columns × scale."""
    return (np.swapaxes(rotation[:, :, :PRIOR_SENSORS], 1, 2) * PRIOR_SCALE).astype(np.float32)


def augmented(rows: Rows, prior_rotation: np.ndarray, prior_ok: np.ndarray) -> Rows:
    """``rows`` with the prior as two more sensors and the correction ``R_pᵀ R`` as the target."""
    out = rows.with_field(
        np.concatenate([rows.field_mT, _pseudo(prior_rotation)], axis=1),
        np.concatenate([rows.ok, np.repeat(prior_ok[:, None], PRIOR_SENSORS, axis=1)], axis=1),
    )
    corr = np.einsum("nji,njk->nik", prior_rotation, rows.rotation.astype(np.float64))
    out.rotation = corr.astype(np.float32)
    return out


def _normalisation(norm: Normalisation, rows: Rows) -> Normalisation:
    """The real sensors' train statistics plus the pseudo-sensors' (train rows, usable)."""
    s = norm.mag_mean.shape[0]
    sel = (rows.split == "train") & rows.ok[:, s]
    pseudo = rows.field_mT[sel, s:].astype(np.float64)
    if len(pseudo) == 0:
        mean, std = np.zeros((PRIOR_SENSORS, 3)), np.ones((PRIOR_SENSORS, 3))
    else:
        mean, std = pseudo.mean(axis=0), np.maximum(pseudo.std(axis=0), 1e-3)
    return Normalisation(
        np.concatenate([norm.mag_mean, mean]),
        np.concatenate([norm.mag_std, std]),
        norm.target_mean,
        norm.target_std,
    )


class PriorEngine:
    def __init__(self, model: PriorModel, inner: Any):
        self.physics = PhysicsEngine(model.physics)
        self.inner = inner
        self.use_net = model.use_net
        self.own_std = model.base != "dvbf"

    def reset(self) -> None:
        self.physics.reset()
        self.inner.reset()

    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        r_p, std_p = self.physics.update(field_mT, usable, target)
        if not self.use_net:
            return r_p, std_p
        f = np.concatenate([np.asarray(field_mT, np.float32), _pseudo(r_p[None])[0]])
        u = np.concatenate([usable, np.full(PRIOR_SENSORS, math.isfinite(std_p))])
        r_c, std_c = self.inner.update(f, u, target)
        return r_p @ r_c, (std_p if self.own_std else std_c)


class PriorFamily(ModelFamily):
    """``<base>+physics`` for a base family (its architecture, settings and engine)."""

    has_uncertainty = True
    uses_rig = True  # train --rig: the physics prior's nominal layout

    def __init__(self, base: ModelFamily):
        self.base = base
        self.name = f"{base.name}+physics"  # type: ignore[misc]
        self.summary = f"the {base.name} on the physics model's estimate (input and start)"  # type: ignore[misc]
        self.default_arch = dict(base.default_arch)  # type: ignore[misc]
        self.arch_bounds = dict(base.arch_bounds)  # type: ignore[misc]
        self.arch_options = base.arch_options  # type: ignore[misc]
        self.needs_targets = base.needs_targets  # type: ignore[misc]
        self.uses_kl_weight = base.uses_kl_weight  # type: ignore[misc]
        self.default_batch = getattr(base, "default_batch", None)
        self.default_lr = getattr(base, "default_lr", None)
        self.default_average_epochs = getattr(base, "default_average_epochs", 0.0)

    export_formats: ClassVar[tuple[str, ...]] = ()

    def window(self, arch: dict[str, Any]) -> int:
        return self.base.window(arch)

    def build(self, sensor_count: int, norm: Normalisation | None, arch: dict[str, Any]) -> Any:
        phys = PHYSICS.build(sensor_count, None, PHYSICS.arch({}))
        return PriorModel(
            self.base.name, phys, self.base.build(sensor_count + PRIOR_SENSORS, None, arch)
        )

    def _physics(self, ctx: FitContext) -> tuple[Fitted, Prediction]:
        # --search fits the base family several times on the same rows: fit the physics once
        cached = getattr(self, "_fit_cache", None)
        if cached is not None and cached[0] is ctx.rows:
            return cached[1], cached[2]
        phys_fit = PHYSICS.fit(replace(ctx, arch=PHYSICS.arch({})))
        rows = ctx.rows
        want = np.flatnonzero(np.isin(rows.split, ("train", "val")))
        pred = PHYSICS.predict(phys_fit.model, rows, rows.segment, want)
        self._fit_cache = (ctx.rows, phys_fit, pred)
        return phys_fit, pred

    def fit(self, ctx: FitContext) -> Fitted:
        phys_fit, pred = self._physics(ctx)
        physics = phys_fit.model
        rows = ctx.rows
        ctx.progress.note(
            f"physics prior: val {phys_fit.best_val_rmse_deg:.3f}°; training the "
            f"{self.base.name} on it"
        )
        aug = augmented(rows, pred.rotation, np.isfinite(pred.std))
        norm = _normalisation(ctx.norm, aug)
        inner_ctx = replace(
            ctx,
            rows=aug,
            norm=norm,
            sensor_count=ctx.sensor_count + PRIOR_SENSORS,
            # the prior already extrapolates; its pseudo-sensors have no field to fill with
            settings=replace(ctx.settings, physics_fill="off"),
            score_val=lambda net: ctx.score_val(PriorModel(self.base.name, physics, net)),
        )
        fitted = self.base.fit(inner_ctx)
        kept = fitted.best_val_rmse_deg < phys_fit.best_val_rmse_deg
        fitted.model = PriorModel(self.base.name, physics, fitted.model, use_net=kept)
        if not kept:
            ctx.progress.note(
                f"the {self.base.name} (val {fitted.best_val_rmse_deg:.3f}°) does not improve on "
                f"the physics prior (val {phys_fit.best_val_rmse_deg:.3f}°): keeping the prior"
            )
            fitted.best_val_rmse_deg = phys_fit.best_val_rmse_deg
        fitted.report = phys_fit.report
        fitted.config = fitted.config.model_copy(
            update={
                "coverage_fill": None,  # the network's inner fit has none (see inner_ctx)
                "prior": PriorRecord(
                    physics_val_geodesic_rmse_deg=phys_fit.best_val_rmse_deg,
                    network_kept=kept,
                    geometry_fit=phys_fit.config.geometry_fit,
                ),
            }
        )
        return fitted

    def predict(
        self,
        model: Any,
        rows: Rows,
        run_ids: np.ndarray,
        rows_wanted: np.ndarray | None = None,
        *,
        with_std: bool = True,
    ) -> Prediction:
        # the window needs the prior of every row it looks at: solve the runs' rows it touches
        from .window_models import WindowFamily

        need = None  # a filter runs through every row of its runs
        if rows_wanted is not None and isinstance(self.base, WindowFamily):
            back = np.arange(model.window)
            need = np.unique(np.clip(np.asarray(rows_wanted)[:, None] - back[None], 0, None))
        pred = model.prior(rows, run_ids, need)
        if not model.use_net:
            return Prediction(pred.rotation.copy(), pred.std.copy())
        aug = augmented(rows, pred.rotation, np.isfinite(pred.std))
        inner = self.base.predict(model.net, aug, run_ids, rows_wanted, with_std=with_std)
        rot = np.einsum("nij,njk->nik", pred.rotation, inner.rotation)
        std = inner.std if model.base == "dvbf" else pred.std
        return Prediction(rot, std)

    def engine(self, model: Any) -> PriorEngine:
        return PriorEngine(model, self.base.engine(model.net))

    def reference_engine(self, model: Any) -> PriorEngine:
        return PriorEngine(model, self.base.reference_engine(model.net))

    def state(self, model: Any) -> dict[str, np.ndarray]:
        out = {f"physics.{k}": v for k, v in PHYSICS.state(model.physics).items()}
        out["use_net"] = np.array([1 if model.use_net else 0], dtype=np.uint8)
        return out | {f"net.{k}": v for k, v in self.base.state(model.net).items()}

    def from_state(
        self,
        sensor_count: int,
        norm: Normalisation | None,
        arch: dict[str, Any],
        state: dict[str, np.ndarray],
    ) -> Any:
        phys = {k[8:]: v for k, v in state.items() if k.startswith("physics.")}
        net = {k[4:]: v for k, v in state.items() if k.startswith("net.")}
        other = sorted(
            k for k in state if not k.startswith(("physics.", "net.")) and k != "use_net"
        )
        if other:
            raise ValueError(f"unexpected tensor {other[0]}")
        if "use_net" not in state or np.asarray(state["use_net"]).shape != (1,):
            raise ValueError("missing tensor use_net")
        physics = PHYSICS.from_state(sensor_count, None, PHYSICS.arch({}), phys)
        inner = self.base.from_state(sensor_count + PRIOR_SENSORS, None, arch, net)
        return PriorModel(self.base.name, physics, inner, bool(np.asarray(state["use_net"])[0]))

    def describe(self, arch: dict[str, Any]) -> str:
        return f"{self.base.describe(arch)}, on the physics model's estimate"


def _family(name: str) -> PriorFamily:
    from . import registry

    return PriorFamily(registry.get(name))


MLP_PHYSICS = _family("mlp")
LSTM_PHYSICS = _family("lstm")
DVBF_PHYSICS = _family("dvbf")
