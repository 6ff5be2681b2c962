"""Numpy engines for one-reading-at-a-time inference (the streaming hot path).

A torch call on a 5-step window costs ~200 µs of dispatch overhead on one CPU thread, most of it
not arithmetic. These engines copy a trained model's weights into float32 numpy arrays once and
run the same maths with a handful of small matmuls: the LSTM's input projection for the whole
window is one matmul per layer, the recurrence is one ``(4H × H)`` mat-vec per step and layer
(gates reordered to i, f, o | g so one sigmoid and one tanh cover them). They are checked
against the torch models in ``tests/test_models.py``.

The window of an LSTM is not incremental (each estimate starts its recurrence from zero state at
the oldest reading of the window, as in training), so the whole window is recomputed per reading.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .models import FusionDVBF, LSTMEstimator, MLPEstimator


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32).copy()


# exp(-x) overflows float32 below x = -88.7 (a warning on every such step of a live loop); from
# -80 down the results are 0 and -80·e^-80 ≈ -1e-33 either way
_EXP_FLOOR = np.float32(-80.0)


def _silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-np.maximum(x, _EXP_FLOOR)))


class _Pre:
    def __init__(self, model: MLPEstimator | LSTMEstimator | FusionDVBF):
        self.mean = _np(model.pre.mag_mean)
        self.inv_std = 1.0 / _np(model.pre.mag_std)
        self.t_mean = _np(model.pre.target_mean)
        self.t_inv_std = 1.0 / _np(model.pre.target_std)

    def field(self, f: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """``(…, S, 3)`` with ``usable (…, S)`` → normalised, 0 where unusable (NaN-safe)."""
        x = (np.where(usable[..., None], f, self.mean) - self.mean) * self.inv_std
        return x.astype(np.float32, copy=False)

    def target(self, u: np.ndarray | None) -> np.ndarray:
        if u is None:
            return np.zeros(3, dtype=np.float32)
        v = (np.asarray(u, dtype=np.float32) - self.t_mean) * self.t_inv_std
        return np.where(np.isnan(v), 0.0, v).astype(np.float32)


class _StackedPre:
    """The preprocessing of several joints' models, stacked (joint first)."""

    def __init__(self, pres: list[_Pre]):
        self.mean = np.stack([p.mean for p in pres])[:, None]  # (K, 1, S, 3): over the window
        self.inv_std = np.stack([p.inv_std for p in pres])[:, None]

    def field(self, f: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """``(K, W, S, 3)`` (or ``(K, S, 3)``) → normalised, 0 where unusable (NaN-safe)."""
        mean, inv_std = (
            (self.mean, self.inv_std) if f.ndim == 4 else (self.mean[:, 0], self.inv_std[:, 0])
        )
        x = (np.where(usable[..., None], f, mean) - mean) * inv_std
        return x.astype(np.float32, copy=False)


class MLPEngine:
    def __init__(self, model: MLPEstimator):
        self.pre = _Pre(model)
        self.layers = [
            (_np(m.weight).T.copy(), _np(m.bias))
            for m in model.body
            if isinstance(m, torch.nn.Linear)
        ]
        self.head = (_np(model.head.weight).T.copy(), _np(model.head.bias))

    def __call__(self, field: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """Window ``(W, S, 3)``, ``(W, S)`` → 6D ``(6,)`` from the last reading."""
        x = self.pre.field(field[-1], usable[-1])
        h = np.concatenate([x.reshape(-1), usable[-1].astype(np.float32)])
        for w, b in self.layers:
            h = _silu(h @ w + b)
        return h @ self.head[0] + self.head[1]

    def batch_key(self) -> tuple:
        """Engines of equal keys run together (:class:`StackedMLP`): the same layer shapes."""
        return ("mlp", self.pre.mean.shape, *(w.shape for w, _ in self.layers), self.head[0].shape)


class StackedMLP:
    """Several joints' MLPs of one architecture (each its own weights) as one stack: a batched
    matmul per layer, ``(K, 1, F) @ (K, F, D)``, for every joint at once."""

    def __init__(self, engines: list[MLPEngine]):
        self.pre = _StackedPre([e.pre for e in engines])
        self.layers = [
            (
                np.stack([e.layers[k][0] for e in engines]),
                np.stack([e.layers[k][1] for e in engines]),
            )
            for k in range(len(engines[0].layers))
        ]
        self.head = (np.stack([e.head[0] for e in engines]), np.stack([e.head[1] for e in engines]))

    def __call__(self, field: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """Windows ``(K, W, S, 3)``, ``(K, W, S)`` → 6D ``(K, 6)``, each from its last reading."""
        k = field.shape[0]
        x = self.pre.field(field[:, -1], usable[:, -1])
        h = np.concatenate([x.reshape(k, -1), usable[:, -1].astype(np.float32)], axis=1)[:, None]
        for w, b in self.layers:
            h = _silu(h @ w + b[:, None])
        return (h @ self.head[0])[:, 0] + self.head[1]


class LSTMEngine:
    def __init__(self, model: LSTMEstimator):
        self.pre = _Pre(model)
        lstm = model.lstm
        self.hidden = lstm.hidden_size
        h = self.hidden
        order = np.r_[0:h, h : 2 * h, 3 * h : 4 * h, 2 * h : 3 * h]  # torch i, f, g, o → i, f, o, g
        # σ(x) = (1 + tanh(x / 2)) / 2: the gates i, f, o pre-scaled by 1/2, so one tanh over all
        # four gates per step takes the place of an exp-based sigmoid and a tanh (fewer numpy
        # calls per step: the cost of a streaming step is their overhead, not the arithmetic)
        half = np.r_[np.full(3 * h, 0.5), np.ones(h)].astype(np.float32)
        self.layers = []
        for k in range(lstm.num_layers):
            w_ih = _np(getattr(lstm, f"weight_ih_l{k}"))[order] * half[:, None]
            w_hh = _np(getattr(lstm, f"weight_hh_l{k}"))[order] * half[:, None]
            b = (_np(getattr(lstm, f"bias_ih_l{k}")) + _np(getattr(lstm, f"bias_hh_l{k}")))[order]
            self.layers.append((w_ih.T.copy(), w_hh.T.copy(), b * half))
        self.head = (_np(model.head.weight).T.copy(), _np(model.head.bias))

    def __call__(self, field: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """Window ``(W, S, 3)``, ``(W, S)`` → 6D ``(6,)`` for the last reading."""
        w_len = field.shape[0]
        x = self.pre.field(field, usable)
        seq = np.concatenate([x.reshape(w_len, -1), usable.astype(np.float32)], axis=1)
        h3 = 3 * self.hidden
        for w_ih, w_hh, b in self.layers:
            gates_in = seq @ w_ih + b  # the whole window's input projection at once
            out = np.empty((w_len, self.hidden), dtype=np.float32)
            hs = None
            c = None
            for t in range(w_len):
                g = np.tanh(gates_in[t] if hs is None else gates_in[t] + hs @ w_hh)
                s = g[:h3] * 0.5 + 0.5  # σ of the unscaled gates i, f, o
                cand = g[h3:]
                i, f, o = s[: self.hidden], s[self.hidden : 2 * self.hidden], s[2 * self.hidden :]
                c = i * cand if c is None else f * c + i * cand
                hs = o * np.tanh(c)
                out[t] = hs
            seq = out
        return seq[-1] @ self.head[0] + self.head[1]

    def batch_key(self) -> tuple:
        """Engines of equal keys run together (:class:`StackedLSTM`): the same layer shapes."""
        shapes = tuple(w.shape for layer in self.layers for w in layer[:2])
        return ("lstm", self.pre.mean.shape, shapes, self.head[0].shape)


class StackedLSTM:
    """Several joints' LSTMs of one architecture (each its own weights) as one stack: per layer
    one batched input projection ``(K, W, F) @ (K, F, 4H)`` and per step one batched recurrence
    ``(K, 1, H) @ (K, H, 4H)``, for every joint at once (the same maths as :class:`LSTMEngine`,
    whose Python overhead per step, not its arithmetic, is the cost of a reading)."""

    def __init__(self, engines: list[LSTMEngine]):
        self.pre = _StackedPre([e.pre for e in engines])
        self.hidden = engines[0].hidden
        self.layers = [
            tuple(np.stack([e.layers[k][i] for e in engines]) for i in range(3))
            for k in range(len(engines[0].layers))
        ]
        self.head = (np.stack([e.head[0] for e in engines]), np.stack([e.head[1] for e in engines]))

    def __call__(self, field: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """Windows ``(K, W, S, 3)``, ``(K, W, S)`` → 6D ``(K, 6)`` for each last reading."""
        k, w_len = field.shape[:2]
        x = self.pre.field(field, usable)
        seq = np.concatenate(
            [x.reshape(k, w_len, -1), usable.astype(np.float32)], axis=2
        )  # (K, W, F)
        hid = self.hidden
        h3 = 3 * hid
        for w_ih, w_hh, b in self.layers:
            gates_in = seq @ w_ih + b[:, None]  # (K, W, 4H)
            out = np.empty((k, w_len, hid), dtype=np.float32)
            hs = None
            c = None
            for t in range(w_len):
                g = np.tanh(
                    gates_in[:, t] if hs is None else gates_in[:, t] + (hs[:, None] @ w_hh)[:, 0]
                )  # the gates pre-scaled as in LSTMEngine
                s = g[:, :h3] * 0.5 + 0.5
                cand = g[:, h3:]
                i, f, o = s[:, :hid], s[:, hid : 2 * hid], s[:, 2 * hid :]
                c = i * cand if c is None else f * c + i * cand
                hs = o * np.tanh(c)
                out[:, t] = hs
            seq = out
        return (seq[:, -1:] @ self.head[0])[:, 0] + self.head[1]


class DVBFEngine:
    """One filter update of :class:`~joint_calib.train.models.FusionDVBF` in
    numpy (posterior means)."""

    def __init__(self, model: FusionDVBF, eps: np.ndarray):
        self.pre = _Pre(model)
        self.rec = [
            (_np(lin.weight), _np(lin.bias)) for lin in (model.rec1, model.rec2, model.rec3)
        ]
        self.latent = model.latent
        self.mix = (_np(model.mix.weight).T.copy(), _np(model.mix.bias))
        k = model.A.shape[0]
        self.a = _np(model.A).reshape(k, -1)
        self.b = _np(model.B).reshape(k, -1)
        self.c = _np(model.c)
        self.control = model.control
        self.var_w = np.exp(_np(model.trans_logvar))
        self.dec = [
            (_np(m.weight).T.copy(), _np(m.bias))
            for m in model.dec_y
            if isinstance(m, torch.nn.Linear)
        ]
        self.eps = eps.astype(np.float32)

    def measure(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = x[:, None, :]  # (S, 1, in)
        for j, (w, b) in enumerate(self.rec):
            h = h @ w + b[:, None, :]
            if j < 2:
                h = _silu(h)
        h = h[:, 0, :]
        return h[:, : self.latent], np.clip(h[:, self.latent :], -12.0, 8.0)

    def predict(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        logits = np.concatenate([z, u]) @ self.mix[0] + self.mix[1]
        e = np.exp(logits - logits.max())
        alpha = e / e.sum()
        a = (alpha @ self.a).reshape(self.latent, self.latent)
        b = (alpha @ self.b).reshape(self.latent, self.control)
        return a @ z + b @ u + alpha @ self.c

    def decode(self, z: np.ndarray) -> np.ndarray:
        h = z
        for j, (w, b) in enumerate(self.dec):
            h = h @ w + b
            if j < len(self.dec) - 1:
                h = _silu(h)
        return h

    def step(
        self, field: np.ndarray, usable: np.ndarray, u_prev: np.ndarray, z_prev: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(S, 3)``, ``(S,)``, normalised ``u_prev (3,)``, previous mean or None → mean, var."""
        mu, logvar = self.measure(self.pre.field(field, usable))
        if z_prev is None:
            p_mean, p_var = np.zeros(self.latent, np.float32), np.ones(self.latent, np.float32)
        else:
            p_mean, p_var = self.predict(z_prev, u_prev), self.var_w
        prec_i = np.exp(-logvar) * usable[:, None]
        var = 1.0 / (1.0 / p_var + prec_i.sum(axis=0))
        mean = var * (p_mean / p_var + (prec_i * mu).sum(axis=0))
        return mean.astype(np.float32), var.astype(np.float32)


def matrix_to_quat_xyzw(r: np.ndarray) -> np.ndarray:
    """One rotation matrix → quaternion (x, y, z, w), ``w >= 0`` (Shepperd's method)."""
    m00, m01, m02 = float(r[0, 0]), float(r[0, 1]), float(r[0, 2])
    m10, m11, m12 = float(r[1, 0]), float(r[1, 1]), float(r[1, 2])
    m20, m21, m22 = float(r[2, 0]), float(r[2, 1]), float(r[2, 2])
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        s = 2.0 * math.sqrt(1.0 + tr)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    out = np.array(q)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


def matrix_to_euler_xyz(r: np.ndarray) -> np.ndarray:
    """One matrix → the robot's angles for extrinsic "xyz" (R = Rz(q2)·Ry(q1)·Rx(q0)).

    Decomposing ``Rz(q2)·Ry(q1)·Rx(q0)`` entry by entry: q0 = atan2(R21, R22),
    q1 = atan2(-R20, sqrt(R21² + R22²)), q2 = atan2(R10, R00) (valid for |q1| < 90°).
    """
    r21, r22, r20 = float(r[2, 1]), float(r[2, 2]), float(r[2, 0])
    if abs(r20) > 1.0 - 1e-9:  # gimbal lock (|q1| = 90°, outside any joint's range): scipy decides
        import warnings

        from scipy.spatial.transform import Rotation

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return Rotation.from_matrix(r).as_euler("xyz")
    return np.array(
        [
            math.atan2(r21, r22),
            math.atan2(-r20, math.hypot(r21, r22)),
            math.atan2(float(r[1, 0]), float(r[0, 0])),
        ]
    )
