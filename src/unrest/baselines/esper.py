"""ESPER: environment-stochasticity-independent representations (Paster, McIlraith & Ba, 2022).

Paper: "You Can't Count on Luck: Why Decision Transformers and RvS Fail in Stochastic
Environments", NeurIPS 2022, https://arxiv.org/abs/2205.15967.

A return-conditioned policy conditioned on a return R copies the behaviour of the data's
trajectories that reached R, and in a stochastic environment some reached it by luck. ESPER
replaces each step's observed return-to-go with the *expected* return of trajectories that
behaved alike, so that a label says what the behaviour earns on average:

1. Adversarial clustering (Sec. 4.1): an encoder assigns each step t a cluster c_t in 1..K
   from the trajectory; c_t must predict the action a_t (behaviour cloning from (s_t, c_t))
   but not the environment's randomness: an adversary learns to predict (s_{t+1}, r_t) from
   (s_t, a_t, c_t), and the encoder maximises the adversary's loss.
2. Return labels (Sec. 4.2): a regression f(s_t, c_t) of the observed return-to-go R_t with
   the clusters frozen; f(s_t, c_t) is step t's expected-return label.
3. Policy (Sec. 4.3): a decision transformer on those labels in place of R_t; here the DT of
   ``unrest.models.decision`` with condition ``return_to_go``, trained and planned as DT
   (``unrest.pipeline.fit``, target counted down), its default target the largest label at
   t = 0 (an expected return the data's behaviour achieves).

Deviations from the paper (all for a small, CPU-sized implementation):

* Encoder (Sec. 4.1, App. B): a one-layer GRU over (s, a, r) run backward in time from the
  episode's end, so c_t summarises the step and its future (what R_t depends on), in place of
  their LSTM / transformer encoder of the trajectory. Clusters are relaxed Gumbel-softmax
  samples at temperature 2 while training (``cluster_samples``, ``gumbel_temperature``) and
  the argmax when labelling. With hard straight-through samples at temperature 1, two of six
  Gambling datasets (seeds 2 and 5) put two actions' trajectories into one cluster for good,
  even with the adversary off: the one-hot sample gives the unchosen clusters almost no
  gradient, so a merged cluster never splits, and the merged label (the two actions' pooled
  expected return) sends the policy to the worse action. Soft samples at 2 split every
  action on all six (chosen on the training data's clusters, not on evaluation returns).
* Adversary (Sec. 4.1): one MLP regressing (s_{t+1}, r_t) by MSE (a Gaussian with unit
  variance), not a likelihood model; a second MLP from (s_t, a_t) alone is trained beside it
  so that the summary reports the adversary's gain from c (the paper does not need it).
* Long episodes (Sec. 4.1): the encoder reads segments of at most ``segment`` steps (an
  episode cut from its start), so c_t summarises at most that many future steps; a backward
  GRU over a town episode of ~800 steps took seconds per batch on a CPU. Gambling's and the
  bandits' episodes are whole.
* Training (App. B): both players in one loss and one AdamW step (the adversary's term on
  detached clusters, the encoder's on detached adversary weights), not alternating
  optimisers; a fixed number of steps per stage, the same ``TrainConfig`` for both stages;
  batches of segments.
* Return labels (Sec. 4.2): one MSE regression on (s_t, c_t) in units of the data's return
  scale, undiscounted, as DT's returns-to-go.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from unrest.baselines.common import detached_params, load_stages, mlp, transitions
from unrest.config import EsperConfig, to_dict
from unrest.data.episode import ActionSpec, EpisodeDataset
from unrest.data.windows import PackedDataset
from unrest.engine.checkpoint import save_model
from unrest.engine.trainer import LossFn, TrainResult, clear_checkpoints, train

# ---------------------------------------------------------------------------------------------
# Batches of episode segments, each stored backward in time (the encoder's reading order)


@dataclass
class EpisodeBatch:
    states: torch.Tensor  # [B, T, obs_dim] normalised, step j = the episode's (L - 1 - j)-th
    actions: torch.Tensor  # [B, T, act_model_dim]
    action_targets: torch.Tensor  # [B, T, act_dim] in [-1, 1], or [B, T] int64
    rewards: torch.Tensor  # [B, T] raw / return scale
    next_states: torch.Tensor  # [B, T, obs_dim]
    returns: torch.Tensor  # [B, T] undiscounted R_t / return scale
    mask: torch.Tensor  # [B, T] 1.0 at real steps, 0.0 at padding
    lengths: torch.Tensor  # [B] int64, on the CPU (pack_padded_sequence wants it there)
    index: np.ndarray  # [B, T] flat step index of each entry (0 at padding)


class EpisodeSampler:
    """Episode segments of the packed data, padded and reversed; arrays move to the device
    once. A segment is a whole episode unless the episode is longer than ``segment`` steps."""

    def __init__(
        self, dataset: EpisodeDataset, packed: PackedDataset, segment: int, device: torch.device
    ) -> None:
        tr = transitions(dataset, packed)
        scale = packed.norm.return_scale
        self.device = device
        # Episodes cut into segments of at most ``segment`` steps from their start: [E'] each.
        steps = np.arange(packed.n_steps)
        self.starts = np.flatnonzero((steps - packed.episode_start) % segment == 0)
        self.lengths = np.minimum(self.starts + segment, packed.episode_end[self.starts])
        self.lengths -= self.starts

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        self.states, self.actions = t(tr.states), t(tr.actions)
        self.action_targets, self.next_states = t(tr.action_targets), t(tr.next_states)
        self.rewards = t((tr.rewards / scale).astype(np.float32))
        self.returns = t((packed.returns(1.0) / scale).astype(np.float32))

    @property
    def n_episodes(self) -> int:
        return int(self.starts.size)

    def batch(self, episodes: np.ndarray) -> EpisodeBatch:
        lengths = self.lengths[episodes]  # [B]
        j = np.arange(int(lengths.max()))[None]  # [1, T]
        valid = j < lengths[:, None]  # [B, T]
        index = np.where(valid, self.starts[episodes, None] + lengths[:, None] - 1 - j, 0)
        i = torch.from_numpy(index).to(self.device)
        return EpisodeBatch(
            states=self.states[i],
            actions=self.actions[i],
            action_targets=self.action_targets[i],
            rewards=self.rewards[i],
            next_states=self.next_states[i],
            returns=self.returns[i],
            mask=torch.from_numpy(valid.astype(np.float32)).to(self.device),
            lengths=torch.from_numpy(lengths),
            index=index,
        )

    def sample(self, rng: np.random.Generator, batch_size: int) -> EpisodeBatch:
        return self.batch(rng.integers(0, self.n_episodes, size=batch_size))


def masked_mean(per_step: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """per_step, mask [B, T] -> the mean over real steps."""
    return (per_step * mask).sum() / mask.sum().clamp_min(1.0)


def encode_backward(embed: nn.Linear, gru: nn.GRU, b: EpisodeBatch) -> torch.Tensor:
    """[B, T, W]: a GRU's summary of each step and its future, read backward in time from
    (s, a, r) embedded by ``embed`` (ESPER's encoder; DoC's encoder of the future)."""
    x = torch.relu(embed(torch.cat([b.states, b.actions, b.rewards[..., None]], -1)))
    packed = nn.utils.rnn.pack_padded_sequence(x, b.lengths, True, enforce_sorted=False)
    h, _ = gru(packed)
    h, _ = nn.utils.rnn.pad_packed_sequence(h, True, total_length=x.shape[1])
    return h


def behaviour_loss(out: torch.Tensor, b: EpisodeBatch, discrete: bool) -> torch.Tensor:
    """Behaviour cloning of the batch's actions from ``out`` [B, T, act_model_dim]: logits
    (cross-entropy) or pre-tanh Box actions (MSE), over real steps."""
    if discrete:
        per_step = F.cross_entropy(out.flatten(0, 1), b.action_targets.flatten(), reduction="none")
        return masked_mean(per_step.view_as(b.mask), b.mask)
    return masked_mean((torch.tanh(out) - b.action_targets).pow(2).mean(-1), b.mask)


# ---------------------------------------------------------------------------------------------
# Stage 1: adversarial clustering


class EsperClusters(nn.Module):
    """Encoder, action predictor, adversary and its c-free reference, in one module."""

    def __init__(self, obs_dim: int, spec: ActionSpec, config: EsperConfig) -> None:
        super().__init__()
        k, act, width = config.n_clusters, spec.model_dim, config.encoder_width
        self.config, self.discrete = config, spec.is_discrete
        self.embed = nn.Linear(obs_dim + act + 1, width)
        self.encoder = nn.GRU(width, width, batch_first=True)
        self.to_logits = nn.Linear(width, k)
        self.action = mlp(obs_dim + k, act, config.hidden)
        self.adversary = mlp(obs_dim + act + k, obs_dim + 1, config.hidden)
        self.reference = mlp(obs_dim + act, obs_dim + 1, config.hidden)

    def logits(self, b: EpisodeBatch) -> torch.Tensor:
        """The cluster logits of every step, [B, T, K] (each step sees itself and its future)."""
        return self.to_logits(encode_backward(self.embed, self.encoder, b))

    def action_loss(self, b: EpisodeBatch, c: torch.Tensor) -> torch.Tensor:
        out = self.action(torch.cat([b.states, c], -1))  # [B, T, act_model_dim]
        return behaviour_loss(out, b, self.discrete)

    def loss(self, b: EpisodeBatch) -> torch.Tensor:
        """One step of both players: the encoder and action predictor minimise BC minus the
        adversary's loss on their clusters; the adversary and the reference fit the dynamics."""
        cfg = self.config
        hard = cfg.cluster_samples == "hard"  # one-hot, straight-through; else relaxed
        c = F.gumbel_softmax(self.logits(b), tau=cfg.gumbel_temperature, hard=hard)  # [B, T, K]
        y = torch.cat([b.next_states, b.rewards[..., None]], -1)  # [B, T, obs_dim + 1]

        def dynamics_loss(out: torch.Tensor) -> torch.Tensor:
            return masked_mean((out - y).pow(2).mean(-1), b.mask)

        sa = torch.cat([b.states, b.actions], -1)
        adversary_fit = dynamics_loss(self.adversary(torch.cat([sa, c.detach()], -1)))
        reference_fit = dynamics_loss(self.reference(sa))
        frozen = detached_params(self.adversary)
        fooled = dynamics_loss(
            torch.func.functional_call(self.adversary, frozen, (torch.cat([sa, c], -1),))
        )
        return (
            cfg.action_weight * self.action_loss(b, c)
            + adversary_fit
            + reference_fit
            - cfg.adversary_weight * fooled
        )

    @torch.no_grad()
    def assign(self, b: EpisodeBatch) -> torch.Tensor:
        """The most likely cluster of every step, [B, T] int64."""
        return self.logits(b).argmax(-1)


