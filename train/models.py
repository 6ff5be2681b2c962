"""The estimators: a single-reading MLP, the paper's window LSTM and the Fusion DVBF.

Every model reads *raw* readings (mT, NaN allowed) plus per-sensor ok flags and normalises them
itself with buffers holding the train-split stats, so the saved weights, the streaming class and
an exported ONNX graph all see the same inputs. Outputs are 6D rotations (first two columns of R,
see :mod:`joint_calib.rotations`), mapped to ``SO(3)`` by Gram–Schmidt.

Input features per reading for the MLP and LSTM: the ``S×3`` normalised field with flagged or
missing sensors set to 0 (the train mean), followed by the ``S`` ok flags as 0/1, so a network can
tell "flagged" from "at the mean". Training randomly flags a few readings (``flag_dropout``) so
that the flag has been seen before it matters.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .data import Normalisation
from .rotations_torch import sixd_to_matrix

LOG_2PI = math.log(2.0 * math.pi)
IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


class Preprocess(nn.Module):
    """Normalise readings and targets with the train-split stats; zero what is unusable."""

    # buffers (register_buffer), declared for the type checker
    mag_mean: torch.Tensor
    mag_std: torch.Tensor
    target_mean: torch.Tensor
    target_std: torch.Tensor

    def __init__(self, sensor_count: int, norm: Normalisation | None = None):
        super().__init__()
        s = sensor_count
        self.register_buffer(
            "mag_mean",
            torch.zeros(s, 3) if norm is None else torch.tensor(norm.mag_mean, dtype=torch.float32),
        )
        self.register_buffer(
            "mag_std",
            torch.ones(s, 3) if norm is None else torch.tensor(norm.mag_std, dtype=torch.float32),
        )
        self.register_buffer(
            "target_mean",
            torch.zeros(3) if norm is None else torch.tensor(norm.target_mean, dtype=torch.float32),
        )
        self.register_buffer(
            "target_std",
            torch.ones(3) if norm is None else torch.tensor(norm.target_std, dtype=torch.float32),
        )

    def field(self, field_mT: torch.Tensor, ok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(…, S, 3)`` mT and ``(…, S)`` flags → normalised field (0 where
        unusable), ok as 0/1."""
        bad = torch.isnan(field_mT) | torch.isinf(field_mT)  # (isfinite has no ONNX export)
        okf = ok.to(field_mT.dtype) * (1.0 - bad.any(dim=-1).to(field_mT.dtype))
        x = (field_mT - self.mag_mean) / self.mag_std
        return torch.where(okf.unsqueeze(-1) > 0, x, torch.zeros_like(x)), okf

    def target(self, target: torch.Tensor) -> torch.Tensor:
        """``(…, 3)`` rad → normalised; unknown (NaN) targets become 0 (the train mean)."""
        nan = torch.isnan(target)
        return torch.where(
            nan, torch.zeros_like(target), (target - self.target_mean) / self.target_std
        )


