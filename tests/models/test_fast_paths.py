"""Fast paths that must equal the plain computation: reading one token per window, one-member
layers, and activation checkpointing of large training forwards."""

from __future__ import annotations

import pytest
import torch

import unrest.models.gpt as gpt_mod
from unrest.config import GPTConfig
from unrest.models.decision import DecisionSpec, DecisionTransformer
from unrest.models.layers import MemberLayerNorm, MemberLinear
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer


def model(read_at: str, k: int, dropout: float = 0.0) -> ReturnTransformer:
    torch.manual_seed(0)
    gpt = GPTConfig(n_layer=3, n_head=2, n_embd=16, dropout=dropout)
    spec = ReturnModelSpec(
        obs_dim=4,
        act_dim=2,
        context=6,
        read_at=read_at,
        n_members=k,
        gpt=gpt,  # type: ignore[arg-type]
        target_mean=0.3,
        target_std=2.0,
    )
    return ReturnTransformer(spec).eval()


@pytest.mark.parametrize("read_at", ["before_state", "state"])
@pytest.mark.parametrize("k", [1, 3])
def test_reading_one_step_equals_the_full_forward(read_at: str, k: int) -> None:
    m = model(read_at, k)
    states, actions = torch.randn(9, 6, 4), torch.randn(9, 6, 2)
    read = torch.tensor([0, 1, 2, 3, 4, 5, 5, 2, 0])
    with torch.no_grad():
        mean, var = m.predict(states, actions)
        got_mean, got_var = m.predict(states, actions, read=read)
    rows = torch.arange(9)
    torch.testing.assert_close(got_mean, mean[:, rows, read], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_var, var[:, rows, read], rtol=1e-5, atol=1e-6)


def test_a_span_conditioned_model_reads_one_step_as_the_full_forward() -> None:
    torch.manual_seed(0)
    spec = ReturnModelSpec(
        obs_dim=4, act_dim=2, context=6, read_at="state", n_members=1,
        gpt=GPTConfig(n_layer=2, n_head=2, n_embd=16, dropout=0.0), span_horizon=7,
    )  # fmt: skip
    m = ReturnTransformer(spec).eval()
    states, actions = torch.randn(5, 6, 4), torch.randn(5, 6, 2)
    spans = torch.randint(1, 8, (5, 6))
    read = torch.tensor([5, 0, 3, 5, 1])
    with torch.no_grad():
        mean, var = m.predict(states, actions, spans)
        got_mean, got_var = m.predict(states, actions, spans, read=read)
    rows = torch.arange(5)
    torch.testing.assert_close(got_mean, mean[:, rows, read], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_var, var[:, rows, read], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "settings",
    [
        {"condition": "segmented", "use_global_return": True},
        {"condition": "segmented", "span_as_token": True},
        {"condition": "return_to_go"},
        {"condition": "none"},
        {"condition": "none", "past_actions": False},
        {"condition": "segmented", "span_as_token": True, "past_actions": False},
    ],
)
def test_the_policy_reads_one_step_as_the_full_forward(settings: dict[str, object]) -> None:
    torch.manual_seed(0)
    gpt = GPTConfig(n_layer=2, n_head=2, n_embd=16, dropout=0.0)
    spec = DecisionSpec(obs_dim=4, act_dim=2, discrete=False, context=6, gpt=gpt, horizon=9,
                        global_return_high=5.0, **settings)  # type: ignore[arg-type]  # fmt: skip
    m = DecisionTransformer(spec).eval()
    b = 5
    inputs = {
        "states": torch.randn(b, 6, 4),
        "actions": torch.randn(b, 6, 2),
        "returns": torch.randn(b, 6),
        "spans": torch.randint(0, 10, (b, 6)),
        "global_returns": torch.rand(b, 6) * 5,
    }
    read = torch.tensor([5, 0, 2, 5, 3])
    with torch.no_grad():
        full = m(**inputs)
        got = m(**inputs, read=read)
    torch.testing.assert_close(got, full[torch.arange(b), read], rtol=1e-5, atol=1e-6)


def test_one_member_layers_equal_the_batched_form() -> None:
    torch.manual_seed(1)
    lin = MemberLinear(1, 5, 3)
    with torch.no_grad():
        lin.bias.normal_()  # type: ignore[union-attr]
    x = torch.randn(1, 4, 7, 5)
    want = torch.baddbmm(lin.bias.unsqueeze(1), x.reshape(1, -1, 5), lin.weight)  # type: ignore[union-attr]
    torch.testing.assert_close(lin(x), want.reshape(1, 4, 7, 3))
    torch.testing.assert_close(lin(x[0], shared=True), want.reshape(1, 4, 7, 3))
    ln = MemberLayerNorm(1, 5)
    with torch.no_grad():
        ln.weight.normal_()
        ln.bias.normal_()
    y = torch.nn.functional.layer_norm(x, (5,)) * ln.weight.view(1, 1, 1, 5) + ln.bias.view(
        1, 1, 1, 5
    )
    torch.testing.assert_close(ln(x), y, rtol=1e-5, atol=1e-6)


def test_activation_checkpointing_gives_the_same_gradients(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    states, actions = torch.randn(8, 6, 4), torch.randn(8, 6, 2)
    targets, weights = torch.randn(8, 6), torch.ones(3, 8, 6)
    grads = []
    for threshold in (1 << 62, 0):  # never, always
        monkeypatch.setattr(gpt_mod, "CHECKPOINT_ABOVE_BYTES", threshold)
        m = model("state", 3, dropout=0.2).train()
        torch.manual_seed(5)
        m.loss(states, actions, targets, weights).backward()
        grads.append([p.grad.clone() for p in m.parameters()])  # type: ignore[union-attr]
    for plain, recomputed in zip(*grads, strict=True):
        torch.testing.assert_close(plain, recomputed)
