"""ACT: the Advantage-Conditioned Transformer (Gao, Wu, Cao, Kong, Zhang & Yu, AAAI 2024).

Paper: "ACT: Empowering Decision Transformer with Dynamic Programming via Advantage
Conditioning", https://arxiv.org/abs/2309.05915; code github.com/LAMDA-RL/ACT
(``acsl/policy/model_free/sequence_rvs.py``, ``command.py``, ``acsl/buffer/``).

A DT conditioned on the return-to-go R_t copies what the data's trajectories did to reach R_t,
and in a stochastic environment some reached it by luck. ACT conditions on the advantage of
step t instead, estimated by dynamic programming over the data, so the label says what the
action is worth on average, not what happened after it:

1. In-sample value iteration, with IQL's losses (Kostrikov et al. 2021): V(s) by expectile
   regression L_2^tau(Q(s, a) - V(s)) on the data's actions only, Q(s, a) by MSE to
   r + discount V(s').
2. Advantage labels by IAE, the paper's estimator for stochastic tasks (its code's
   ``lambda_ = None``): A_t = Q(s_t, a_t) - V(s_t), every step of the data.
3. Policy: a decision transformer with A_t as step t's conditioning token in place of
   R_t; here the DT of ``unrest.models.decision`` with condition ``return_to_go``, trained on
   the A_t labels by ``unrest.methods.policy``.
4. Test-time target (the code's ``InSampleMaxCommand``, its default ``command_type``): an
   MLP c(s) fitted by expectile regression (0.98) to the data's A at s, an in-sample maximum
   of the advantage that the data's actions reach at s; at every step the planner conditions
   on c(s_t) (re-predicted from the current state, never counted down by rewards). A
   ``target_return`` given to the planner is held as a constant advantage target instead.

Deviations from the paper and its code (all for a small, CPU-sized implementation):

* Value learning: the code's default (``v_target=True``) regresses both Q and V on the TD
  target r + discount V_target(s') with a Polyak-averaged V; we use IQL's form (V on the
  min of twin target Q, Q on r + discount V(s'), targets Polyak-averaged: IQL's own critic,
  ``unrest.baselines.common.TwinQCritic``). With the code's expectile 0.5 both give
  V = E[Q]; only the form differs. Twin Q nets with the minimum for V's target (the code's
  ``DoubleCritic`` with ``reduce="min"``); the labels read the mean of the online twins minus
  V, as its relabelling.
* One optimiser (AdamW, one learning rate) for the critic's three losses, summed per step, in
  place of separate Adam optimisers; no weight decay on the predictor (the code's: 5e-4).
* Rewards enter the critic divided by the data's return scale (the advantages are reported in
  raw units); the DT reads A / (std(A) / advantage_scale), the code's ``adv_scale``
  normalisation of its D4RL buffers (its toy buffer skips it; our DT embeds the token linearly
  and needs it near unit size).
* Policy network: our DT (interleaved (A_t, s_t, a_t) tokens, one GPT trunk, DT's own losses:
  MSE for Box actions, cross-entropy for discrete) in place of the code's encoder-decoder
  ``RvSTransformer`` (a causal encoder of (s, a) and a decoder queried by the advantages),
  trained with ``policy``'s settings (the code: AdamW lr 1e-4, weight decay 1e-2, 10k warm-up
  steps, clip 0.25). Actions are sampled or taken greedily as the evaluation asks (the code's
  evaluation samples).
* No GAE variant (the paper's other estimator, a lambda-return of TD errors); the code's
  configs for its stochastic tasks use IAE.
* Sizes and steps: the tiny preset trains the critic and the predictor for 3,000 steps each with
  64-wide MLPs (the code: 200k and 500k steps, 256-wide); each training is ``train``'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from unrest.baselines.common import (
    Batch,
    TransitionSampler,
    TwinQCritic,
    expectile_loss,
    load_stages,
    mlp,
    transitions,
)
from unrest.config import ActConfig, to_dict
from unrest.data.episode import ActionSpec, EpisodeDataset
from unrest.data.windows import PackedDataset
from unrest.engine.checkpoint import save_model
from unrest.engine.inference import inference
from unrest.engine.trainer import LossFn, TrainResult, clear_checkpoints, train

# ---------------------------------------------------------------------------------------------
# Stage 1: in-sample value iteration


class ActCritic(TwinQCritic):
    """IQL's twin-Q critic and V, trained in return-scale units, read as IAE advantages."""

    def __init__(self, obs_dim: int, spec: ActionSpec, config: ActConfig) -> None:
        super().__init__(obs_dim, spec, config)
        self.config = config

    def loss(self, batch: Batch) -> torch.Tensor:
        return self.critic_loss(batch, self.config)[0]

    def advantage(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """IAE: mean of the online twins minus V. states [B, obs_dim] -> [B] (scale units)."""
        q = 0.5 * (self.q1(states, actions) + self.q2(states, actions))
        return q - self.value(states)[:, 0]


# ---------------------------------------------------------------------------------------------
# Stage 2: the advantage predictor c(s), the test-time target


class AdvantageCommand(nn.Module):
    """c(s): an upper expectile of the data's advantages at s, in return-scale units."""

    def __init__(self, obs_dim: int, config: ActConfig) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, config.hidden)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """states [B, obs_dim] -> [B]."""
        return self.net(states)[:, 0]


