"""Return transformers (docs/method.md §1) and the truncated-return predictor (docs/method.md §4).

One class serves all three. Tokens are ``[start, s_1, a_1, s_2, a_2, ..., s_T]``; the
learned start token stands in for the empty history at t = 1. A return transformer reads R_t
either

* at the token *before* s_t (the start token or a_{t-1}): model A, p(R_t | tau_<t), or
* at s_t itself: model S, p(R_t | tau_<t, s_t).

Both are ensembles of K members run in one batched pass (``unrest.models.layers``). The
truncated-return predictor is a K = 1 model S whose head also takes an embedding of the
return span h in 1..H and predicts the next-h-step return.

Targets are standardised with the dataset's mean / std of the target (kept in the spec); the
KL between two Gaussians is invariant to applying the same affine map to both, so u_t does not
depend on that choice.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from unrest.config import GPTConfig
from unrest.models.gpt import GPT
from unrest.models.layers import MemberEmbedding, MemberLinear

ReadAt = Literal["before_state", "state"]


@dataclass(frozen=True)
class ReturnModelSpec:
    """What a checkpoint needs to rebuild a return model (stored as its JSON config)."""

    obs_dim: int
    act_dim: int  # model width of an action (one-hot width for discrete actions)
    context: int  # timesteps per window
    read_at: ReadAt
    n_members: int
    gpt: GPTConfig
    min_log_var: float = -10.0
    max_log_var: float = 4.0
    span_horizon: int = 0  # H of a span-conditioned (truncated-return) model; 0: not conditioned
    target_mean: float = 0.0  # standardisation of the return target
    target_std: float = 1.0


def bound_log_var(raw: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """Soft-clamp a log-variance into (low, high), so the NLL cannot run off to -inf."""
    upper = high - F.softplus(high - raw)
    return low + F.softplus(upper - low)


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-element negative log-likelihood, constant dropped."""
    return 0.5 * (log_var + (target - mean) ** 2 * torch.exp(-log_var))


class ReturnTransformer(nn.Module):
    def __init__(self, spec: ReturnModelSpec) -> None:
        super().__init__()
        self.spec = spec
        k, d = spec.n_members, spec.gpt.n_embd
        self.embed_state = MemberLinear(k, spec.obs_dim, d)
        self.embed_action = MemberLinear(k, spec.act_dim, d)
        self.start = nn.Parameter(torch.randn(k, 1, 1, d) * 0.02)
        self.gpt = GPT(spec.gpt, k, max_tokens=2 * spec.context)
        head_in = d
        if spec.span_horizon > 0:
            self.embed_span = MemberEmbedding(k, spec.span_horizon + 1, d)
            head_in += d
        self.head = MemberLinear(k, head_in, 2)

    def forward(
        self,
        states: torch.Tensor,  # [B, T, obs_dim], normalised
        actions: torch.Tensor,  # [B, T, act_dim]
        spans: torch.Tensor | None = None,  # [B, T] int64 in 1..H, span-conditioned models only
        read: torch.Tensor | None = None,  # [B] int64: predict only at this step of each window
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardised (mean, log_var), each ``[K, B, T]`` (every step), or ``[K, B]`` at step
        ``read`` of each window: the same numbers as indexing the full output, at less cost
        (the tokens after the read one are dropped, causal attention cannot see them, and the
        last block runs only the read token)."""
        b, t, _ = states.shape
        k = self.spec.n_members
        xs = self.embed_state(states, shared=True)  # [K, B, T, d]
        xa = self.embed_action(actions, shared=True)  # [K, B, T, d]
        pairs = torch.stack([xs, xa], dim=3).reshape(k, b, 2 * t, -1)[:, :, :-1]  # drop a_T
        tokens = torch.cat([self.start.expand(k, b, 1, -1), pairs], dim=2)  # [K, B, 2T, d]
        # s_t sits at token 2t + 1 (0-based t); the token before it (start or a_{t-1}) at 2t.
        first = 0 if self.spec.read_at == "before_state" else 1
        if read is None:
            feats = self.gpt(tokens)[:, :, first::2]  # [K, B, T, d]
        else:
            feats = self.gpt(tokens, read=2 * read + first)  # [K, B, d]
            spans = None if spans is None else spans[torch.arange(b), read]  # [B]
        if self.spec.span_horizon > 0:
            if spans is None:
                raise ValueError("a span-conditioned return model needs spans")
            feats = torch.cat([feats, self.embed_span(spans)], dim=-1)
        raw = self.head(feats)  # [K, B, (T,) 2]
        mean = raw[..., 0]
        log_var = bound_log_var(raw[..., 1], self.spec.min_log_var, self.spec.max_log_var)
        return mean, log_var

    def loss(
        self,
        states: torch.Tensor,  # [B, T, obs_dim]
        actions: torch.Tensor,  # [B, T, act_dim]
        targets: torch.Tensor,  # [B, T] raw returns
        weights: torch.Tensor,  # [K, B, T] padding mask x per-member bootstrap mask
        spans: torch.Tensor | None = None,  # [B, T]
        total: torch.Tensor | None = None,  # [K] what each mean divides by; default weights'
    ) -> torch.Tensor:
        """Sum over members of each member's mean NLL on its own windows. A data-parallel
        shard passes its whole batch's ``total`` weights, so that the shards' losses add up to
        the batch's."""
        mean, log_var = self(states, actions, spans)
        z = (targets - self.spec.target_mean) / self.spec.target_std
        nll = gaussian_nll(mean, log_var, z.unsqueeze(0))
        total = weights.sum(dim=(1, 2)) if total is None else total
        per_member = (nll * weights).sum(dim=(1, 2)) / total.clamp_min(1.0)
        return per_member.sum()

    def predict(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        spans: torch.Tensor | None = None,
        read: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-member (mean, var) in raw return units, each ``[K, B, T]`` (or ``[K, B]`` at
        step ``read``, as ``forward``)."""
        mean, log_var = self(states, actions, spans, read)
        std = self.spec.target_std
        return mean * std + self.spec.target_mean, torch.exp(log_var) * std**2


def mixture_moments(mean: torch.Tensor, var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Moment-match an equal-weight mixture of K Gaussians (axis 0) to one Gaussian.

    mu = mean_k mu_k;  var = mean_k (var_k + mu_k^2) - mu^2.
    """
    mu = mean.mean(dim=0)
    # The same quantity written as mean variance + spread of the means: no cancellation when
    # |mu| is large against the variances.
    return mu, var.mean(dim=0) + ((mean - mu) ** 2).mean(dim=0)
