"""The streaming API a control loop imports: feed one reading, get the joint's orientation.

::

    from joint_calib.train.streaming import JointEstimator

    est = JointEstimator.load("models/lstm")      # checks the model directory (ModelError)
    for reading in sensor_stream:                   # (S, 3) mT per reading, NaN where missing
        e = est.update(reading.field_mT, ok=reading.ok, target=commanded_q)
        e.q, e.quat, e.std                          # rad (rig's Euler order), (x,y,z,w), rad

The estimator keeps its own state: the last ``window`` readings for the MLP/LSTM (replicating the
first reading until the window fills, exactly as training's batch inference does at a stream's
start), the filter's posterior for the DVBF. A flagged (``ok=False``) or missing (NaN) sensor is
never fed as a value: window models see it zeroed with its flag cleared, the DVBF leaves it out of
the fusion product (a reading with no usable sensor is a pure prediction step). ``reset()``
starts a new stream (after a gap, a reset of the sensors, a new session).

A model output that is not a number is reported as such: ``e.finite`` is False and ``q``,
``quat`` and ``rotation`` are NaN (never a stand-in rotation). The estimator knows it from the
engine itself: a rotation that is not finite (the physics engine's answer to a fit that is not),
or an overflow or invalid operation in the engine's own arithmetic (weights or inputs whose sums
overflow float32; the 6D map would otherwise turn the NaN into an axis-aligned rotation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.errors import UserError
from joint_calib.rotations import sixd_to_matrix_single

from .fast import matrix_to_euler_xyz, matrix_to_quat_xyzw
from .model_config import ModelConfig
from .model_dir import load_model
from .registry import get


@dataclass(frozen=True)
class Estimate:
    """One orientation estimate."""

    q: np.ndarray  # (3,) joint angles, rad, the rig's Euler convention
    quat: np.ndarray  # (4,) x, y, z, w with w >= 0
    rotation: np.ndarray  # (3, 3)
    std: float  # rad: RMS orientation spread under the model's uncertainty; NaN if it has none
    sensors_used: int  # usable sensors in this reading
    finite: bool = True  # False: the model's output was not a number (q, quat, rotation NaN)


class JointEstimator:
    """Stateful one-reading-at-a-time estimator around a trained model.

    ``backend="numpy"`` (default) runs the family's numpy engine (the fast path, checked against
    the batch inference in the tests); ``backend="torch"`` its reference engine (the torch modules
    themselves).
    """

    def __init__(
        self,
        model: Any,
        config: ModelConfig,
        *,
        threads: int | None = None,
        backend: str = "numpy",
    ):
        if threads is not None:
            import torch

            torch.set_num_threads(threads)  # process-wide in torch; a control loop wants 1
        if backend not in ("numpy", "torch"):
            raise UserError(f"backend {backend!r}: expected 'numpy' or 'torch'")
        self.family = get(config.model)
        if hasattr(model, "eval"):
            model.eval()
        self.model = model
        self.config = config
        self.backend = backend
        self.kind: str = self.family.name
        self.window: int = int(model.window)
        self.sensor_count: int = config.sensor_count
        self.euler: str = config.euler
        self._fast_euler = self.euler == "xyz"
        self._engine = (
            self.family.engine(model) if backend == "numpy" else self.family.reference_engine(model)
        )
        self._arithmetic_fault = False

    @classmethod
    def load(
        cls, model_dir: str | Path, *, threads: int | None = None, backend: str = "numpy"
    ) -> JointEstimator:
        """Load ``MODEL_DIR`` (one-line :class:`~joint_calib.errors.ModelError` if it is bad)."""
        model, config = load_model(model_dir)
        return cls(model, config, threads=threads, backend=backend)

    def reset(self) -> None:
        """Forget the stream: the next reading starts a fresh window / filter."""
        self._engine.reset()

    def _reading(
        self, field_mT: np.ndarray, ok: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        f = np.asarray(field_mT, dtype=np.float32)
        if f.shape != (self.sensor_count, 3):
            raise UserError(
                f"field_mT has shape {f.shape}; expected ({self.sensor_count}, 3) for this model"
            )
        usable = np.isfinite(f).all(axis=1)
        if ok is not None:
            o = np.asarray(ok, dtype=bool).reshape(-1)
            if o.shape != (self.sensor_count,):
                raise UserError(f"ok has shape {o.shape}; expected ({self.sensor_count},)")
            usable &= o
        return f, cast(np.ndarray, usable)  # .all(axis=1) of a 2-D array: an array

    def update(
        self, field_mT: np.ndarray, ok: np.ndarray | None = None, target: np.ndarray | None = None
    ) -> Estimate:
        """Feed one reading ``(S, 3)`` mT (NaN = missing), optional flags ``(S,)`` and target
        ``(3,)`` rad.

        ``target`` (the commanded joint angles) drives the DVBF's transition to the *next*
        reading; families that do not need targets ignore it.
        """
        f, usable = self._reading(field_mT, ok)
        u = None if target is None else np.asarray(target, dtype=np.float32).reshape(3)
        self._arithmetic_fault = False
        with np.errstate(over="call", invalid="call", call=self._fault):
            rot, std = self._engine.update(f, usable, u)
        return self._estimate(rot, std, int(usable.sum()))

    def _estimate(self, rot: np.ndarray, std: float, used: int) -> Estimate:
        """The estimate of the engine's rotation (NaN where it or its arithmetic was not finite)."""
        if self._arithmetic_fault or not np.isfinite(rot).all():
            nan = math.nan
            return Estimate(
                q=np.full(3, nan), quat=np.full(4, nan), rotation=np.full((3, 3), nan),
                std=nan, sensors_used=used, finite=False,
            )  # fmt: skip
        quat = matrix_to_quat_xyzw(rot)
        q = (
            matrix_to_euler_xyz(rot)
            if self._fast_euler
            else Rotation.from_matrix(rot).as_euler(self.euler)
        )
        return Estimate(q=q, quat=quat, rotation=rot, std=std, sensors_used=used)

    def _fault(self, kind: str, flag: int) -> None:
        """numpy's call on an overflow or invalid operation inside the engine's update."""
        self._arithmetic_fault = True