class AdvantageTarget:
    """The planner's per-step target: normalised states [N, obs_dim] -> c(s) [N], raw units."""

    def __init__(self, command: AdvantageCommand, return_scale: float) -> None:
        self.command, self.return_scale = command, return_scale
        self.device = next(command.parameters()).device

    def __call__(self, states: np.ndarray) -> np.ndarray:
        with inference(self.command):
            c = self.command(torch.from_numpy(np.ascontiguousarray(states)).to(self.device))
        return c.cpu().numpy().astype(np.float64) * self.return_scale


# ---------------------------------------------------------------------------------------------
# Building, fitting, labelling, loading


def build_act(
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: ActConfig,
    device: torch.device,
    seed: int = 0,
) -> tuple[ActCritic, AdvantageCommand, TransitionSampler, LossFn]:
    """Both stages' modules (initialised from ``seed``), the sampler (rewards in return-scale
    units) and stage 1's loss; stage 2's loss needs stage 1's labels (``command_loss``)."""
    torch.manual_seed(seed)
    critic = ActCritic(dataset.obs_dim, dataset.action_spec, config).to(device)
    command = AdvantageCommand(dataset.obs_dim, config).to(device)
    scale = 1.0 / packed.norm.return_scale
    sampler = TransitionSampler(transitions(dataset, packed), device, reward_scale=scale)

    def critic_loss(rng: np.random.Generator) -> torch.Tensor:
        return critic.loss(sampler.sample(rng, config.train.batch_size))

    return critic, command, sampler, critic_loss


def advantages(critic: ActCritic, sampler: TransitionSampler) -> np.ndarray:
    """[N] float32: A_t of every step of the data, in return-scale units."""
    with inference(critic):
        out = [
            critic.advantage(sampler.states[i : i + 4096], sampler.action_targets[i : i + 4096])
            for i in range(0, sampler.n, 4096)
        ]
    return torch.cat(out).cpu().numpy().astype(np.float32)


def command_loss(
    command: AdvantageCommand, sampler: TransitionSampler, labels: np.ndarray, config: ActConfig
) -> LossFn:
    """Stage 2's loss: expectile regression of c(s_t) on the fixed labels A_t [N]."""
    labels_t = torch.from_numpy(labels).to(sampler.device)

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        idx = torch.from_numpy(rng.integers(0, sampler.n, size=config.train.batch_size))
        idx = idx.to(sampler.device)
        residual = labels_t[idx] - command(sampler.states[idx])  # [B]
        return expectile_loss(residual, config.command_expectile).mean()

    return loss_fn


def fit_act(
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: ActConfig,
    out_dir: Path,
    *,
    seed: int,
    device: torch.device,
    progress: bool,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Stages 1 and 2 (resumable), saving ``out_dir/{critic,command}``; returns a summary
    (with ``label_scale``, the DT's divisor of A) and the per-step ``advantage`` [N], raw."""
    critic, command, sampler, critic_loss = build_act(dataset, packed, config, device, seed)

    def stage(module: nn.Module, loss_fn: LossFn, name: str, stage_seed: int) -> TrainResult:
        return train(module, loss_fn, config.train, n_samples=packed.n_steps, work_dir=out_dir,
                     name=name, seed=stage_seed, progress=progress)  # fmt: skip

    first = stage(critic, critic_loss, "critic", seed)
    labels = advantages(critic, sampler)
    second = stage(command, command_loss(command, sampler, labels, config), "command", seed + 1)
    spec = {"obs_dim": dataset.obs_dim, "action_spec": dataset.action_spec.to_json()}
    extra = {"config": to_dict(config), "norm": packed.norm.to_json(), "seed": seed}
    for name, module in (("critic", critic), ("command", command)):
        save_model(out_dir, name, module, spec, extra)
        clear_checkpoints(out_dir, name)
    raw = labels.astype(np.float64) * packed.norm.return_scale
    targets = AdvantageTarget(command, packed.norm.return_scale)(packed.states)  # [N]
    summary = {
        "steps": [first.steps, second.steps],
        "final_loss": [first.final_loss, second.final_loss],
        "seconds": first.seconds + second.seconds,
        "label_scale": max(float(raw.std()), 1e-6) / config.advantage_scale,
        "advantage_quantiles": np.quantile(raw, [0.05, 0.5, 0.95]).tolist(),
        # How often the data's own action reaches the target c(s_t) the planner will ask for.
        "share_at_target": float((raw >= targets).mean()),
    }
    return summary, {"advantage": raw}


def load_act(directory: Path, device: torch.device) -> tuple[ActCritic, AdvantageCommand]:
    """Stages 1 and 2 as ``fit_act`` saved them in ``directory``."""
    return load_stages(
        directory,
        device,
        ("critic", "command"),
        ActConfig,
        lambda f: (
            ActCritic(f.obs_dim, f.action_spec, f.config),
            AdvantageCommand(f.obs_dim, f.config),
        ),
    )