# ---------------------------------------------------------------------------------------------
# Stage 2: expected-return labels


class ReturnHead(nn.Module):
    """f(s_t, c_t): the expected return-to-go of step t's cluster, in return-scale units."""

    def __init__(self, obs_dim: int, config: EsperConfig) -> None:
        super().__init__()
        self.n_clusters = config.n_clusters
        self.net = mlp(obs_dim + config.n_clusters, 1, config.hidden)

    def forward(self, states: torch.Tensor, clusters: torch.Tensor) -> torch.Tensor:
        """states [..., obs_dim], clusters [...] int64 -> [...]."""
        c = F.one_hot(clusters, self.n_clusters).to(states.dtype)
        return self.net(torch.cat([states, c], -1))[..., 0]

    def loss(self, b: EpisodeBatch, clusters: torch.Tensor) -> torch.Tensor:
        return masked_mean((self(b.states, clusters) - b.returns).pow(2), b.mask)


# ---------------------------------------------------------------------------------------------
# Building, fitting, labelling, loading


def build_esper(
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: EsperConfig,
    device: torch.device,
    seed: int = 0,
) -> tuple[EsperClusters, ReturnHead, EpisodeSampler, LossFn]:
    """Both stages' modules (initialised from ``seed``), the sampler and stage 1's loss;
    stage 2's loss needs stage 1's clusters (``return_loss``)."""
    torch.manual_seed(seed)
    clusters = EsperClusters(dataset.obs_dim, dataset.action_spec, config).to(device)
    head = ReturnHead(dataset.obs_dim, config).to(device)
    sampler = EpisodeSampler(dataset, packed, config.segment, device)

    def cluster_loss(rng: np.random.Generator) -> torch.Tensor:
        return clusters.loss(sampler.sample(rng, config.train.batch_size))

    return clusters, head, sampler, cluster_loss


