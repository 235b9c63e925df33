"""Sequence models: mixture moments, KL, member batching, causality, training signal."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from unrest.config import GPTConfig, TrainConfig
from unrest.engine.trainer import make_optimizer
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.gpt import GPT
from unrest.models.layers import MemberEmbedding, MemberLayerNorm, MemberLinear
from unrest.models.return_model import (
    ReturnModelSpec,
    ReturnTransformer,
    bound_log_var,
    gaussian_nll,
    mixture_moments,
)
from unrest.uncertainty.kl import authors_kl, gaussian_kl, kl_divergence

GPT_CFG = GPTConfig(n_layer=2, n_head=2, n_embd=16, dropout=0.0)
OBS, ACT, CTX, H = 3, 2, 5, 6


def return_spec(read_at: str = "state", k: int = 3, span_horizon: int = 0) -> ReturnModelSpec:
    return ReturnModelSpec(
        obs_dim=OBS,
        act_dim=ACT,
        context=CTX,
        read_at=read_at,  # type: ignore[arg-type]
        n_members=k,
        gpt=GPT_CFG,
        span_horizon=span_horizon,
        target_mean=0.3,
        target_std=2.0,
    )


def decision_spec(condition: str = "segmented", **kw) -> DecisionSpec:
    base = {
        "obs_dim": OBS,
        "act_dim": ACT,
        "discrete": False,
        "context": CTX,
        "condition": condition,
        "gpt": GPT_CFG,
        "horizon": H,
        "use_global_return": False,
        "return_bins": 7,
        "global_return_low": -3.0,
        "global_return_high": 3.0,
        "return_scale": 2.0,
    }
    base.update(kw)
    return DecisionSpec(**base)  # type: ignore[arg-type]


def random_inputs(b: int = 4, t: int = CTX, seed: int = 0, act_dim: int = ACT) -> dict:
    g = torch.Generator().manual_seed(seed)
    spans = torch.randint(0, H + 1, (b, t), generator=g)
    spans[:, 0] = 0
    spans[:, 1] = 3
    return {
        "states": torch.randn(b, t, OBS, generator=g),
        "actions": torch.rand(b, t, act_dim, generator=g) * 2 - 1,
        "returns": torch.randn(b, t, generator=g) * 3,
        "spans": spans,
        "global_returns": torch.randn(b, t, generator=g) * 3,
    }


def dt_forward(model: DecisionTransformer, x: dict) -> torch.Tensor:
    return model(
        x["states"],
        x["actions"],
        returns=x["returns"],
        spans=x["spans"],
        global_returns=x["global_returns"],
    )


# ---------------------------------------------------------------------------------------------
# Mixture moments and KL


def test_mixture_moments_match_sampling() -> None:
    g = torch.Generator().manual_seed(1)
    k, b, n = 4, 3, 400_000
    mean = torch.randn(k, b, generator=g, dtype=torch.float64) * 2
    var = torch.rand(k, b, generator=g, dtype=torch.float64) * 2 + 0.1
    mu, v = mixture_moments(mean, var)
    assert mu.shape == v.shape == (b,)
    comp = torch.randint(0, k, (n, b), generator=g)
    cols = torch.arange(b).expand(n, b)
    samples = mean[comp, cols] + var[comp, cols].sqrt() * torch.randn(
        n, b, generator=g, dtype=torch.float64
    )
    torch.testing.assert_close(mu, samples.mean(0), atol=0.02, rtol=0)
    torch.testing.assert_close(v, samples.var(0), atol=0, rtol=0.02)
    # and the closed form of docs/method.md §1
    torch.testing.assert_close(v, (var + mean**2).mean(0) - mu**2)
    # one member: the member itself
    mu1, v1 = mixture_moments(mean[:1], var[:1])
    torch.testing.assert_close(mu1, mean[0])
    torch.testing.assert_close(v1, var[0])


def test_mixture_moments_large_mean_no_cancellation() -> None:
    mean = torch.tensor([[1e6], [1e6 + 2.0]], dtype=torch.float32)
    var = torch.tensor([[1.0], [1.0]], dtype=torch.float32)
    _, v = mixture_moments(mean, var)
    assert v.item() == pytest.approx(2.0, rel=1e-5)


def test_gaussian_kl_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(2)
    mp, mq = torch.randn(2, 500, generator=g, dtype=torch.float64) * 3
    vp, vq = torch.rand(2, 500, generator=g, dtype=torch.float64) * 4 + 1e-3
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(mp, vp.sqrt()), torch.distributions.Normal(mq, vq.sqrt())
    )
    torch.testing.assert_close(gaussian_kl(mp, vp, mq, vq), ref)
    torch.testing.assert_close(kl_divergence("correct", mp, vp, mq, vq), ref)
    assert torch.all(gaussian_kl(mp, vp, mq, vq) >= -1e-12)
    # zero exactly when the two agree
    torch.testing.assert_close(gaussian_kl(mp, vp, mp, vp), torch.zeros_like(mp))


def test_kl_is_non_negative_on_wide_random_inputs() -> None:
    g = torch.Generator().manual_seed(3)
    m = torch.randn(2, 10_000, generator=g, dtype=torch.float64) * 100
    log_v = torch.rand(2, 10_000, generator=g, dtype=torch.float64) * 20 - 10
    kl = gaussian_kl(m[0], log_v[0].exp(), m[1], log_v[1].exp())
    assert torch.all(kl >= -1e-9)
    assert torch.isfinite(kl).all()


def test_authors_kl_is_the_documented_formula() -> None:
    g = torch.Generator().manual_seed(4)
    mp, mq = torch.randn(2, 100, generator=g, dtype=torch.float64)
    vp, vq = torch.rand(2, 100, generator=g, dtype=torch.float64) + 0.2
    expected = torch.log(vq / vp) + (vp**2 + (mp - mq) ** 2) / (2 * vq**2) - 0.5
    torch.testing.assert_close(authors_kl(mp, vp, mq, vq), expected)
    torch.testing.assert_close(kl_divergence("authors", mp, vp, mq, vq), expected)
    # variances where standard deviations belong: the correct KL evaluated at sd := var
    torch.testing.assert_close(authors_kl(mp, vp, mq, vq), gaussian_kl(mp, vp**2, mq, vq**2))
    # it differs from the correct KL
    assert not torch.allclose(authors_kl(mp, vp, mq, vq), gaussian_kl(mp, vp, mq, vq))
    with pytest.raises(ValueError):
        kl_divergence("other", mp, vp, mq, vq)  # type: ignore[arg-type]


def test_bound_log_var_and_nll() -> None:
    raw = torch.linspace(-1e4, 1e4, 2001)
    b = bound_log_var(raw, -10.0, 4.0)
    assert torch.all(b > -10.0 - 1e-5) and torch.all(b < 4.0 + 1e-5)  # a soft bound
    assert torch.all(torch.diff(b) >= 0)  # monotone
    mid = bound_log_var(torch.tensor([0.0]), -10.0, 4.0)
    assert mid.item() == pytest.approx(0.0, abs=0.05)  # near identity inside the range
    mean, log_var, y = torch.tensor([1.0]), torch.tensor([0.5]), torch.tensor([2.0])
    ref = -torch.distributions.Normal(mean, (0.5 * log_var).exp()).log_prob(y) - 0.5 * np.log(
        2 * np.pi
    )
    torch.testing.assert_close(gaussian_nll(mean, log_var, y), ref)


# ---------------------------------------------------------------------------------------------
# Member batching


def test_member_layers_against_a_loop() -> None:
    g = torch.Generator().manual_seed(5)
    lin = MemberLinear(3, 4, 5)
    with torch.no_grad():
        lin.bias.normal_(generator=g)
    x = torch.randn(3, 2, 6, 4, generator=g)
    out = lin(x)
    for k in range(3):
        torch.testing.assert_close(out[k], x[k] @ lin.weight[k] + lin.bias[k])
    shared = torch.randn(2, 6, 4, generator=g)
    out = lin(shared, shared=True)
    for k in range(3):
        torch.testing.assert_close(out[k], shared @ lin.weight[k] + lin.bias[k])
    ln = MemberLayerNorm(3, 4)
    with torch.no_grad():
        ln.weight.normal_(generator=g)
        ln.bias.normal_(generator=g)
    out = ln(x)
    for k in range(3):
        ref = torch.nn.functional.layer_norm(x[k], (4,), ln.weight[k], ln.bias[k])
        torch.testing.assert_close(out[k], ref)
    emb = MemberEmbedding(3, 7, 4)
    ids = torch.tensor([[0, 6, 2]])
    out = emb(ids)
    for k in range(3):
        torch.testing.assert_close(out[k], emb.weight[k][ids])


def _member_slice(model: torch.nn.Module, k: int, single: torch.nn.Module) -> None:
    state = {name: v[k : k + 1].clone() for name, v in model.state_dict().items()}
    single.load_state_dict(state, strict=True)


@pytest.mark.parametrize("read_at", ["state", "before_state"])
@pytest.mark.parametrize("span_horizon", [0, H])
def test_ensemble_equals_members_run_separately(read_at: str, span_horizon: int) -> None:
    torch.manual_seed(0)
    model = ReturnTransformer(return_spec(read_at, k=3, span_horizon=span_horizon)).eval()
    x = random_inputs()
    spans = x["spans"].clamp_min(1) if span_horizon else None
    mean, log_var = model(x["states"], x["actions"], spans)
    assert mean.shape == log_var.shape == (3, 4, CTX)
    for k in range(3):
        single = ReturnTransformer(return_spec(read_at, k=1, span_horizon=span_horizon)).eval()
        _member_slice(model, k, single)
        m1, lv1 = single(x["states"], x["actions"], spans)
        torch.testing.assert_close(m1[0], mean[k], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(lv1[0], log_var[k], atol=1e-5, rtol=1e-5)
    # members differ (they are initialised independently)
    assert not torch.allclose(mean[0], mean[1])


def test_members_are_independent() -> None:
    torch.manual_seed(0)
    model = ReturnTransformer(return_spec("state", k=3)).eval()
    x = random_inputs()
    with torch.no_grad():
        before = model(x["states"], x["actions"])
        for p in model.parameters():
            p[0].add_(torch.randn_like(p[0]) * 0.5)
        after = model(x["states"], x["actions"])
    for out_b, out_a in zip(before, after, strict=True):
        assert not torch.allclose(out_b[0], out_a[0])
        torch.testing.assert_close(out_b[1:], out_a[1:], atol=1e-6, rtol=1e-6)


def test_members_train_only_on_their_own_windows() -> None:
    """A member whose bootstrap weights are all zero gets no gradient."""
    torch.manual_seed(0)
    model = ReturnTransformer(return_spec("state", k=2))
    x = random_inputs()
    weights = torch.ones(2, 4, CTX)
    weights[1] = 0.0
    model.loss(x["states"], x["actions"], x["returns"], weights).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.all(p.grad[1] == 0), name
        assert p.grad[0].abs().sum() > 0 or "positions" in name, name


# ---------------------------------------------------------------------------------------------
# Causality


def _changed(x: dict, t: int, keys: tuple[str, ...]) -> dict:
    y = {k: v.clone() for k, v in x.items()}
    g = torch.Generator().manual_seed(99)
    for key in keys:
        if key == "spans":
            y[key][:, t] = (y[key][:, t] % H) + 1
        else:
            y[key][:, t] = y[key][:, t] + torch.randn(y[key][:, t].shape, generator=g) + 2.0
    return y


@pytest.mark.parametrize("read_at", ["state", "before_state"])
def test_return_model_is_causal(read_at: str) -> None:
    torch.manual_seed(0)
    model = ReturnTransformer(return_spec(read_at, k=2)).eval()
    x = random_inputs()
    base, _ = model(x["states"], x["actions"])
    for t in range(CTX):
        y = _changed(x, t, ("states", "actions"))
        out, _ = model(y["states"], y["actions"])
        torch.testing.assert_close(out[:, :, :t], base[:, :, :t], atol=1e-6, rtol=1e-6)
        if t + 1 < CTX:
            assert not torch.allclose(out[:, :, t + 1 :], base[:, :, t + 1 :])


def test_model_a_ignores_s_t_and_model_s_reads_it() -> None:
    torch.manual_seed(0)
    model_a = ReturnTransformer(return_spec("before_state", k=2)).eval()
    model_s = ReturnTransformer(return_spec("state", k=2)).eval()
    x = random_inputs()
    for t in range(CTX):
        y = _changed(x, t, ("states",))
        for model, depends in ((model_a, False), (model_s, True)):
            base, base_lv = model(x["states"], x["actions"])
            out, out_lv = model(y["states"], y["actions"])
            same_t = torch.allclose(out[:, :, t], base[:, :, t], atol=1e-6) and torch.allclose(
                out_lv[:, :, t], base_lv[:, :, t], atol=1e-6
            )
            assert same_t != depends, (model.spec.read_at, t)
        # a_t is never visible to the prediction of R_t, for either model
        z = _changed(x, t, ("actions",))
        for model in (model_a, model_s):
            base, _ = model(x["states"], x["actions"])
            out, _ = model(z["states"], z["actions"])
            torch.testing.assert_close(out[:, :, : t + 1], base[:, :, : t + 1], atol=1e-6, rtol=0)


DT_VARIANTS = {
    "segmented": {"condition": "segmented"},
    "segmented_global": {"condition": "segmented", "use_global_return": True},
    "span_as_token": {"condition": "segmented", "span_as_token": True},
    "no_span_embedding": {"condition": "segmented", "use_span_embedding": False},
    "return_to_go": {"condition": "return_to_go"},
    "none": {"condition": "none"},
    "return_to_go_no_past_actions": {"condition": "return_to_go", "past_actions": False},
    "none_no_past_actions": {"condition": "none", "past_actions": False},
    "span_as_token_no_past_actions": {
        "condition": "segmented",
        "span_as_token": True,
        "past_actions": False,
    },
    "discrete": {"condition": "segmented", "discrete": True, "use_global_return": True},
}


@pytest.mark.parametrize("variant", sorted(DT_VARIANTS))
def test_decision_model_is_causal(variant: str) -> None:
    torch.manual_seed(0)
    model = DecisionTransformer(decision_spec(**DT_VARIANTS[variant])).eval()
    x = random_inputs()
    base = dt_forward(model, x)
    assert base.shape == (4, CTX, ACT)
    keys = ("states", "actions", "returns", "spans", "global_returns")
    for t in range(CTX):
        out = dt_forward(model, _changed(x, t, keys))
        torch.testing.assert_close(out[:, :t], base[:, :t], atol=1e-6, rtol=0)
        # the action at t never sees a_t
        out = dt_forward(model, _changed(x, t, ("actions",)))
        torch.testing.assert_close(out[:, : t + 1], base[:, : t + 1], atol=1e-6, rtol=0)
        # ... but it does see s_t
        out = dt_forward(model, _changed(x, t, ("states",)))
        assert not torch.allclose(out[:, t], base[:, t], atol=1e-6)


def test_decision_model_condition_reaches_the_action() -> None:
    torch.manual_seed(0)
    x = random_inputs()
    t = 1  # spans[:, 1] == 3: a certain step
    seg = DecisionTransformer(decision_spec("segmented")).eval()
    base = dt_forward(seg, x)
    for key in ("returns", "spans"):
        out = dt_forward(seg, _changed(x, t, (key,)))
        assert not torch.allclose(out[:, t], base[:, t], atol=1e-6), key
    # at an uncertain step (span 0) the return is replaced by the dummy: it has no effect
    y = {k: v.clone() for k, v in x.items()}
    y["returns"][:, 0] += 10.0
    torch.testing.assert_close(dt_forward(seg, y), base)
    # the global return only matters with the one-hot
    out = dt_forward(seg, _changed(x, t, ("global_returns",)))
    torch.testing.assert_close(out, base)
    glob = DecisionTransformer(decision_spec("segmented", use_global_return=True)).eval()
    z = {k: v.clone() for k, v in x.items()}
    z["global_returns"][:, t] = -2.9  # bin 0
    a = dt_forward(glob, z)
    z["global_returns"][:, t] = 2.9  # bin 6
    assert not torch.allclose(a[:, t], dt_forward(glob, z)[:, t])
    # without the span embedding, only certain vs dummy is seen
    flat = DecisionTransformer(decision_spec("segmented", use_span_embedding=False)).eval()
    z = {k: v.clone() for k, v in x.items()}
    z["spans"][:, 1:] = 1
    a = dt_forward(flat, z)
    z["spans"][:, 1:] = H
    torch.testing.assert_close(dt_forward(flat, z), a)
    # BC ignores returns altogether
    bc = DecisionTransformer(decision_spec("none")).eval()
    torch.testing.assert_close(
        dt_forward(bc, _changed(x, t, ("returns", "spans"))), dt_forward(bc, x)
    )


def test_global_return_one_hot_bins() -> None:
    model = DecisionTransformer(decision_spec("segmented", use_global_return=True))
    r = torch.tensor([[-10.0, -3.0, -0.01, 0.0, 2.99, 3.0, 10.0]])
    hot = model.global_return_one_hot(r)
    assert hot.shape == (1, 7, 7)
    assert torch.all(hot.sum(-1) == 1)
    # bins of width 6 / 7 from -3: clamp below, 0, 3, 3, 6, 6 (the top edge), clamp above
    assert hot.argmax(-1).tolist() == [[0, 0, 3, 3, 6, 6, 6]]


def test_box_actions_are_squashed() -> None:
    torch.manual_seed(0)
    model = DecisionTransformer(decision_spec("none")).eval()
    with torch.no_grad():
        model.head.weight.mul_(1000)
    out = dt_forward(model, random_inputs())
    assert out.abs().max() <= 1.0
    assert out.abs().max() > 0.99


# ---------------------------------------------------------------------------------------------
# Every parameter trains


def _assert_every_parameter_moves(model: torch.nn.Module, loss_fn) -> None:
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = make_optimizer(model, TrainConfig(lr=1e-2, weight_decay=0.0))
    model.train()
    opt.zero_grad()
    loss_fn().backward()
    opt.step()
    frozen = [n for n, p in model.named_parameters() if torch.equal(p.detach(), before[n])]
    assert not frozen, f"parameters that did not change: {frozen}"


def test_return_ensemble_every_parameter_trains() -> None:
    model = ReturnTransformer(return_spec("before_state", k=3))
    x = random_inputs(b=8)
    _assert_every_parameter_moves(
        model,
        lambda: model.loss(x["states"], x["actions"], x["returns"], torch.ones(3, 8, CTX)),
    )


def test_truncated_return_model_every_parameter_trains() -> None:
    model = ReturnTransformer(return_spec("state", k=1, span_horizon=H))
    x = random_inputs(b=8)
    spans = x["spans"].clamp_min(1)
    _assert_every_parameter_moves(
        model,
        lambda: model.loss(
            x["states"], x["actions"], x["returns"], torch.ones(1, 8, CTX), spans=spans
        ),
    )
    with pytest.raises(ValueError):
        model(x["states"], x["actions"])  # spans are required


@pytest.mark.parametrize("variant", sorted(DT_VARIANTS))
def test_decision_model_every_parameter_trains(variant: str) -> None:
    spec = decision_spec(**DT_VARIANTS[variant])
    model = DecisionTransformer(spec)
    x = random_inputs(b=8)
    if spec.discrete:
        x["actions"] = torch.nn.functional.one_hot(torch.randint(0, ACT, (8, CTX)), ACT).float()
        targets = x["actions"].argmax(-1)
    else:
        targets = torch.rand(8, CTX, ACT) * 2 - 1
    _assert_every_parameter_moves(
        model, lambda: model.loss(dt_forward(model, x), targets, torch.ones(8, CTX))
    )


def test_decision_loss_masks_padding() -> None:
    model = DecisionTransformer(decision_spec("none"))
    pred = torch.zeros(2, 3, ACT)
    targets = torch.ones(2, 3, ACT)
    targets[1] = 5.0
    w = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    assert model.loss(pred, targets, w).item() == pytest.approx(1.0)
    disc = DecisionTransformer(decision_spec("none", discrete=True))
    logits = torch.tensor([[[10.0, -10.0]]])
    assert disc.loss(logits, torch.tensor([[0]]), torch.ones(1, 1)).item() < 1e-6
    assert disc.loss(logits, torch.tensor([[1]]), torch.ones(1, 1)).item() > 10


# ---------------------------------------------------------------------------------------------
# Learning tiny problems


def test_decision_model_fits_a_function_of_the_state() -> None:
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(7)
    w = torch.randn(OBS, ACT, generator=g)

    def batch(n: int, seed: int) -> tuple[dict, torch.Tensor]:
        x = random_inputs(b=n, seed=seed)
        target = torch.tanh(x["states"] @ w)
        x["actions"] = target  # the data's own actions in the history
        return x, target

    model = DecisionTransformer(decision_spec("segmented", use_global_return=True))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    train_x, train_y = batch(128, 1)
    for _ in range(200):
        loss = model.loss(dt_forward(model, train_x), train_y, torch.ones(128, CTX))
        opt.zero_grad()
        loss.backward()
        opt.step()
    test_x, test_y = batch(128, 2)
    with torch.no_grad():
        model.eval()
        mse = ((dt_forward(model, test_x) - test_y) ** 2).mean().item()
    assert mse < 0.02


def test_return_model_learns_a_state_dependent_target() -> None:
    torch.manual_seed(0)
    model = ReturnTransformer(return_spec("state", k=2))

    def batch(n: int, seed: int) -> tuple[dict, torch.Tensor]:
        x = random_inputs(b=n, seed=seed)
        g = torch.Generator().manual_seed(seed + 100)
        y = 3.0 * x["states"][..., 0] + 0.1 * torch.randn(n, CTX, generator=g)
        return x, y

    x, y = batch(128, 1)
    ones = torch.ones(2, 128, CTX)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = model.loss(x["states"], x["actions"], y, ones).item()
    for _ in range(200):
        loss = model.loss(x["states"], x["actions"], y, ones)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first - 2.0  # summed over 2 members
    tx, ty = batch(128, 2)
    with torch.no_grad():
        model.eval()
        mean, var = model.predict(tx["states"], tx["actions"])
        mu, _ = mixture_moments(mean, var)
    corr = np.corrcoef(mu.flatten().numpy(), ty.flatten().numpy())[0, 1]
    assert corr > 0.95
    # predict() undoes the target standardisation: raw units
    assert (mu - ty).abs().mean().item() < 0.5


def test_gpt_rejects_windows_longer_than_its_positions() -> None:
    gpt = GPT(GPT_CFG, 1, max_tokens=4)
    with pytest.raises(ValueError):
        gpt(torch.zeros(1, 1, 5, 16))
    model = ReturnTransformer(return_spec("state", k=1))
    x = random_inputs(t=CTX + 1)
    with pytest.raises(ValueError):
        model(x["states"], x["actions"])


def test_decision_spec_tokens_per_step() -> None:
    assert decision_spec("none").tokens_per_step == 2
    assert decision_spec("return_to_go").tokens_per_step == 3
    assert decision_spec("segmented").tokens_per_step == 3
    assert replace(decision_spec("segmented"), span_as_token=True).tokens_per_step == 4
    assert decision_spec("none", past_actions=False).tokens_per_step == 1
    assert decision_spec("return_to_go", past_actions=False).tokens_per_step == 2
    assert decision_spec("segmented", span_as_token=True, past_actions=False).tokens_per_step == 3


@pytest.mark.parametrize("condition", ["none", "return_to_go", "segmented"])
def test_a_policy_without_past_actions_never_reads_an_action(condition: str) -> None:
    """The copycat fix: no action of the window, past or present, moves a prediction, while
    the states of the window still do (the history is read)."""
    torch.manual_seed(0)
    model = DecisionTransformer(decision_spec(condition, past_actions=False)).eval()
    assert not hasattr(model, "embed_action")
    x = random_inputs()
    base = dt_forward(model, x)
    y = {k: v.clone() for k, v in x.items()}
    y["actions"] = torch.randn_like(y["actions"]) * 5
    torch.testing.assert_close(dt_forward(model, y), base, atol=0, rtol=0)
    # the last step's action depends on an earlier state
    out = dt_forward(model, _changed(x, 0, ("states",)))
    assert not torch.allclose(out[:, -1], base[:, -1], atol=1e-6)
