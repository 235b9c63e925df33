"""The UNREST decision transformer (docs/method.md §3), and DT and BC on the same trunk.

Tokens per timestep, by ``condition``:

* ``segmented`` (UNREST): ``(x_R, x_s, x_a)`` with ``x_R = f_R(z_t) + f_h(h_t)`` in certain
  parts and the dummy ``f_h(0)`` in uncertain ones, where ``z_t`` is R^h_t standardised by the
  mean and std of the training's R^h at the same span h (``span_return_mean/std``); with
  ``span_as_token`` the span gets its own token, ``(f_h(h_t), f_R(z_t), x_s, x_a)``; without
  the span embedding, ``f_h`` shrinks to two entries (certain / dummy).
* ``return_to_go`` (DT): ``(f_R(R_t / return_scale), x_s, x_a)`` with the global return-to-go.

Why R^h gets its own statistics per span (deviation from one shared ``return_scale``, which
our first version used for both conditions): a span holds at most H rewards, so divided by
a typical episode return it enters as ~0.07 and its variation at a given h as ~0.02, against
~0.4 for DT's R_t; the policy then ignores it or reads it as a step function of h. The
authors z-score R^h over their training windows; per span length goes one step further,
because R^h's mean grows with h, so a pooled z-score still leaves the part that ranks actions
at a given h small next to the part between spans that f_h already carries.
* ``none`` (BC): ``(x_s, x_a)``.

With ``past_actions`` off, every condition drops ``x_a`` from its timesteps: the policy reads
a history of returns and states only. It is the copycat fix of Wen et al. 2020
(https://arxiv.org/abs/2010.14876) in its simplest form, leaving out the input that predicts
the next action without explaining it (issue 24's remedy 3; results/history). Ours.

The action is read at the token of s_t. UNREST optionally concatenates a one-hot of the
global return R_t (50 uniform bins over the data's range) before the head (LayerNorm +
Linear); Box actions are squashed with tanh into the [-1, 1] the data was scaled to, discrete
actions come out as logits. Loss: MSE on Box actions (the paper keeps only the Gaussian's
mean, App. E.1), cross-entropy on discrete ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from unrest.config import GPTConfig
from unrest.models.gpt import GPT, interleave
from unrest.models.layers import MemberEmbedding, MemberLinear, RowInvariantLinear

Condition = Literal["segmented", "return_to_go", "none"]


@dataclass(frozen=True)
class DecisionSpec:
    """What a checkpoint needs to rebuild a decision model (stored as its JSON config)."""

    obs_dim: int
    act_dim: int  # model width of an action (one-hot width for discrete actions)
    discrete: bool
    context: int
    condition: Condition
    gpt: GPTConfig
    horizon: int = 100  # H, largest return span
    use_span_embedding: bool = True
    span_as_token: bool = False
    use_global_return: bool = False
    return_bins: int = 50
    global_return_low: float = 0.0  # range of the global-return one-hot, raw units
    global_return_high: float = 1.0
    return_scale: float = 1.0  # DT's R_t (and R^h without span statistics) is divided by this
    # Per span h in 0..H: mean and std of the training's R^h at that span (empty: return_scale).
    span_return_mean: tuple[float, ...] = ()
    span_return_std: tuple[float, ...] = ()
    dummy_trained: bool = True  # training held dummy tokens (uncertain parts); else never feed one
    reset_span: int = 0  # the span a tenth of the training's certain chunks reach (0: unknown)
    past_actions: bool = True  # x_a tokens in the window (off: states and returns only)

    @property
    def tokens_per_step(self) -> int:
        condition_tokens = {"none": 0, "return_to_go": 1, "segmented": 1 + self.span_as_token}
        return condition_tokens[self.condition] + 1 + self.past_actions


class DecisionTransformer(nn.Module):
    span_mean: torch.Tensor  # [H + 1] buffers, present when the spec has span statistics
    span_std: torch.Tensor

    def __init__(self, spec: DecisionSpec) -> None:
        super().__init__()
        self.spec = spec
        d = spec.gpt.n_embd
        self.embed_state = MemberLinear(1, spec.obs_dim, d)
        if spec.past_actions:
            self.embed_action = MemberLinear(1, spec.act_dim, d)
        if spec.condition != "none":
            self.embed_return = MemberLinear(1, 1, d)
        if spec.condition == "segmented":
            n_span_ids = spec.horizon + 1 if spec.use_span_embedding else 2
            self.embed_span = MemberEmbedding(1, n_span_ids, d)
        if spec.span_return_mean:
            if not len(spec.span_return_mean) == len(spec.span_return_std) == spec.horizon + 1:
                raise ValueError("span return statistics need one entry per span 0..H")
            mean = torch.tensor(spec.span_return_mean, dtype=torch.float32)
            std = torch.tensor(spec.span_return_std, dtype=torch.float32)
            # Data, not weights: rebuilt from the spec, so checkpoints keep their tensors.
            self.register_buffer("span_mean", mean, persistent=False)
            self.register_buffer("span_std", std, persistent=False)
        self.gpt = GPT(spec.gpt, 1, max_tokens=spec.tokens_per_step * spec.context)
        head_in = d + (spec.return_bins if spec.use_global_return else 0)
        self.head_norm = nn.LayerNorm(head_in)
        self.head = RowInvariantLinear(head_in, spec.act_dim)

    def global_return_one_hot(self, global_returns: torch.Tensor) -> torch.Tensor:
        """[B, T] raw global returns -> [B, T, return_bins] one-hot of its uniform bin."""
        s = self.spec
        width = max(s.global_return_high - s.global_return_low, 1e-8)
        bins = ((global_returns - s.global_return_low) / width * s.return_bins).floor()
        bins = bins.clamp(0, s.return_bins - 1).long()
        return F.one_hot(bins, s.return_bins).to(global_returns.dtype)

    def normalize_condition(
        self,
        returns: torch.Tensor,  # [B, T] raw R^h_t or R_t
        spans: torch.Tensor | None,  # [B, T] int64 h_t (segmented)
    ) -> torch.Tensor:
        """The number the return embedding reads: R^h standardised per span, R_t scaled."""
        if self.spec.condition == "segmented" and self.spec.span_return_mean:
            assert spans is not None
            return (returns - self.span_mean[spans]) / self.span_std[spans]
        return returns / self.spec.return_scale

    def forward(
        self,
        states: torch.Tensor,  # [B, T, obs_dim], normalised
        actions: torch.Tensor,  # [B, T, act_dim] (Box in [-1, 1], discrete one-hot)
        returns: torch.Tensor | None = None,  # [B, T] raw R^h_t (segmented) or R_t (DT)
        spans: torch.Tensor | None = None,  # [B, T] int64 h_t, 0 = dummy (segmented only)
        global_returns: torch.Tensor | None = None,  # [B, T] raw R_t (global-return one-hot)
        read: torch.Tensor | None = None,  # [B] int64: predict only at this step of each window
    ) -> torch.Tensor:
        """Action predictions ``[B, T, act_dim]`` (tanh-squashed, or logits if discrete), or
        ``[B, act_dim]`` at step ``read`` of each window (the planner's case: the same numbers
        as indexing the full output, without the last block's work on the other tokens)."""
        s = self.spec
        xs = self.embed_state(states, shared=True)  # [1, B, T, d]
        streams: list[torch.Tensor] = []
        if s.condition != "none":
            if returns is None:
                raise ValueError(f"condition {s.condition!r} needs returns")
            if s.condition == "segmented" and spans is None:
                raise ValueError("the segmented condition needs spans")
            xr = self.embed_return(
                self.normalize_condition(returns, spans).unsqueeze(-1), shared=True
            )
            if s.condition == "segmented":
                assert spans is not None
                certain = (spans > 0).unsqueeze(-1).to(xr.dtype)
                span_ids = spans if s.use_span_embedding else (spans > 0).long()
                xh = self.embed_span(span_ids)
                streams += [xh, xr * certain] if s.span_as_token else [xr * certain + xh]
            else:
                streams.append(xr)
        streams.append(xs)
        slot = len(streams) - 1  # the token of s_t within a timestep's n tokens
        if s.past_actions:
            streams.append(self.embed_action(actions, shared=True))
        n = len(streams)
        tokens = interleave(*streams)
        if s.past_actions:
            tokens = tokens[:, :, :-1]  # a_T is never needed to predict a_T
        if read is None:
            feats = self.gpt(tokens)[0][:, slot::n]  # [B, T, d]
        else:
            feats = self.gpt(tokens, read=n * read + slot)[0]  # [B, d]
        if s.use_global_return:
            if global_returns is None:
                raise ValueError("the global-return embedding needs global_returns")
            if read is not None:
                global_returns = global_returns[torch.arange(len(read)), read]  # [B]
            feats = torch.cat([feats, self.global_return_one_hot(global_returns)], dim=-1)
        logits = self.head(self.head_norm(feats))
        return logits if s.discrete else torch.tanh(logits)

    def loss(
        self,
        predictions: torch.Tensor,  # [B, T, act_dim]
        targets: torch.Tensor,  # [B, T, act_dim] in [-1, 1], or [B, T] int64 if discrete
        weights: torch.Tensor,  # [B, T] padding mask, times optional per-step weights
        total: torch.Tensor | None = None,  # the weight the mean divides by; default weights'
    ) -> torch.Tensor:
        """The weighted mean loss. A data-parallel shard passes its whole batch's ``total``
        weight, so that the shards' losses add up to the batch's."""
        if self.spec.discrete:
            per_step = F.cross_entropy(
                predictions.flatten(0, 1), targets.flatten(), reduction="none"
            ).view_as(weights)
        else:
            per_step = ((predictions - targets) ** 2).mean(dim=-1)
        total = weights.sum() if total is None else total
        return (per_step * weights).sum() / total.clamp_min(1.0)
