"""TT: the Trajectory Transformer (Janner, Li & Levine, NeurIPS 2021).

Paper: "Offline Reinforcement Learning as One Big Sequence Modeling Problem",
https://arxiv.org/abs/2106.02039; public code: github.com/jannerm/trajectory-transformer.

TT models whole trajectories as one token sequence and plans with beam search:

1. Discretisation: every dimension of the observation, of the action, the reward and the
   value-to-go is cut into ``n_bins`` bins of equal data mass (quantiles, the code's
   ``QuantileDiscretizer``) or equal width (``uniform``); a transition becomes
   ``obs_dim + act_dim + 2`` tokens, each dimension with a vocabulary of its own.
2. A GPT over windows of ``context`` transitions, trained by next-token cross-entropy, action
   tokens weighted ``action_weight`` (the code's 5), reward and value tokens by their weights.
   The value tokens are predicted but never attended to (the code masks them as keys).
3. Planning (the code's ``beam_plan``), afresh at every env step from the last
   ``context_transitions`` transitions and the current observation: for ``horizon`` steps,
   each of the ``beam`` kept sequences is extended ``expand`` times by sampled action tokens,
   the reward and the value-to-go are read as the expectations of their predicted bins, a
   candidate is scored by its discounted predicted rewards plus the discounted value after
   its last step, the ``beam`` best are kept and their next observation is the most likely
   one. The first action of the best sequence is executed.

Deviations from the paper and its public code (for a small, CPU-sized implementation):

* The trunk is the project's GPT (``unrest.models.gpt``: pre-LayerNorm, learned absolute
  positions over the window), not the code's minGPT; one linear head per dimension of the
  transition on the token before it, as the code's ``EinLinear``.
* Values: the discounted return-to-go after the step's reward, ``V_t = sum_k>t g^(k-t-1) r_k``,
  cut at the episode's end; no termination penalty (the code subtracts 100 from the reward
  of terminal steps of the locomotion tasks); observations are discretised after the
  project's normalisation, Box actions in the data's [-1, 1] scale.
* Discrete actions (not in the paper, continuous control only): one action token whose bin is
  the action itself, so ``n_bins`` must be at least the number of actions; bins beyond it are
  masked out when sampling.
* Windows start at every step with equal probability and are masked past the episode's end
  (the code pads in the same way); the loss is the mask-weighted mean.
* Sampling at test time: the action tokens by inverse-CDF draws of uniforms from each
  episode's own seed, restricted to the smallest set of bins of mass ``action_top_p`` (the
  code's ``cdf_act``: 0.6); the reward, value and observation tokens are the most likely bin
  (the code's ``k_rew = k_obs = 1``), their scores the expected bin centre (``percentile =
  "mean"``). During the search the sequence is cropped by whole transitions from the front
  only where it outgrows the GPT's window (the code crops it to ``max_context_transitions``).
* The previous transition's reward token is replaced with the reward the env returned; its
  value token is the one the plan predicted (the code writes a placeholder, 1e6, there). No
  token attends to a value token, in training or planning, as in the code's attention mask
  (``TrajectoryModel.value_keys``), so neither choice reaches a prediction.
* Defaults sized for CPU (``TtConfig``): beam 8 and horizon 3, against the code's locomotion
  planning (horizon 15, beam 128, expand 2, from its ``config/offline.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from unrest.baselines.common import check_action_spec, read_fitted
from unrest.config import TtConfig, to_dict
from unrest.data.episode import ActionSpec, EpisodeDataset, NormStats
from unrest.data.windows import PackedDataset, unscale_actions
from unrest.engine.checkpoint import load_weights, save_model
from unrest.engine.inference import inference
from unrest.engine.trainer import LossFn, clear_checkpoints, train
from unrest.models.gpt import GPT

NAME = "tt"
"""The model's file name in its stage directory (``RUN/tt/tt.{safetensors,json}``)."""


# ---------------------------------------------------------------------------------------------
# Discretisation


def bin_edges(values: np.ndarray, n_bins: int, kind: str) -> np.ndarray:
    """values [M, D] -> edges [D, n_bins + 1] per dimension: quantiles (equal mass) or uniform
    (equal width) over the data's range."""
    if kind == "quantile":
        edges = np.quantile(values, np.linspace(0.0, 1.0, n_bins + 1), axis=0).T
    else:
        low, high = values.min(0), values.max(0)
        edges = low[:, None] + (high - low)[:, None] * np.linspace(0.0, 1.0, n_bins + 1)
    return np.ascontiguousarray(edges, dtype=np.float32)