def assign_all(clusters: EsperClusters, sampler: EpisodeSampler, n_steps: int) -> np.ndarray:
    """[N] int64: every step's cluster, whole segments at a time."""
    out = np.zeros(n_steps, np.int64)
    was_training = clusters.training
    clusters.eval()
    for chunk in np.array_split(np.arange(sampler.n_episodes), max(1, sampler.n_episodes // 256)):
        b = sampler.batch(chunk)
        valid = b.mask.bool().cpu().numpy()
        out[b.index[valid]] = clusters.assign(b).cpu().numpy()[valid]
    clusters.train(was_training)
    return out


def return_loss(
    head: ReturnHead, sampler: EpisodeSampler, assigned: np.ndarray, batch_size: int
) -> LossFn:
    """Stage 2's per-step loss, the clusters ``assigned`` [N] fixed."""
    assigned_t = torch.from_numpy(assigned).to(sampler.device)

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        b = sampler.sample(rng, batch_size)
        return head.loss(b, assigned_t[torch.from_numpy(b.index).to(sampler.device)])

    return loss_fn


@torch.no_grad()
def expected_returns(
    head: ReturnHead, packed: PackedDataset, assigned: np.ndarray, device: torch.device
) -> np.ndarray:
    """[N] float64: every step's expected-return label, in raw return units."""
    states = torch.from_numpy(packed.states).to(device)
    out = head(states, torch.from_numpy(assigned).to(device)).cpu().numpy()
    return out.astype(np.float64) * packed.norm.return_scale


def fit_esper(
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: EsperConfig,
    out_dir: Path,
    *,
    seed: int,
    device: torch.device,
    progress: bool,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Stages 1 and 2 (resumable), saving ``out_dir/{clusters,returns}``; returns a summary
    and the per-step arrays ``cluster`` [N] and ``expected_return`` [N]."""
    clusters, head, sampler, cluster_loss = build_esper(dataset, packed, config, device, seed)

    def stage(module: nn.Module, loss_fn: LossFn, name: str, stage_seed: int) -> TrainResult:
        return train(module, loss_fn, config.train, n_samples=packed.n_steps, work_dir=out_dir,
                     name=name, seed=stage_seed, progress=progress)  # fmt: skip

    first = stage(clusters, cluster_loss, "clusters", seed)
    assigned = assign_all(clusters, sampler, packed.n_steps)
    second_loss = return_loss(head, sampler, assigned, config.train.batch_size)
    second = stage(head, second_loss, "returns", seed + 1)
    labels = expected_returns(head, packed, assigned, device)
    spec = {"obs_dim": dataset.obs_dim, "action_spec": dataset.action_spec.to_json()}
    extra = {"config": to_dict(config), "norm": packed.norm.to_json(), "seed": seed}
    for name, module in (("clusters", clusters), ("returns", head)):
        save_model(out_dir, name, module, spec, extra)
        clear_checkpoints(out_dir, name)
    first_steps = packed.timestep == 0
    summary = {
        "steps": [first.steps, second.steps],
        "final_loss": [first.final_loss, second.final_loss],
        "seconds": first.seconds + second.seconds,
        "cluster_sizes": np.bincount(assigned, minlength=config.n_clusters).tolist(),
        # The planner's default target: the best expected return the data's behaviour has
        # from the start (a label of a later step is a return-to-go, not an episode's).
        "default_target": float(labels[first_steps].max()),
    }
    return summary, {"cluster": assigned, "expected_return": labels}


def load_esper(directory: Path, device: torch.device) -> tuple[EsperClusters, ReturnHead]:
    """Stages 1 and 2 as ``fit_esper`` saved them in ``directory``."""
    return load_stages(
        directory,
        device,
        ("clusters", "returns"),
        EsperConfig,
        lambda f: (
            EsperClusters(f.obs_dim, f.action_spec, f.config),
            ReturnHead(f.obs_dim, f.config),
        ),
    )
