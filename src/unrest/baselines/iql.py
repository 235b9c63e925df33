"""IQL: offline RL with implicit Q-learning (Kostrikov et al. 2021).

Paper: https://arxiv.org/abs/2110.06169; reference code github.com/ikostrikov/implicit_q_learning.

Three losses, summed into one step (our trainer has one optimiser; each term is detached where
it must not move another network, so the sum updates each net by its own loss):

* V(s): expectile regression L_2^tau(min_i Qtarget_i(s, a) - V(s)), never querying an action
  outside the data;
* Q_i(s, a): MSE to r + discount * (1 - done) * V(s');
* policy: advantage-weighted regression, -exp(beta (Qtarget(s, a) - V(s))) log pi(a | s), the
  weights clipped at ``max_weight``.

Deviations from the reference, all small: the three losses use the same pre-step parameters
(the reference updates V first and lets the other two see the new V); one learning rate for all
nets and no cosine schedule on the actor's; the target networks are Polyak-averaged at the start
of each step's loss instead of after the update, which gives the identical sequence of targets
(target_0 = online_0, and step s uses target_s = lerp(target_{s-1}, online_s)), and keeps them in
the module's ``state_dict`` so a resumed run continues bit-identically. Discrete actions (not in
the paper) use Q-heads with one output per action and a categorical policy.
"""

from __future__ import annotations

import torch

from unrest.baselines.common import BaselineModule, Batch, TwinQCritic, WeightedBCPolicy
from unrest.config import IQLConfig
from unrest.data.episode import ActionSpec


class IQL(BaselineModule, TwinQCritic):
    """Twin Q nets and their targets, V, and the advantage-weighted policy."""

    def __init__(self, obs_dim: int, spec: ActionSpec, config: IQLConfig) -> None:
        super().__init__(obs_dim, spec, config)
        self.config = config
        self.policy = WeightedBCPolicy(obs_dim, spec, config.hidden)

    def loss(self, batch: Batch) -> torch.Tensor:
        cfg = self.config
        critic_loss, target_q, v = self.critic_loss(batch, cfg)
        with torch.no_grad():
            weights = torch.exp(cfg.temperature * (target_q - v)).clamp(max=cfg.max_weight)
        actor_loss = -(weights * self.policy.log_prob(batch.states, batch.action_targets)).mean()
        return critic_loss + actor_loss

    def act(self, states: torch.Tensor) -> torch.Tensor:
        # The policy extracted by AWR, not argmax Q: that is IQL's policy for both kinds.
        return self.policy.act(states)
