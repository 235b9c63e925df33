"""CQL: conservative Q-learning (Kumar et al. 2020), https://arxiv.org/abs/2006.04779.

Box actions: SAC with twin Q nets, a tanh-Gaussian actor, an auto-tuned entropy temperature
(target entropy -act_dim), and the CQL(H) penalty with importance sampling (the paper's
Appendix F; github.com/young-geng/JaxCQL ``ConservativeSAC``):

    alpha * E_s[ T log sum_j exp(Q(s, a_j) / T - log q(a_j)) - Q(s, a_data) ]

over n uniform actions (q = 0.5^d on [-1, 1]^d), n actions from pi(.|s) and n from pi(.|s'),
all detached. It pushes Q down where the policy and random actions go and up on the data's
actions, so Q of out-of-data actions ends up low.

Discrete actions: a double DQN (Huber TD loss) with the CQL(H) penalty on its Q-values,
alpha * E_s[logsumexp_a Q(s, a) - Q(s, a_data)] (d3rlpy's ``DiscreteCQL``); we Polyak-average
its target network instead of d3rlpy's hard copy every 8000 steps. The greedy policy is
argmax_a Q(s, a).

As in ``iql``: all losses are summed into one step, detached so that each moves only its own
network (the actor's loss reads the Q nets through detached parameters, so it moves the actor
only); one learning rate for all; targets Polyak-averaged at the start of each step's loss and
kept in the ``state_dict``, so a resumed run is bit-identical on CPU.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call

from unrest.baselines.common import (
    BaselineModule,
    Batch,
    QNet,
    detached_params,
    frozen_copy,
    mlp,
    polyak_,
)
from unrest.config import CQLConfig
from unrest.data.episode import ActionSpec


class TanhGaussianActor(nn.Module):
    """SAC's actor: a = tanh(u), u ~ N(mu(s), sigma(s)), with the tanh change of variables."""

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SAC's (and JaxCQL's) bounds

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim, hidden)

    def _dist(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(states).chunk(2, dim=-1)
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def sample(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """states [..., obs_dim] -> reparameterised actions [..., act_dim], log pi [...]."""
        mean, log_std = self._dist(states)
        eps = torch.randn_like(mean)  # torch's global RNG, seeded per step by the trainer
        u = mean + log_std.exp() * eps
        log_normal = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
        log_det = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_normal - log_det

    def act(self, states: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self._dist(states)[0])


class CQL(BaselineModule):
    """Box: twin Q + targets, actor, log-temperature. Discrete: one Q net + its target."""

    def __init__(self, obs_dim: int, spec: ActionSpec, config: CQLConfig) -> None:
        super().__init__()
        self.config, self.discrete = config, spec.is_discrete
        self.act_dim = spec.dim
        self.q1 = QNet(obs_dim, spec, config.hidden)
        self.target_q1 = frozen_copy(self.q1)
        if not self.discrete:
            self.q2 = QNet(obs_dim, spec, config.hidden)
            self.target_q2 = frozen_copy(self.q2)
            self.actor = TanhGaussianActor(obs_dim, spec.dim, config.hidden)
            self.log_alpha = nn.Parameter(torch.zeros(()))  # SAC temperature, starts at 1

    # -----------------------------------------------------------------------------------------

    def loss(self, batch: Batch) -> torch.Tensor:
        polyak_(self.target_q1, self.q1, self.config.tau)
        if self.discrete:
            return self._discrete_loss(batch)
        polyak_(self.target_q2, self.q2, self.config.tau)
        return self._box_loss(batch)

    def _discrete_loss(self, batch: Batch) -> torch.Tensor:
        cfg = self.config
        a = batch.action_targets.long()
        q_all = self.q1.net(batch.states)  # [B, n]
        q_data = q_all.gather(-1, a[:, None])[:, 0]
        with torch.no_grad():
            # Double DQN: the online net picks a', the target net values it.
            next_a = self.q1.net(batch.next_states).argmax(-1)
            next_q = self.target_q1(batch.next_states, next_a)
            td_target = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_q
        td_loss = F.smooth_l1_loss(q_data, td_target)
        return td_loss + cfg.discrete_alpha * conservative_penalty_discrete(q_all, q_data)

    def _box_loss(self, batch: Batch) -> torch.Tensor:
        cfg = self.config
        s, a = batch.states, batch.action_targets
        target_entropy = -float(self.act_dim)

        # Actor and temperature (SAC). The actor reads Q through detached parameters, so its
        # loss moves the actor only; the temperature's loss sees log pi detached.
        a_pi, log_pi = self.actor.sample(s)
        q1p, q2p = detached_params(self.q1), detached_params(self.q2)
        q_pi = torch.minimum(
            functional_call(self.q1, q1p, (s, a_pi)), functional_call(self.q2, q2p, (s, a_pi))
        )
        alpha = self.log_alpha.exp().detach()
        actor_loss = (alpha * log_pi - q_pi).mean()
        alpha_loss = -(self.log_alpha * (log_pi.detach() + target_entropy)).mean()

        with torch.no_grad():
            next_a, next_log_pi = self.actor.sample(batch.next_states)
            next_q = torch.minimum(
                self.target_q1(batch.next_states, next_a), self.target_q2(batch.next_states, next_a)
            )
            if cfg.backup_entropy:
                next_q = next_q - alpha * next_log_pi
            td_target = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_q
            sampled, log_q = self._penalty_actions(s, batch.next_states)

        total = actor_loss + alpha_loss
        for q in (self.q1, self.q2):
            q_data = q(s, a)
            penalty = conservative_penalty_box(q, s, sampled, log_q, q_data, cfg.cql_temp)
            total = total + F.mse_loss(q_data, td_target) + cfg.alpha * penalty
        return total

    def _penalty_actions(
        self, states: torch.Tensor, next_states: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, 3n, act_dim] actions and [B, 3n] log-densities of their proposals: n uniform
        on [-1, 1]^d, n from pi(.|s), n from pi(.|s')."""
        n, d = self.config.n_action_samples, self.act_dim
        b = states.shape[0]
        uniform = torch.rand(b, n, d, device=states.device) * 2.0 - 1.0
        log_uniform = torch.full((b, n), d * math.log(0.5), device=states.device)
        cur, log_cur = self.actor.sample(states[:, None].expand(b, n, -1))
        nxt, log_nxt = self.actor.sample(next_states[:, None].expand(b, n, -1))
        return torch.cat([uniform, cur, nxt], 1), torch.cat([log_uniform, log_cur, log_nxt], 1)

    def act(self, states: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            return self.q1.net(states).argmax(-1)
        return self.actor.act(states)


def conservative_penalty_discrete(q_all: torch.Tensor, q_data: torch.Tensor) -> torch.Tensor:
    """CQL(H): mean_s [logsumexp_a Q(s, a) - Q(s, a_data)].  # q_all: [B, n], q_data: [B]"""
    return (torch.logsumexp(q_all, dim=-1) - q_data).mean()


def conservative_penalty_box(
    q: nn.Module,
    states: torch.Tensor,  # [B, obs_dim]
    actions: torch.Tensor,  # [B, M, act_dim], detached proposals
    log_density: torch.Tensor,  # [B, M], log-density of each proposal
    q_data: torch.Tensor,  # [B]
    temp: float,
) -> torch.Tensor:
    """CQL(H) with importance sampling: T logsumexp_j((Q(s, a_j) - log q(a_j)) / T) - Q(s, a)."""
    b, m, _ = actions.shape
    q_sampled = q(states[:, None].expand(b, m, -1).reshape(b * m, -1), actions.reshape(b * m, -1))
    scores = (q_sampled.reshape(b, m) - log_density) / temp
    # logsumexp over M samples estimates log of the integral, up to log M (a constant).
    return (temp * torch.logsumexp(scores, dim=1) - q_data).mean()