class MLPEstimator(nn.Module):
    """Feed-forward baseline on the latest reading alone (what the paper argues against)."""

    kind = "mlp"

    def __init__(
        self,
        sensor_count: int,
        norm: Normalisation | None = None,
        hidden: int = 192,
        layers: int = 4,
        dropout: float = 0.0,
        window: int = 1,
    ):
        super().__init__()
        self.arch = {"hidden": hidden, "layers": layers, "dropout": dropout, "window": 1}
        self.window = 1
        self.pre = Preprocess(sensor_count, norm)
        dims = [sensor_count * 4] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            mods += [nn.Linear(a, b), nn.SiLU()] + ([nn.Dropout(dropout)] if dropout > 0 else [])
        self.body = nn.Sequential(*mods)
        self.head = nn.Linear(hidden, 6)
        _init_head(self.head)

    def forward(self, field_mT: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """``(B, W, S, 3)``, ``(B, W, S)`` → 6D ``(B, 6)`` from the last reading of the window."""
        x, okf = self.pre.field(field_mT[:, -1], ok[:, -1])
        return self.head(self.body(torch.cat([x.flatten(1), okf], dim=-1)))

    def outputs(self, field_mT: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """The outputs training scores, ``(B, 1, 6)``: the last reading's alone."""
        return self(field_mT, ok).unsqueeze(1)


class LSTMEstimator(nn.Module):
    """The paper's LSTM: the last ``window`` readings, 2 layers × 100, 6D output (the paper's
    dropout 0.2 is an option; the family's default is 0, see
    :mod:`joint_calib.train.window_models`)."""

    kind = "lstm"

    def __init__(
        self,
        sensor_count: int,
        norm: Normalisation | None = None,
        hidden: int = 100,
        layers: int = 2,
        dropout: float = 0.0,
        window: int = 5,
    ):
        super().__init__()
        self.arch = {"hidden": hidden, "layers": layers, "dropout": dropout, "window": window}
        self.window = window
        self.pre = Preprocess(sensor_count, norm)
        self.lstm = nn.LSTM(
            sensor_count * 4,
            hidden,
            layers,
            batch_first=True,
            dropout=dropout if layers > 1 else 0.0,
        )
        self.head = nn.Linear(hidden, 6)
        _init_head(self.head)

    def forward(self, field_mT: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """``(B, W, S, 3)``, ``(B, W, S)`` → 6D ``(B, 6)`` for the window's last reading."""
        return self.head(self._steps(field_mT, ok)[:, -1])

    def outputs(self, field_mT: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """The outputs training scores, ``(B, W, 6)``: the head on every step of the window, each
        an estimate of its own reading's orientation from the readings up to it."""
        return self.head(self._steps(field_mT, ok))

    def _steps(self, field_mT: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """The top layer's output at every step of the window, ``(B, W, hidden)``."""
        x, okf = self.pre.field(field_mT, ok)
        out, _ = self.lstm(torch.cat([x.flatten(2), okf], dim=-1))
        return out


def _init_head(head: nn.Module) -> None:
    # Start at the identity rotation with small weights: the first steps are not spent escaping
    # a degenerate 6D (two parallel columns make Gram–Schmidt ill-conditioned).
    assert isinstance(head, nn.Linear)  # a 6D head is the last Linear of its MLP
    nn.init.normal_(head.weight, std=1e-3)
    with torch.no_grad():
        head.bias.copy_(torch.tensor(IDENTITY_6D))


class GroupedLinear(nn.Module):
    """``G`` independent linear maps applied to ``(…, G, in)``: one network per sensor, batched."""

    def __init__(self, groups: int, d_in: int, d_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)
        self.weight = nn.Parameter(torch.empty(groups, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, d_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # (…, G, in) → (G, N, in) @ (G, in, out): one bmm, no broadcast copies of the weights
        lead = x.shape[:-2]
        g, d_in = x.shape[-2], x.shape[-1]
        flat = x.reshape(-1, g, d_in).transpose(0, 1)
        out = torch.bmm(flat, self.weight).transpose(0, 1)
        return out.reshape(*lead, g, -1) + self.bias


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, hidden),
        nn.SiLU(),
        nn.Linear(hidden, hidden),
        nn.SiLU(),
        nn.Linear(hidden, d_out),
    )


def _no_steps(z0: torch.Tensor, *_: object) -> tuple[torch.Tensor, ...]:
    """The scan of a one-step sequence: nothing after t = 0."""
    empty = z0.new_zeros(z0.shape[0], 0, z0.shape[-1])
    return empty, empty, empty


class _TransitionScan(torch.autograd.Function):
    """The filter's recursion over ``t = 1 … T-1`` with a hand-written backward pass.

    Per step: ``[logits | A·z] = z_{t-1} W``, ``α = softmax(logits + mix_t)``,
    ``pred = Σ_k α_k (A_k z + B_k u + c_k)``, ``m_t = var_t (pred / σ_w² + info_t)``,
    ``z_t = m_t + noise_t``: the fusion's arithmetic in the streaming engines' order, since a
    filter whose transition amplifies (an early or poorly trained one) turns any change of
    rounding into a different estimate a few hundred readings later.
    Why by hand: autograd recorded ~10 small ops per step, and their bookkeeping cost more than
    their arithmetic (7 of a training step's 26 ms on one CPU thread, now 4); here the backward is
    a dozen kernels per step, and the weights' gradient one matmul over all steps. Without a
    gradient to take (inference), nothing is kept for the backward.
    Returns ``(m, z, pred)``, each ``(B, T-1, Z)``.
    """

    @staticmethod
    def forward(ctx, z0, w, mix, bu, var, var_w, info, noise):  # noqa: ANN001, ANN205 - torch's
        bsz, steps, k = mix.shape
        z_dim = z0.shape[-1]
        keep = any(ctx.needs_input_grad)
        z = z0
        prev, alphas, hs, preds, means, zs = [], [], [], [], [], []
        for j in range(steps):
            out = z @ w
            alpha = torch.softmax(out[:, :k] + mix[:, j], dim=-1)
            h = out[:, k:].view(bsz, k, z_dim) + bu[:, j]
            pred = (alpha.unsqueeze(-1) * h).sum(dim=1)
            m = var[:, j] * (pred / var_w + info[:, j])
            if keep:
                prev.append(z)
                alphas.append(alpha)
                hs.append(h)
            z = m + noise[:, j] if noise is not None else m
            preds.append(pred)
            means.append(m)
            zs.append(z)
        st = lambda xs: torch.stack(xs, dim=1)  # noqa: E731
        pred_all = st(preds)
        if keep:
            ctx.save_for_backward(w, var, var_w, info, st(prev), st(alphas), st(hs), pred_all)
        ctx.has_noise = noise is not None
        return st(means), st(zs), pred_all

    @staticmethod
    def backward(ctx, g_m, g_z, g_pred):  # noqa: ANN001, ANN205 - torch's signature
        w, var, var_w, info, prev, alpha, h, pred = ctx.saved_tensors
        bsz, steps, k = alpha.shape
        c1 = var / var_w  # dm/dpred
        carry = torch.zeros_like(prev[:, 0])  # dL/dz_t from the steps after t
        g_zs, g_ms, g_outs = [], [], []
        for j in reversed(range(steps)):
            gz = carry if g_z is None else g_z[:, j] + carry
            gm = gz if g_m is None else gz + g_m[:, j]
            gp = gm * c1[:, j] if g_pred is None else torch.addcmul(g_pred[:, j], gm, c1[:, j])
            a = alpha[:, j]
            gh = a.unsqueeze(-1) * gp.unsqueeze(1)  # (B, K, Z)
            ga = (h[:, j] * gp.unsqueeze(1)).sum(dim=-1)  # (B, K)
            gl = a * (ga - (a * ga).sum(dim=-1, keepdim=True))  # through the softmax
            g_out = torch.cat([gl, gh.flatten(1)], dim=1)
            carry = g_out @ w.T
            g_zs.append(gz)
            g_ms.append(gm)
            g_outs.append(g_out)
        st = lambda xs: torch.stack(xs[::-1], dim=1)  # noqa: E731
        g_z_all, g_m_all, g_out_all = st(g_zs), st(g_ms), st(g_outs)
        g_w = prev.reshape(-1, prev.shape[-1]).T @ g_out_all.reshape(-1, g_out_all.shape[-1])
        g_mix = g_out_all[..., :k]
        g_bu = g_out_all[..., k:].unflatten(-1, (k, -1))
        g_noise = g_z_all if ctx.has_noise else None
        g_var = g_m_all * (pred / var_w + info)
        g_var_w = -(g_m_all * c1 * pred / var_w).sum(dim=(0, 1))
        return carry, g_w, g_mix, g_bu, g_var, g_var_w, g_m_all * var, g_noise


class FusionDVBF(nn.Module):
    """Fusion Deep Variational Bayes Filter (Karl et al. 2017; the paper's §3.3).

    * Recognition: one Gaussian network per sensor, ``q_i(z | x_i) = N(μ_i, diag σ_i²)``; the net
      outputs ``(μ_i, log σ_i²)`` — log *variances*.
    * Transition: ``z_t = A z_{t-1} + B u_{t-1} + c + w``, ``w ~ N(0, diag σ_w²)``, with
      ``(A, B, c) = Σ_k α_k (A_k, B_k, c_k)`` over ``bases`` base matrices and
      ``α = softmax(W [z_{t-1}, u_{t-1}])``; ``u`` = the commanded joint targets (normalised).
      ``p(z_1) = N(0, I)``.
    * Fusion: the filtering posterior is the normalised product of the transition prediction and
      the usable sensors' Gaussians: precisions add, ``1/σ² = 1/σ_w² + Σ_i ok_i/σ_i²`` and
      ``μ = σ² (μ_pred/σ_w² + Σ_i ok_i μ_i/σ_i²)`` (the paper prints σ instead of σ² in the
      mean; the product of Gaussians needs the variance). A flagged sensor is left out of the
      product, which is exactly "no measurement from that sensor".
    * Decoders: ``p(x | z)`` Gaussian with learned per-axis variance, ``p(y | z)`` a 6D output
      mapped to ``R`` with an isotropic Gaussian on the matrix entries (learned variance).
    * Training: reparameterised samples ``z = μ + σ ε``; loss = −ELBO with the KL annealed by
      ``beta``, plus ``alpha Σ_i ‖μ_i‖²``. Inference runs the same recursion on posterior means,
      one reading at a time.
    """

    kind = "dvbf"

    def __init__(
        self,
        sensor_count: int,
        norm: Normalisation | None = None,
        latent: int = 16,
        bases: int = 16,
        hidden: int = 128,
        control: int = 3,
        window: int = 1,
    ):
        super().__init__()
        self.arch = {
            "latent": latent,
            "bases": bases,
            "hidden": hidden,
            "control": control,
            "window": 1,
        }
        self.window = 1
        self.sensor_count, self.latent, self.control = sensor_count, latent, control
        self.pre = Preprocess(sensor_count, norm)
        s, h, z = sensor_count, hidden, latent
        self.rec1 = GroupedLinear(s, 3, h)
        self.rec2 = GroupedLinear(s, h, h)
        self.rec3 = GroupedLinear(s, h, 2 * z)
        self.mix = nn.Linear(z + control, bases)
        self.A = nn.Parameter(torch.eye(z).repeat(bases, 1, 1) + 0.01 * torch.randn(bases, z, z))
        self.B = nn.Parameter(0.01 * torch.randn(bases, z, control))
        self.c = nn.Parameter(torch.zeros(bases, z))
        self.trans_logvar = nn.Parameter(torch.full((z,), math.log(0.1**2)))
        self.dec_x = _mlp(z, h, s * 3)
        self.dec_x_logvar = nn.Parameter(torch.zeros(s * 3))
        self.dec_y = _mlp(z, h, 6)
        self.dec_y_logvar = nn.Parameter(torch.tensor([math.log(0.1**2)]))
        _init_head(self.dec_y[-1])

    # ---- pieces ------------------------------------------------------------------------------

    def measure(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised field ``(…, S, 3)`` → per-sensor ``μ_i, log σ_i²`` ``(…, S, latent)``."""
        h = torch.nn.functional.silu(self.rec1(x))
        h = torch.nn.functional.silu(self.rec2(h))
        mu, logvar = self.rec3(h).chunk(2, dim=-1)
        return mu, logvar.clamp(-12.0, 8.0)

    def predict(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Locally linear transition mean ``A(z,u) z + B(z,u) u + c(z,u)``."""
        alpha = torch.softmax(self.mix(torch.cat([z, u], dim=-1)), dim=-1)
        a = torch.einsum("...k,kij->...ij", alpha, self.A)
        b = torch.einsum("...k,kij->...ij", alpha, self.B)
        c = alpha @ self.c
        return (a @ z.unsqueeze(-1)).squeeze(-1) + (b @ u.unsqueeze(-1)).squeeze(-1) + c

    @staticmethod
    def fuse(
        prior_mean: torch.Tensor,
        prior_var: torch.Tensor,
        mu: torch.Tensor,
        logvar: torch.Tensor,
        okf: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Product of Gaussians: prior ``(…, Z)`` with sensors ``(…, S, Z)`` weighted by ``okf``."""
        prec_i = torch.exp(-logvar) * okf.unsqueeze(-1)
        prec = 1.0 / prior_var + prec_i.sum(dim=-2)
        var = 1.0 / prec
        mean = var * (prior_mean / prior_var + (prec_i * mu).sum(dim=-2))
        return mean, var

    def decode_rotation(self, z: torch.Tensor) -> torch.Tensor:
        return self.dec_y(z)

    # ---- the filter --------------------------------------------------------------------------

    def step(
        self,
        x: torch.Tensor,
        okf: torch.Tensor,
        u_prev: torch.Tensor,
        z_prev: torch.Tensor,
        started: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One filter update on normalised inputs. ``started`` ``(B, 1)``: 0 → prior N(0, I)."""
        mu, logvar = self.measure(x)
        pred = self.predict(z_prev, u_prev)
        prior_mean = started * pred
        prior_var = started * torch.exp(self.trans_logvar) + (1.0 - started)
        return self.fuse(prior_mean, prior_var, mu, logvar, okf)

    def run(
        self,
        field_mT: torch.Tensor,
        ok: torch.Tensor,
        target: torch.Tensor,
        *,
        sample: bool,
        flag_dropout: float = 0.0,
    ) -> dict[str, torch.Tensor]:
        """Filter whole sequences ``(B, T, …)`` from the N(0, I) prior at ``t = 0``.

        ``sample=True`` (training) propagates reparameterised samples; ``False`` propagates the
        posterior means (the deterministic filter used at inference).
        """
        x, okf = self.pre.field(field_mT, ok)
        if flag_dropout > 0:
            okf = okf * (torch.rand_like(okf) >= flag_dropout).to(okf.dtype)
        u = self.pre.target(target)
        mu, logvar = self.measure(x)  # measurements do not depend on the state: all at once
        bsz, steps, z_dim = x.shape[0], x.shape[1], self.latent
        # Everything but the transition mean is known before the recursion, so it is computed for
        # all t at once and the loop holds only what depends on z_{t-1} (a handful of ops per
        # step instead of ~30: the loop's per-op overhead dominated training and filtering).
        # The sensors' precision and information (the fusion's sums over sensors):
        prec_i = torch.exp(-logvar) * okf.unsqueeze(-1)
        prec_s, info_s = prec_i.sum(dim=-2), (prec_i * mu).sum(dim=-2)  # (B, T, Z)
        var_w = torch.exp(self.trans_logvar)
        prior_var = torch.cat(
            [x.new_ones(bsz, 1, z_dim), var_w.expand(bsz, steps - 1, z_dim)], dim=1
        )
        var = 1.0 / (1.0 / prior_var + prec_s)  # the posterior variance does not depend on z
        noise = var.sqrt() * torch.randn_like(var) if sample else None
        # the transition's z-independent parts for every t: the mixing logits' control term and
        # B_k u + c_k for every base; A_k z for all bases is one matmul with A laid out (Z, K·Z)
        w_z, w_u = self.mix.weight[:, :z_dim], self.mix.weight[:, z_dim:]
        mix_u = u @ w_u.T + self.mix.bias  # (B, T, K)
        bu_c = torch.einsum("btc,kic->btki", u, self.B) + self.c  # (B, T, K, Z)
        a_flat = self.A.permute(2, 0, 1).reshape(z_dim, -1)  # [j, k·Z + i] = A[k, i, j]
        m0 = var[:, 0] * info_s[:, 0]  # t = 0: the N(0, I) prior
        z0 = m0 + noise[:, 0] if noise is not None else m0
        scan = _TransitionScan.apply if steps > 1 else _no_steps
        means_r, zs_r, preds_r = scan(
            z0,
            torch.cat([w_z.T, a_flat], dim=1),
            mix_u[:, :-1],
            bu_c[:, :-1],
            var[:, 1:],
            var_w,
            info_s[:, 1:],
            noise[:, 1:] if noise is not None else None,
        )
        cat = lambda first, rest: torch.cat([first.unsqueeze(1), rest], dim=1)  # noqa: E731
        return {
            "x": x,
            "okf": okf,
            "mu": mu,
            "logvar": logvar,
            "mean": cat(m0, means_r),
            "var": var,
            "z": cat(z0, zs_r),
            "prior_mean": cat(x.new_zeros(bsz, z_dim), preds_r),
            "prior_var": prior_var,
        }

    def loss(
        self,
        field_mT: torch.Tensor,
        ok: torch.Tensor,
        target: torch.Tensor,
        rotation: torch.Tensor,
        gt_valid: torch.Tensor,
        *,
        beta: float,
        alpha: float,
        flag_dropout: float = 0.0,
        corrupted: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Negative ELBO per time step (plus the α term) on chunks ``(B, T, …)``.

        ``corrupted`` ``(B, T, S)`` marks readings that training augmentation corrupted on
        purpose: they are fed to the recognition nets but not scored by ``p(x | z)``, which
        models clean readings.
        """
        r = self.run(field_mT, ok, target, sample=True, flag_dropout=flag_dropout)
        z, okf = r["z"], r["okf"]
        okf_x = okf if corrupted is None else okf * (~corrupted).to(okf.dtype)
        # p(x | z): Gaussian on the normalised field of the usable sensors.
        x_hat = self.dec_x(z).unflatten(-1, (self.sensor_count, 3))
        lv_x = self.dec_x_logvar.view(self.sensor_count, 3)
        nll_x = 0.5 * (((r["x"] - x_hat) ** 2) * torch.exp(-lv_x) + lv_x + LOG_2PI).sum(-1)
        nll_x = (nll_x * okf_x).sum(-1)
        # p(y | z): Gaussian on the 9 entries of R, frames with valid ground truth only.
        r_hat = sixd_to_matrix(self.dec_y(z))
        lv_y = self.dec_y_logvar
        sq = ((r_hat - rotation) ** 2).sum(dim=(-2, -1))
        valid = gt_valid.to(z.dtype)
        nll_y = 0.5 * (sq * torch.exp(-lv_y) + 9.0 * (lv_y + LOG_2PI)) * valid
        # KL(q(z_t | …) || p(z_t | z_{t-1}, u_{t-1})), both diagonal Gaussians, analytic.
        qm, qv, pm, pv = r["mean"], r["var"], r["prior_mean"], r["prior_var"]
        kl = 0.5 * (torch.log(pv) - torch.log(qv) + (qv + (qm - pm) ** 2) / pv - 1.0).sum(-1)
        mu2 = ((r["mu"] ** 2).sum(-1) * okf).sum(-1)
        n = z.shape[0] * z.shape[1]
        total = (nll_x.sum() + nll_y.sum() + beta * kl.sum() + alpha * mu2.sum()) / n
        chordal = (sq * valid).sum() / valid.sum().clamp_min(1.0)
        return {
            "loss": total,
            "nll_x": nll_x.sum() / n,
            "nll_y": nll_y.sum() / n,
            "kl": kl.sum() / n,
            "mu2": mu2.sum() / n,
            "chordal": chordal,
        }


class DVBFStep(nn.Module):
    """One DVBF filter update on raw inputs, as a graph of its own (streaming, ONNX export).

    Inputs: ``field_mT (B, S, 3)``, ``ok (B, S)`` (0/1), ``target_prev (B, 3)`` (rad, NaN if
    unknown), ``z_prev (B, Z)`` (previous posterior mean), ``started (B, 1)`` (0 for the first
    reading). Outputs: posterior mean and variance ``(B, Z)`` and the 6D rotation ``(B, 6)``.
    """

    def __init__(self, model: FusionDVBF):
        super().__init__()
        self.model = model

    def forward(
        self,
        field_mT: torch.Tensor,
        ok: torch.Tensor,
        target_prev: torch.Tensor,
        z_prev: torch.Tensor,
        started: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m = self.model
        x, okf = m.pre.field(field_mT, ok)
        mean, var = m.step(x, okf, m.pre.target(target_prev), z_prev, started)
        return mean, var, m.dec_y(mean)
