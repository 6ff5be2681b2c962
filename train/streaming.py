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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from joint_calib.errors import UserError

from .fast import (
    DVBFEngine,
    LSTMEngine,
    MLPEngine,
    gram_schmidt,
    gram_schmidt_batch,
    matrix_to_euler_xyz,
    matrix_to_quat_xyzw,
)
from .inference import std_noise
from .model_dir import load_model
from .rotations_torch import geodesic_angle
from .rotations_torch import sixd_to_matrix as sixd_to_matrix_t


@dataclass(frozen=True)
class Estimate:
    """One orientation estimate."""

    q: np.ndarray  # (3,) joint angles, rad, the rig's Euler convention
    quat: np.ndarray  # (4,) x, y, z, w with w >= 0
    rotation: np.ndarray  # (3, 3)
    std: float  # rad: DVBF's RMS orientation spread under its posterior; NaN for MLP/LSTM
    sensors_used: int  # usable sensors in this reading


class JointEstimator:
    """Stateful one-reading-at-a-time estimator around a trained model.

    ``backend="numpy"`` (default) runs the numpy engines of :mod:`joint_calib.train.fast` (the fast
    path, checked against torch in the tests); ``backend="torch"`` calls the torch modules
    themselves.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        config: dict,
        *,
        threads: int | None = None,
        backend: str = "numpy",
    ):
        if threads is not None:
            torch.set_num_threads(threads)  # process-wide in torch; a control loop wants 1
        if backend not in ("numpy", "torch"):
            raise UserError(f"backend {backend!r}: expected 'numpy' or 'torch'")
        self.model = model.eval()
        self.config = config
        self.backend = backend
        self.kind: str = model.kind
        self.window: int = int(model.window)
        self.sensor_count: int = int(config["sensor_count"])
        self.euler: str = str(config["euler"])
        self._fast_euler = self.euler == "xyz"
        s = self.sensor_count
        self._eps_t = std_noise(model.latent) if self.kind == "dvbf" else None
        if self.kind == "dvbf":
            self._engine = DVBFEngine(model, self._eps_t.numpy())
        elif self.kind == "lstm":
            self._engine = LSTMEngine(model)
        else:
            self._engine = MLPEngine(model)
        # window buffers (numpy, shared with the tensors fed to torch): no per-reading allocation
        self._field_np = np.zeros((self.window, s, 3), dtype=np.float32)
        self._ok_np = np.zeros((self.window, s), dtype=bool)
        self._field_t = torch.from_numpy(self._field_np).unsqueeze(0)
        self._ok_t = torch.from_numpy(self._ok_np).unsqueeze(0)
        self._z: np.ndarray | None = None
        self._u_prev: np.ndarray | None = None
        self._count = 0

    @classmethod
    def load(
        cls, model_dir: str | Path, *, threads: int | None = None, backend: str = "numpy"
    ) -> JointEstimator:
        """Load ``MODEL_DIR`` (one-line :class:`~joint_calib.errors.ModelError` if it is bad)."""
        model, config = load_model(model_dir)
        return cls(model, config, threads=threads, backend=backend)

    def reset(self) -> None:
        """Forget the stream: the next reading starts a fresh window / filter."""
        self._count = 0
        self._z = None
        self._u_prev = None

    def _reading(
        self, field_mT: np.ndarray, ok: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        f = np.asarray(field_mT, dtype=np.float32)
        if f.shape != (self.sensor_count, 3):
            raise UserError(
                f"field_mT has shape {f.shape}; expected ({self.sensor_count}, 3) for this model"
            )
        usable = ~np.isnan(f).any(axis=1) & np.isfinite(f).all(axis=1)
        if ok is not None:
            o = np.asarray(ok, dtype=bool).reshape(-1)
            if o.shape != (self.sensor_count,):
                raise UserError(f"ok has shape {o.shape}; expected ({self.sensor_count},)")
            usable &= o
        return f, usable

    def update(
        self, field_mT: np.ndarray, ok: np.ndarray | None = None, target: np.ndarray | None = None
    ) -> Estimate:
        """Feed one reading ``(S, 3)`` mT (NaN = missing), optional flags ``(S,)`` and target
        ``(3,)`` rad.

        ``target`` (the commanded joint angles) drives the DVBF's transition to the *next*
        reading; the MLP and LSTM ignore it.
        """
        f, usable = self._reading(field_mT, ok)
        if self.kind == "dvbf":
            rot, std = self._dvbf(f, usable, target)
        else:
            if self._count == 0:
                self._field_np[:] = f
                self._ok_np[:] = usable
            else:
                self._field_np[:-1] = self._field_np[1:]
                self._ok_np[:-1] = self._ok_np[1:]
                self._field_np[-1] = f
                self._ok_np[-1] = usable
            if self.backend == "numpy":
                six = self._engine(self._field_np, self._ok_np)
            else:
                with torch.inference_mode():
                    six = self.model(self._field_t, self._ok_t)[0].numpy()
            rot = gram_schmidt(six)
            std = float("nan")
        self._count += 1
        quat = matrix_to_quat_xyzw(rot)
        q = (
            matrix_to_euler_xyz(rot)
            if self._fast_euler
            else Rotation.from_matrix(rot).as_euler(self.euler)
        )
        return Estimate(q=q, quat=quat, rotation=rot, std=std, sensors_used=int(usable.sum()))

    def _dvbf(
        self, f: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        eng = self._engine
        if self.backend == "numpy":
            u_prev = self._u_prev if self._u_prev is not None else np.zeros(3, np.float32)
            mean, var = eng.step(f, usable, u_prev, self._z)
            zs = np.concatenate([mean[None], mean[None] + np.sqrt(var)[None] * eng.eps])
            r_all = gram_schmidt_batch(eng.decode(zs).astype(np.float64))
            rot = r_all[0]
            cos = (np.einsum("kij,ij->k", r_all[1:], rot) - 1.0) / 2.0
            std = float(np.sqrt(np.mean(np.arccos(np.clip(cos, -1.0, 1.0)) ** 2)))
        else:
            with torch.inference_mode():
                u_t = torch.from_numpy(
                    self._u_prev if self._u_prev is not None else np.zeros(3, np.float32)
                )[None]
                z_t = torch.from_numpy(
                    self._z if self._z is not None else np.zeros(eng.latent, np.float32)
                )[None]
                started = torch.full((1, 1), 0.0 if self._z is None else 1.0)
                # model.step takes normalised inputs (u_prev is stored normalised)
                x, okf = self.model.pre.field(
                    torch.from_numpy(f)[None], torch.from_numpy(usable)[None]
                )
                m_t, v_t = self.model.step(x, okf, u_t, z_t, started)
                r_mean = sixd_to_matrix_t(self.model.dec_y(m_t))
                zs = m_t + v_t.sqrt() * self._eps_t
                ang = geodesic_angle(sixd_to_matrix_t(self.model.dec_y(zs)), r_mean)
                std = float(torch.sqrt((ang.double() ** 2).mean()))
                rot = r_mean[0].double().numpy()
                mean = m_t[0].numpy()
        self._z = mean
        self._u_prev = eng.pre.target(target)
        return rot, std
