"""The models' maths: DVBF fusion and KL, numpy streaming engines == torch, exports == torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from joint_calib.train.data import Normalisation
from joint_calib.train.dvbf import std_noise
from joint_calib.train.export import (
    DVBFGraph,
    WindowGraph,
    dvbf_inputs,
    export_model,
    run_onnx,
    window_inputs,
)
from joint_calib.train.fast import DVBFEngine, LSTMEngine, MLPEngine
from joint_calib.train.models import FusionDVBF, _TransitionScan
from joint_calib.train.registry import build as build_model

S = 4


def _norm() -> Normalisation:
    rng = np.random.default_rng(0)
    return Normalisation(
        rng.normal(size=(S, 3)) * 5,
        rng.uniform(2, 8, size=(S, 3)),
        np.array([-0.3, -0.7, -0.9]),
        np.array([0.4, 0.3, 0.5]),
    )


def example_inputs(m: torch.nn.Module, config: dict, batch: int = 3, seed: int = 0) -> dict:
    return (dvbf_inputs if m.kind == "dvbf" else window_inputs)(m, batch=batch, seed=seed)


def _model(kind: str) -> torch.nn.Module:
    torch.manual_seed(1)
    m = build_model(kind, S, _norm())
    # random, non-trivial weights everywhere (the identity-initialised heads hide mistakes)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return m.eval()


def test_fusion_is_the_product_of_gaussians():
    # 1-D check against the textbook product: precisions add, mean is precision-weighted
    prior_m, prior_v = torch.tensor([[0.5]]), torch.tensor([[2.0]])
    mu = torch.tensor([[[1.0], [-1.0], [3.0]]])
    var = torch.tensor([[[0.5], [1.0], [0.25]]])
    mean, v = FusionDVBF.fuse(prior_m, prior_v, mu, var.log(), torch.ones(1, 3))
    prec = 1 / 2.0 + 1 / 0.5 + 1 / 1.0 + 1 / 0.25
    assert float(v) == pytest.approx(1 / prec)
    assert float(mean) == pytest.approx((0.5 / 2.0 + 1.0 / 0.5 - 1.0 / 1.0 + 3.0 / 0.25) / prec)
    # numerically: the normalised product of the four densities has that mean and variance
    x = torch.linspace(-10, 10, 200001, dtype=torch.float64)
    logp = -0.5 * (x - 0.5) ** 2 / 2.0
    for m_i, v_i in zip(mu.flatten().double(), var.flatten().double(), strict=True):
        logp = logp - 0.5 * (x - m_i) ** 2 / v_i
    p = torch.exp(logp - logp.max())
    p = p / p.sum()
    num_mean = float((p * x).sum())
    assert float(mean) == pytest.approx(num_mean, abs=1e-6)
    assert float(v) == pytest.approx(float((p * (x - num_mean) ** 2).sum()), rel=1e-4)


def test_a_flagged_sensor_is_left_out_of_the_product():
    g = torch.Generator().manual_seed(0)
    prior_m, prior_v = torch.randn(2, 5, generator=g), torch.rand(2, 5, generator=g) + 0.1
    mu, logvar = torch.randn(2, 3, 5, generator=g), torch.randn(2, 3, 5, generator=g)
    ok = torch.tensor([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    m_all, v_all = FusionDVBF.fuse(prior_m, prior_v, mu, logvar, ok)
    keep = [0, 2]
    m_two, v_two = FusionDVBF.fuse(
        prior_m[:1], prior_v[:1], mu[:1, keep], logvar[:1, keep], torch.ones(1, 2)
    )
    torch.testing.assert_close(m_all[:1], m_two)
    torch.testing.assert_close(v_all[:1], v_two)
    # no usable sensor: the posterior is the prediction
    m0, v0 = FusionDVBF.fuse(prior_m, prior_v, mu, logvar, torch.zeros(2, 3))
    torch.testing.assert_close(m0, prior_m)
    torch.testing.assert_close(v0, prior_v)


def test_dvbf_loss_terms_and_reparameterised_gradients():
    m = _model("dvbf").train()
    torch.manual_seed(3)
    b, t = 3, 6
    field = m.pre.mag_mean + m.pre.mag_std * torch.randn(b, t, S, 3)
    ok = torch.ones(b, t, S, dtype=torch.bool)
    target = torch.randn(b, t, 3)
    rotation = torch.eye(3).expand(b, t, 3, 3)
    valid = torch.ones(b, t, dtype=torch.bool)
    torch.manual_seed(5)
    out = m.loss(field, ok, target, rotation, valid, beta=1.0, alpha=0.0)
    # the analytic KL equals torch.distributions' for the same Gaussians
    torch.manual_seed(5)
    r = m.run(field, ok, target, sample=True)
    q = torch.distributions.Normal(r["mean"], r["var"].sqrt())
    p = torch.distributions.Normal(r["prior_mean"], r["prior_var"].sqrt())
    kl = torch.distributions.kl_divergence(q, p).sum(-1).mean()
    assert float(out["kl"].detach()) == pytest.approx(float(kl.detach()), rel=1e-5)
    # gradients reach the recognition nets through the sample z = μ + σ ε (reparameterisation)
    out["loss"].backward()
    assert m.rec1.weight.grad.abs().sum() > 0
    assert m.A.grad.abs().sum() > 0 and m.B.grad.abs().sum() > 0
    assert m.trans_logvar.grad.abs().sum() > 0


def test_dvbf_invalid_ground_truth_does_not_change_the_loss():
    m = _model("dvbf").train()
    b, t = 2, 5
    field = m.pre.mag_mean + m.pre.mag_std * torch.randn(b, t, S, 3)
    ok = torch.ones(b, t, S, dtype=torch.bool)
    target = torch.randn(b, t, 3)
    rot_a = torch.eye(3).expand(b, t, 3, 3).clone()
    valid = torch.ones(b, t, dtype=torch.bool)
    valid[0, 2:4] = False
    rot_b = rot_a.clone()
    rot_b[0, 2:4] = torch.tensor(
        [[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]
    )  # a wrong pose where gt is invalid
    torch.manual_seed(9)
    la = m.loss(field, ok, target, rot_a, valid, beta=0.5, alpha=1e-3)["loss"].detach()
    torch.manual_seed(9)
    lb = m.loss(field, ok, target, rot_b, valid, beta=0.5, alpha=1e-3)["loss"].detach()
    assert float(la) == float(lb)
    rot_b[0, 1] = rot_b[0, 2]  # …while the same change at a valid row does change it
    torch.manual_seed(9)
    assert float(
        m.loss(field, ok, target, rot_b, valid, beta=0.5, alpha=1e-3)["loss"].detach()
    ) != float(la)


def test_transition_mixture_weights_form_a_convex_combination():
    m = _model("dvbf")
    z, u = torch.randn(7, m.latent), torch.randn(7, 3)
    alpha = torch.softmax(m.mix(torch.cat([z, u], -1)), -1)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(7))
    a = torch.einsum("nk,kij->nij", alpha, m.A)
    b = torch.einsum("nk,kij->nij", alpha, m.B)
    c = alpha @ m.c
    expected = (a @ z[..., None])[..., 0] + (b @ u[..., None])[..., 0] + c
    torch.testing.assert_close(m.predict(z, u), expected)


def _reference_run(m: FusionDVBF, field, ok, target, *, sample: bool) -> dict:
    """The filter as first written: one ``predict`` + ``fuse`` per step (the recursion in
    :meth:`FusionDVBF.run` now computes everything independent of ``z_{t-1}`` up front)."""
    x, okf = m.pre.field(field, ok)
    u = m.pre.target(target)
    mu, logvar = m.measure(x)
    bsz, steps = x.shape[0], x.shape[1]
    var_w = torch.exp(m.trans_logvar)
    z = x.new_zeros(bsz, m.latent)
    out = {k: [] for k in ("mean", "var", "z", "prior_mean", "prior_var")}
    for t in range(steps):
        if t == 0:
            p_mean, p_var = x.new_zeros(bsz, m.latent), x.new_ones(bsz, m.latent)
        else:
            p_mean, p_var = m.predict(z, u[:, t - 1]), var_w.expand(bsz, -1)
        mean, var = m.fuse(p_mean, p_var, mu[:, t], logvar[:, t], okf[:, t])
        z = mean + var.sqrt() * torch.randn_like(mean) if sample else mean
        for k, v in zip(out, (mean, var, z, p_mean, p_var), strict=True):
            out[k].append(v)
    return {k: torch.stack(v, dim=1) for k, v in out.items()}


def _filter_inputs(m: FusionDVBF, b: int, t: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    field = m.pre.mag_mean + m.pre.mag_std * torch.randn(b, t, S, 3, generator=g)
    ok = torch.rand(b, t, S, generator=g) > 0.3  # flagged sensors
    ok[0, min(2, t - 1)] = False  # a reading with no usable sensor: the posterior is the prior
    field[-1, t // 2, 1] = float("nan")  # a missing axis: that sensor is left out
    target = torch.randn(b, t, 3, generator=g)
    target[1 % b, t - 1] = float("nan")  # unknown control
    return field, ok, target


@pytest.mark.parametrize(
    "b, t, dtype",
    # 40 steps in float64: this random, unstable transition grows the state to ~10³, where float32
    # rounding alone (differently ordered sums) differs by more than 1e-5
    [(5, 9, torch.float32), (2, 1, torch.float32), (3, 40, torch.float64)],
)
def test_dvbf_filter_equals_the_step_by_step_recursion(b, t, dtype):
    m = _model("dvbf").to(dtype)
    field, ok, target = (v.to(dtype) if v.is_floating_point() else v
                         for v in _filter_inputs(m, b, t, seed=t))  # fmt: skip
    got = m.run(field, ok, target, sample=False)
    want = _reference_run(m, field, ok, target, sample=False)
    for k, v in want.items():
        assert got[k].shape == v.shape, k
        torch.testing.assert_close(got[k], v, atol=1e-5, rtol=1e-5, msg=k)
    # …and so are the gradients that training takes through it
    g = torch.Generator().manual_seed(0)
    weights = {k: torch.randn(v.shape, generator=g, dtype=dtype) for k, v in want.items()}
    grads = []
    for r in (got, want):
        m.zero_grad(set_to_none=True)
        sum((r[k] * w).sum() for k, w in weights.items()).backward()
        # a parameter the graph does not reach (the transition noise in a one-step run) may hold
        # a zero gradient instead of none
        grads.append({n: p.grad if p.grad is not None else torch.zeros_like(p)
                      for n, p in m.named_parameters()})  # fmt: skip
    for n in grads[1]:
        torch.testing.assert_close(grads[0][n], grads[1][n], atol=1e-5, rtol=1e-4, msg=n)


@pytest.mark.parametrize("with_noise", [True, False])
def test_transition_scan_backward_matches_finite_differences(with_noise):
    # the hand-written backward of the filter's recursion, against torch's numerical Jacobian: every
    # input (the sampled noise too, whose gradient reaches the posterior variance) and all three
    # outputs
    g = torch.Generator().manual_seed(3)
    b, t, k, z = 2, 5, 3, 4
    r = lambda *shape, s=1.0: s * torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    inputs = [
        r(b, z),
        r(z, k + k * z, s=0.5),
        r(b, t, k),
        r(b, t, k, z),
        r(b, t, z).abs() + 0.1,  # the posterior variance
        r(z).abs() + 0.5,  # the transition noise
        r(b, t, z),
        r(b, t, z, s=0.1) if with_noise else None,
    ]
    for v in inputs:
        if v is not None:
            v.requires_grad_(True)
    assert torch.autograd.gradcheck(_TransitionScan.apply, inputs, atol=1e-6, rtol=1e-5)


def test_dvbf_sampled_filter_has_the_reference_shapes_and_is_finite():
    m = _model("dvbf").train()
    field, ok, target = _filter_inputs(m, 4, 7, seed=2)
    torch.manual_seed(0)
    got = m.run(field, ok, target, sample=True)
    torch.manual_seed(0)
    want = _reference_run(m, field, ok, target, sample=True)
    for k, v in want.items():
        assert got[k].shape == v.shape and torch.isfinite(got[k]).all(), k
    # the variances and the first step's prior do not depend on the draws
    torch.testing.assert_close(got["var"], want["var"])
    torch.testing.assert_close(got["prior_var"], want["prior_var"])
    torch.testing.assert_close(got["prior_mean"][:, 0], want["prior_mean"][:, 0])


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
def test_numpy_window_engines_match_torch(kind):
    m = _model(kind)
    engine = MLPEngine(m) if kind == "mlp" else LSTMEngine(m)
    inputs = example_inputs(m, {"sensor_count": S}, batch=4)
    with torch.inference_mode():
        expected = m(inputs["field_mT"], inputs["ok"]).numpy()
    for i in range(4):
        field = inputs["field_mT"][i].numpy()
        usable = (inputs["ok"][i].numpy() > 0) & np.isfinite(field).all(-1)
        np.testing.assert_allclose(engine(field, usable), expected[i], atol=2e-5)


def test_numpy_dvbf_engine_matches_torch_filter():
    m = _model("dvbf")
    eng = DVBFEngine(m, std_noise(m.latent).numpy())
    torch.manual_seed(4)
    t = 12
    field = m.pre.mag_mean + m.pre.mag_std * torch.randn(1, t, S, 3)
    ok = torch.rand(1, t, S) > 0.2
    field[0, 3, 1] = float("nan")
    target = torch.randn(1, t, 3)
    target[0, 5] = float("nan")
    with torch.inference_mode():
        r = m.run(field, ok, target, sample=False)
    z = None
    u_prev = np.zeros(3, np.float32)
    for i in range(t):
        f = field[0, i].numpy()
        usable = ok[0, i].numpy() & np.isfinite(f).all(-1)
        mean, var = eng.step(f, usable, u_prev, z)
        np.testing.assert_allclose(mean, r["mean"][0, i].numpy(), atol=2e-5, rtol=1e-4)
        np.testing.assert_allclose(var, r["var"][0, i].numpy(), rtol=1e-4)
        z, u_prev = mean, eng.pre.target(target[0, i].numpy())


@pytest.mark.parametrize("kind", ["mlp", "lstm", "dvbf"])
def test_onnx_export_matches_torch_on_fresh_inputs(kind, tmp_path):
    m = _model(kind)
    config = {"sensor_count": S}
    path = export_model(m, tmp_path / f"{kind}.onnx", "onnx")
    inputs = example_inputs(m, config, batch=5, seed=11)  # not the inputs the export checked
    got = run_onnx(path, {k: v.numpy() for k, v in inputs.items()})
    with torch.inference_mode():
        graph = DVBFGraph(m) if kind == "dvbf" else WindowGraph(m)
        expected = graph(*inputs.values())
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-4, rtol=1e-4)
    rot = got[-1]
    np.testing.assert_allclose(
        np.einsum("bji,bjk->bik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5
    )


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_torchscript_export_round_trips(tmp_path):
    m = _model("lstm")
    path = export_model(m, tmp_path / "lstm.ts.pt", "torchscript")
    loaded = torch.jit.load(str(path))
    inputs = example_inputs(m, {"sensor_count": S}, batch=2, seed=5)
    with torch.no_grad():
        torch.testing.assert_close(loaded(*inputs.values())[0], m(*inputs.values()))


def test_lstm_is_the_papers_architecture():
    # the paper's layers, width and window; its dropout 0.2 is an option, not the default
    m = build_model("lstm", S)
    assert (m.lstm.num_layers, m.lstm.hidden_size, m.lstm.dropout, m.window) == (2, 100, 0.0, 5)
    assert build_model("lstm", S, dropout=0.2).lstm.dropout == 0.2
    assert m.lstm.input_size == S * 4  # 3 axes + 1 ok flag per sensor
    assert m.head.out_features == 6
    d = build_model("dvbf", S)
    assert (
        d.A.shape[0] == 16 and d.rec1.weight.shape[0] == S
    )  # 16 base matrices, one net per sensor


def test_dvbf_does_not_score_readings_corrupted_by_augmentation():
    m = _model("dvbf").train()
    b, t = 2, 4
    field = m.pre.mag_mean + m.pre.mag_std * torch.randn(b, t, S, 3)
    ok = torch.ones(b, t, S, dtype=torch.bool)
    rotation = torch.eye(3).expand(b, t, 3, 3)
    valid = torch.ones(b, t, dtype=torch.bool)
    corrupted = torch.zeros(b, t, S, dtype=torch.bool)
    corrupted[0, 1, 2] = True
    torch.manual_seed(2)
    full = m.loss(field, ok, torch.zeros(b, t, 3), rotation, valid, beta=1.0, alpha=0.0)[
        "nll_x"
    ].detach()
    torch.manual_seed(2)
    masked = m.loss(
        field, ok, torch.zeros(b, t, 3), rotation, valid, beta=1.0, alpha=0.0, corrupted=corrupted
    )["nll_x"].detach()
    assert float(masked) < float(full)  # one reading fewer in p(x | z)