def encode(edges: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """edges [D, n + 1], x [..., D] -> bins [..., D] int64: bin b holds edges[b] <= x <
    edges[b + 1] (the last also its upper edge; values outside go to the end bins)."""
    inner = edges[:, 1:-1].contiguous()  # [D, n - 1]
    flat = x.reshape(-1, x.shape[-1]).T.contiguous()  # [D, M]
    return torch.searchsorted(inner, flat, right=True).T.reshape(x.shape)


def centres(edges: torch.Tensor) -> torch.Tensor:
    """edges [D, n + 1] -> bin centres [D, n]."""
    return (edges[:, :-1] + edges[:, 1:]) / 2


def decode(edges: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """edges [D, n + 1], bins [..., D] int64 -> [..., D] the bins' centres."""
    c = centres(edges)  # [D, n]
    flat = bins.reshape(-1, bins.shape[-1]).T  # [D, M]
    return c.gather(1, flat).T.reshape(bins.shape)


# ---------------------------------------------------------------------------------------------
# The model


class TrajectoryModel(nn.Module):
    """A GPT over transitions of ``width`` tokens (obs, action, reward, value), each dimension
    with its own vocabulary of ``n_bins`` tokens and its own output head."""

    edges: torch.Tensor  # [W, n_bins + 1] the discretiser (saved with the weights)
    valid: torch.Tensor  # [W, n_bins] bool: the bins a dimension may take

    def __init__(self, obs_dim: int, spec: ActionSpec, config: TtConfig) -> None:
        super().__init__()
        n, d = config.n_bins, config.gpt.n_embd
        if spec.is_discrete and spec.n > n:
            raise ValueError(f"TT needs n_bins >= the {spec.n} discrete actions, not {n}")
        self.config, self.spec, self.obs_dim = config, spec, obs_dim
        self.act_dim = spec.dim  # one token per action dimension (discrete: one)
        self.width = obs_dim + self.act_dim + 2
        self.register_buffer("edges", torch.zeros(self.width, n + 1))
        valid = torch.ones(self.width, n, dtype=torch.bool)
        if spec.is_discrete:
            valid[obs_dim, spec.n :] = False
        self.register_buffer("valid", valid, persistent=False)
        self.embed = nn.Embedding(self.width * n, d)  # dimension c's bin b is c * n + b
        self.gpt = GPT(config.gpt, 1, max_tokens=self.width * config.context)
        self.head_weight = nn.Parameter(torch.randn(self.width, d, n) * 0.02)
        self.head_bias = nn.Parameter(torch.zeros(self.width, n))

    @property
    def max_tokens(self) -> int:
        return self.width * self.config.context

    def embed_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, L] bins, the window starting at a transition -> [1, B, L, d]."""
        column = torch.arange(tokens.shape[1], device=tokens.device) % self.width  # [L]
        return self.embed(tokens + column * self.config.n_bins)[None]

    def value_keys(self, length: int, device: torch.device) -> torch.Tensor:
        """[L] bool: the value-to-go tokens of a sequence that starts at a transition, which no
        token attends to (the code's ``mask previous value estimates``): a past transition's
        value is its episode's future return, hindsight that a plan cannot have at test time.
        Read, it would let the model copy the data's outcomes into its own predictions."""
        return torch.arange(length, device=device) % self.width == self.width - 1

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, L] -> logits [B, L, n_bins] of the token after each one."""
        blocked = self.value_keys(tokens.shape[1], tokens.device)
        h = self.gpt(self.embed_tokens(tokens), blocked=blocked)[0]  # [B, L, d]
        nxt = (torch.arange(tokens.shape[1], device=tokens.device) + 1) % self.width  # [L]
        return torch.einsum("bld,ldn->bln", h, self.head_weight[nxt]) + self.head_bias[nxt]

    def next_logits(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, L] -> logits [B, n_bins] of token L (only the last position's work in
        the last block); impossible bins (discrete actions beyond n) at -inf."""
        length = tokens.shape[1]
        read = torch.full((len(tokens),), length - 1, device=tokens.device)
        blocked = self.value_keys(length, tokens.device)
        h = self.gpt(self.embed_tokens(tokens), read=read, blocked=blocked)[0]  # [B, d]
        c = length % self.width
        logits = h @ self.head_weight[c] + self.head_bias[c]
        return logits.masked_fill(~self.valid[c], float("-inf"))

    def column_weights(self) -> torch.Tensor:
        """[W]: each dimension's weight in the loss."""
        cfg, o, a = self.config, self.obs_dim, self.act_dim
        w = torch.ones(self.width)
        w[o : o + a] = cfg.action_weight
        w[o + a], w[o + a + 1] = cfg.reward_weight, cfg.value_weight
        return w


# ---------------------------------------------------------------------------------------------
# Data: every step's transition as tokens, and windows of them


def transition_table(packed: PackedDataset, spec: ActionSpec, discount: float) -> np.ndarray:
    """[N, W] float32 per step: normalised obs, action ([-1, 1] Box or the discrete index),
    raw reward and the discounted value after it, V_t = G_{t+1} (0 at the episode's end)."""
    g = packed.returns(discount)  # [N] G_t
    t = np.arange(packed.n_steps)
    after = np.where(t + 1 < packed.episode_end, np.roll(g, -1), 0.0)
    actions = packed.action_targets.reshape(packed.n_steps, -1).astype(np.float32)
    columns = [packed.states, actions, packed.rewards[:, None], after[:, None]]
    return np.concatenate(columns, axis=1).astype(np.float32)


def fit_edges(table: np.ndarray, obs_dim: int, spec: ActionSpec, config: TtConfig) -> np.ndarray:
    """[W, n_bins + 1]: quantile / uniform edges; a discrete action's bin is its index."""
    edges = bin_edges(table.astype(np.float64), config.n_bins, config.discretizer)
    if spec.is_discrete:
        edges[obs_dim] = np.arange(config.n_bins + 1, dtype=np.float32) - 0.5
    return edges


class WindowSampler:
    """Windows of ``context`` transitions, starting at uniform steps, masked past the end."""

    def __init__(self, tokens: torch.Tensor, packed: PackedDataset, context: int) -> None:
        self.tokens, self.context = tokens, context  # [N, W] int64
        self.end = torch.from_numpy(packed.episode_end).to(tokens.device)

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> tokens [B, T * W] and the mask [B, T * W] of the steps inside the episode."""
        start = torch.from_numpy(rng.integers(0, len(self.tokens), size=batch))
        start = start.to(self.tokens.device)
        steps = start[:, None] + torch.arange(self.context, device=start.device)  # [B, T]
        end = self.end[start][:, None]
        inside = steps < end
        rows = self.tokens[torch.minimum(steps, end - 1)]  # [B, T, W]
        mask = inside[..., None].expand_as(rows).float()
        return rows.flatten(1), mask.flatten(1)


def build_tt(
    dataset: EpisodeDataset, packed: PackedDataset, config: TtConfig, device: torch.device,
    seed: int = 0,
) -> tuple[TrajectoryModel, WindowSampler, LossFn]:  # fmt: skip
    """The model (initialised from ``seed``, its discretiser fitted to the data), its window
    sampler and its per-step loss."""
    torch.manual_seed(seed)
    spec = dataset.action_spec
    model = TrajectoryModel(dataset.obs_dim, spec, config).to(device)
    table = transition_table(packed, spec, config.discount)
    model.edges.copy_(torch.from_numpy(fit_edges(table, dataset.obs_dim, spec, config)))
    tokens = encode(model.edges, torch.from_numpy(table).to(device))  # [N, W]
    sampler = WindowSampler(tokens, packed, config.context)
    weights = model.column_weights().to(device).repeat(config.context)[1:]  # [T * W - 1]

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        seq, mask = sampler.sample(rng, config.train.batch_size)
        logits = model(seq[:, :-1])  # [B, L, n]
        ce = F.cross_entropy(logits.flatten(0, 1), seq[:, 1:].flatten(), reduction="none")
        m = mask[:, 1:]
        return (ce.view_as(m) * m * weights).sum() / m.sum().clamp_min(1.0)

    return model, sampler, loss_fn


def fit_tt(
    dataset: EpisodeDataset, packed: PackedDataset, config: TtConfig, out_dir: Path, *,
    seed: int, device: torch.device, progress: bool,
) -> dict[str, Any]:  # fmt: skip
    """Train the GPT (resumable), save ``out_dir/tt.{safetensors,json}``; return a summary."""
    model, _, loss_fn = build_tt(dataset, packed, config, device, seed)
    result = train(model, loss_fn, config.train, n_samples=packed.n_steps, work_dir=out_dir,
                   name=NAME, seed=seed, progress=progress)  # fmt: skip
    spec = {"obs_dim": dataset.obs_dim, "action_spec": dataset.action_spec.to_json()}
    extra = {"config": to_dict(config), "norm": packed.norm.to_json(), "seed": seed}
    save_model(out_dir, NAME, model, spec, extra)
    clear_checkpoints(out_dir, NAME)
    return {"steps": result.steps, "final_loss": result.final_loss,
            "resumed_from": result.resumed_from, "seconds": result.seconds}  # fmt: skip


def load_tt(directory: Path, device: torch.device) -> tuple[TrajectoryModel, dict[str, Any]]:
    """The model ``fit_tt`` saved in ``directory`` and its JSON document."""
    f = read_fitted(directory, NAME, TtConfig)
    model = TrajectoryModel(f.obs_dim, f.action_spec, f.config).to(device)
    load_weights(directory, NAME, model, device)
    return model, f.doc


# ---------------------------------------------------------------------------------------------
# Beam search


def sample_bins(logits: torch.Tensor, uniforms: torch.Tensor, top_p: float) -> torch.Tensor:
    """logits [M, n], uniforms [M] in [0, 1) -> bins [M]: an inverse-CDF draw from the
    smallest set of most likely bins whose mass reaches ``top_p`` (1: the whole distribution)."""
    probs, order = logits.softmax(-1).sort(-1, descending=True)  # [M, n]
    keep = (probs.cumsum(-1) - probs) < top_p  # the first bin always stays
    probs = probs * keep
    cdf = probs.cumsum(-1) / probs.sum(-1, keepdim=True)
    pick = torch.searchsorted(cdf, uniforms[:, None].contiguous()).clamp_max(cdf.shape[1] - 1)
    return order.gather(1, pick)[:, 0]


def beam_search(
    next_logits: Callable[[torch.Tensor], torch.Tensor],
    prefix: torch.Tensor,
    uniforms: torch.Tensor,
    *,
    obs_dim: int,
    act_dim: int,
    reward_centres: torch.Tensor,
    value_centres: torch.Tensor,
    beam: int,
    discount: float,
    top_p: float,
    max_tokens: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Plan from ``prefix`` [R, L0] (whole transitions, then the current observation's tokens).

    ``next_logits``: tokens [M, L] -> logits [M, n] of token L. ``uniforms`` [R, H, beam *
    expand, act_dim] drive the action draws (H the horizon). Reward and value centres [n].
    Returns the best candidate's first transition after the prefix, tokens [R, act_dim + 2]
    (actions, reward, value), and its score [R] (discounted rewards + discounted final value).
    """
    r, length0 = prefix.shape
    width = obs_dim + act_dim + 2
    horizon, candidates = uniforms.shape[1], uniforms.shape[2]
    seq = prefix[:, None]  # [R, M, L], M = 1 kept sequence
    cum = torch.zeros(r, 1, device=prefix.device)  # discounted predicted rewards so far
    score = cum

    def step(seq: torch.Tensor) -> torch.Tensor:  # [R, M, L] -> logits [R, M, n]
        x = seq.flatten(0, 1)
        over = x.shape[1] - max_tokens
        if over > 0:  # crop by whole transitions, so the columns stay aligned
            x = x[:, -(-over // width) * width :]
        return next_logits(x).view(*seq.shape[:2], -1)

    def append(seq: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
        return torch.cat([seq, bins[..., None]], -1)

    for h in range(horizon):
        repeat = candidates // seq.shape[1]
        seq, cum = seq.repeat_interleave(repeat, 1), cum.repeat_interleave(repeat, 1)
        for a in range(act_dim):
            logits = step(seq).flatten(0, 1)
            draws = sample_bins(logits, uniforms[:, h, :, a].flatten(), top_p)
            seq = append(seq, draws.view(r, candidates))
        expected = []
        for centre in (reward_centres, value_centres):
            logits = step(seq)  # [R, C, n]
            expected.append(logits.softmax(-1) @ centre)  # [R, C]
            seq = append(seq, logits.argmax(-1))
        cum = cum + discount**h * expected[0]
        score = cum + discount ** (h + 1) * expected[1]  # [R, C]
        if seq.shape[1] > beam:
            top = score.topk(beam, dim=1).indices  # [R, beam]
            seq = seq.gather(1, top[..., None].expand(-1, -1, seq.shape[2]))
            cum, score = cum.gather(1, top), score.gather(1, top)
        if h < horizon - 1:
            for _ in range(obs_dim):
                seq = append(seq, step(seq).argmax(-1))
    best = score.argmax(1)  # [R]
    rows = torch.arange(r, device=prefix.device)
    return seq[rows, best, length0 : length0 + act_dim + 2], score[rows, best]


# ---------------------------------------------------------------------------------------------
# The test-time policy


class TtPolicy:
    """A fitted TT as a ``BatchPolicy`` for N environments: every step, each row plans by beam
    search from its last ``context_transitions`` transitions and executes the first action.
    Each row's draws come from its episode's seed. ``info["value"]``: the plan's score."""

    def __init__(
        self, model: TrajectoryModel, norm: NormStats, action_spec: ActionSpec, n_envs: int,
        device: torch.device, beam: int | None = None, horizon: int | None = None,
        expand: int | None = None, context_transitions: int | None = None,
    ) -> None:  # fmt: skip
        cfg = model.config
        self.model, self.norm, self.spec, self.n = model.eval(), norm, action_spec, n_envs
        self.device = device
        self.beam, self.horizon = beam or cfg.beam, horizon or cfg.horizon
        self.expand = expand or cfg.expand
        self.context_transitions = (
            cfg.context_transitions if context_transitions is None else context_transitions
        )
        self.rngs = [np.random.default_rng(row) for row in range(n_envs)]
        self.history: list[torch.Tensor] = [self._empty() for _ in range(n_envs)]
        self.info: dict[str, np.ndarray] = {}

    def _empty(self) -> torch.Tensor:
        return torch.zeros(0, dtype=torch.long, device=self.device)

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        rows = np.arange(self.n) if rows is None else np.asarray(rows)
        seeds = rows if seeds is None else np.asarray(seeds)
        for row, seed in zip(rows, seeds, strict=True):
            self.rngs[int(row)] = np.random.default_rng(int(seed))
            self.history[int(row)] = self._empty()

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """observations [N, obs_dim], rewards [N] (each row's last reward) -> [N, act_dim]
        floats in the env's bounds, or [N] int64."""
        m, o = self.model, self.model.obs_dim
        a, width = m.act_dim, m.width
        obs = np.asarray(observations, dtype=np.float32).reshape(self.n, -1)
        states = torch.from_numpy(self.norm.normalize(obs)).to(self.device)
        obs_bins = encode(m.edges[:o], states)  # [N, obs_dim]
        reward = torch.as_tensor(np.asarray(rewards, np.float32), device=self.device)
        reward_bins = encode(m.edges[o + a : o + a + 1], reward[:, None])[:, 0]  # [N]
        keep = self.context_transitions * width
        prefixes = []
        for row in range(self.n):
            past = self.history[row].clone()
            if len(past):  # the reward the env returned for the last action
                past[-2] = reward_bins[row]
            prefixes.append(torch.cat([past[max(len(past) - keep, 0) :], obs_bins[row]]))
        uniforms = np.stack(
            [rng.random((self.horizon, self.beam * self.expand, a)) for rng in self.rngs]
        )  # [N, H, C, act_dim]
        u = torch.from_numpy(uniforms.astype(np.float32)).to(self.device)
        first = torch.zeros(self.n, a + 2, dtype=torch.long, device=self.device)
        score = torch.zeros(self.n, device=self.device)
        c = centres(m.edges)
        with inference(m):
            for length in sorted({len(p) for p in prefixes}):  # rows of one history length
                rows = [i for i, p in enumerate(prefixes) if len(p) == length]
                first[rows], score[rows] = beam_search(
                    m.next_logits, torch.stack([prefixes[i] for i in rows]), u[rows],
                    obs_dim=o, act_dim=a, reward_centres=c[o + a], value_centres=c[o + a + 1],
                    beam=self.beam, discount=m.config.discount, top_p=m.config.action_top_p,
                    max_tokens=m.max_tokens,
                )  # fmt: skip
        for row in range(self.n):
            self.history[row] = torch.cat([prefixes[row], first[row]])
        self.info = {"value": score.cpu().numpy()}
        action_bins = first[:, :a]
        if self.spec.is_discrete:
            return action_bins[:, 0].cpu().numpy().astype(np.int64)
        raw = decode(m.edges[o : o + a], action_bins).clamp(-1, 1).cpu().numpy()
        low, high = np.asarray(self.spec.low), np.asarray(self.spec.high)
        return np.clip(unscale_actions(raw, low, high), low, high).astype(np.float32)


def load_tt_policy(
    directory: Path, norm: NormStats, action_spec: ActionSpec, n_envs: int,
    device: torch.device, **overrides: Any,
) -> TtPolicy:  # fmt: skip
    """The fitted TT in ``directory`` as a ``BatchPolicy``; ``overrides``: ``beam``,
    ``horizon``, ``expand`` and ``context_transitions`` (defaults: the run's config).
    ``deterministic``, which every evaluation may pass, is accepted and has no effect: the
    action is always the best plan's first, the plans drawn from each episode's seed."""
    overrides.pop("deterministic", None)
    known = {"beam", "horizon", "expand", "context_transitions"}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"TT takes the overrides {', '.join(sorted(known))}, not {unknown}")
    model, doc = load_tt(directory, device)
    check_action_spec(doc["spec"]["action_spec"], action_spec, directory)
    return TtPolicy(model, norm, action_spec, n_envs, device, **overrides)