class EstimatorGroup:
    """Several joints' estimators updated together: one reading each for any of them at once.

    Window models of one architecture (equal layer shapes, each joint its own weights) run as
    one stack, a batched matmul per layer across the joints, instead of one small matmul per
    joint and step (a 2 x 100 LSTM on a window of 5 costs ~140 µs per reading, nearly all of it
    Python overhead per step: five joints stacked cost little more than one). Every other
    estimator (the DVBF's filter, physics, an architecture alone in the group, the torch
    backend) updates on its own, as :meth:`JointEstimator.update`. The estimates equal those of
    one update at a time to float32 rounding (the tests hold them to it); a numpy overflow or
    invalid operation anywhere in a stack recomputes its joints one by one, so a model whose
    arithmetic fails is a ``fault`` of its own joint only, exactly as alone.
    """

    def __init__(self, estimators: list[JointEstimator]):
        from .window_models import WindowEngine, stack_windows

        self.estimators = list(estimators)
        by_key: dict[tuple, list[int]] = {}
        for i, est in enumerate(self.estimators):
            key_of = getattr(est._engine, "batch_key", None) if est.backend == "numpy" else None
            key = key_of() if key_of is not None else None
            if key is not None:
                by_key.setdefault(key, []).append(i)
        self._windows = {
            i: cast(WindowEngine, est._engine) for i, est in enumerate(self.estimators)
        }  # (read only for the stacked members: their engines are window engines)
        self.stacks = [
            (members, stack_windows([self._windows[i] for i in members]))
            for members in by_key.values()
            if len(members) > 1
        ]
        self._stacked = {i for members, _ in self.stacks for i in members}

    def update(
        self,
        pending: list[int],
        fields: list[np.ndarray],
        oks: list[np.ndarray | None],
        targets: list[np.ndarray | None] | None = None,
    ) -> list[Estimate]:
        """One reading for each estimator in ``pending`` (indices into the group, each at most
        once): ``fields[k]``, ``oks[k]``, ``targets[k]`` are ``pending[k]``'s. Returns their
        estimates in the same order."""
        targets = targets if targets is not None else [None] * len(pending)
        if len(set(pending)) != len(pending):
            raise ValueError("EstimatorGroup.update: one reading per estimator at a time")
        out: dict[int, Estimate] = {}
        where = {i: k for k, i in enumerate(pending)}
        for members, core in self.stacks:
            due = [i for i in members if i in where]
            if len(due) < 2:
                continue  # one joint alone runs its own engine (cheaper than the stack)
            used = {}
            for i in due:
                est, k = self.estimators[i], where[i]
                f, usable = est._reading(fields[k], oks[k])
                self._windows[i].push(f, usable)
                used[i] = int(usable.sum())
            engines = [self._windows[i] for i in members]
            fault = False

            def on_fault(kind: str, flag: int) -> None:
                nonlocal fault
                fault = True

            # every member's window (the ones without a reading unchanged; their rows unused)
            with np.errstate(over="call", invalid="call", call=on_fault):
                six = core(np.stack([e.field for e in engines]), np.stack([e.ok for e in engines]))
            for row, i in enumerate(members):
                if i not in used:
                    continue
                est = self.estimators[i]
                est._arithmetic_fault = False
                with np.errstate(over="call", invalid="call", call=est._fault):
                    if fault:  # somewhere in the stack: this joint's window alone says whose
                        rot, std = self._windows[i].estimate()
                    else:
                        rot, std = sixd_to_matrix_single(six[row]), math.nan
                out[i] = est._estimate(rot, std, used[i])
        for k, i in enumerate(pending):
            if i not in out:
                out[i] = self.estimators[i].update(fields[k], ok=oks[k], target=targets[k])
        return [out[i] for i in pending]
