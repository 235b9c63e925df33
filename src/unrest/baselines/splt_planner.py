"""SPLT's test-time planner (``unrest.baselines.splt`` cites the paper and lists the deviations).

Every step, for each of the N rows and each pair of latents (c_pi, c_w), 2^policy_bits x
2^world_bits plans in one batch: the policy transformer proposes a_t, the world transformer
predicts (s_{t+1}, r_t, V_t), ``horizon`` times, each from the last ``context`` steps (history,
then the plan). A plan scores sum_{k<H} gamma^k r_k + gamma^H V_{H-1} (the code's
``splt_trajectory_plan``); each c_pi's scores are pooled over c_w by ``aggregate`` (min: the
worst case, SPLT's) and the row acts with the first action of the best c_pi. The chosen action
goes into the row's history, as the code keeps it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from unrest.baselines.common import BaselinePolicy, check_action_spec
from unrest.baselines.splt import Splt, all_latents, load_splt
from unrest.config import SpltConfig, from_dict, merge
from unrest.data.episode import ActionSpec, NormStats

PLAN_SETTINGS = ("horizon", "context", "aggregate")
"""The ``SpltConfig`` fields the planner reads; ``unrest evaluate --set`` may override them."""


def pool_scores(scores: torch.Tensor, aggregate: str) -> tuple[torch.Tensor, torch.Tensor]:
    """scores [N, W, P] (world latent x policy latent) -> (the chosen policy latent [N], its
    pooled score [N]): each policy latent's scores pooled over the world latents (min: its worst
    case), then the best policy latent."""
    if aggregate == "min":
        pooled = scores.min(dim=1).values
    elif aggregate == "max":
        pooled = scores.max(dim=1).values
    else:
        pooled = scores.mean(dim=1)
    best = pooled.max(dim=1)  # [N]
    return best.indices, best.values


class SpltPlanner(BaselinePolicy):
    """The planner of a trained ``Splt`` as a ``BatchPolicy`` for N environments."""

    def __init__(
        self,
        model: Splt,
        norm: NormStats,
        action_spec: ActionSpec,
        n_envs: int,
        device: torch.device,
        config: SpltConfig,
    ) -> None:
        super().__init__(model, norm, action_spec, n_envs, device, "splt")
        self.model, self.config = model, config
        spec = model.spec
        n_w, n_p = 2**spec.world_bits, 2**spec.policy_bits
        self.n_world, self.n_policy = n_w, n_p
        # Plan b = (row, w, p) in row-major order: [N * W * P, bits] each.
        z_w = all_latents(spec.world_bits)[:, None].expand(n_w, n_p, -1).reshape(n_w * n_p, -1)
        z_pi = all_latents(spec.policy_bits)[None].expand(n_w, n_p, -1).reshape(n_w * n_p, -1)
        self.z_w = z_w.repeat(n_envs, 1).to(device)
        self.z_pi = z_pi.repeat(n_envs, 1).to(device)
        c = config.context
        self.states = torch.zeros(n_envs, c, spec.obs_dim, device=device)  # [N, C, obs_dim]
        self.actions = torch.zeros(n_envs, c, spec.act_dim, device=device)  # [N, C, A]
        self.count = torch.zeros(n_envs, dtype=torch.long, device=device)  # real steps held

    def reset(
        self,
        rows: np.ndarray | None = None,
        seeds: np.ndarray | None = None,
        target_return: float | None = None,
    ) -> None:
        self.info = {}
        rows_t = slice(None) if rows is None else torch.as_tensor(rows, device=self.device)
        self.count[rows_t] = 0
        self.states[rows_t] = 0.0
        self.actions[rows_t] = 0.0

    def _push(self, states: torch.Tensor) -> torch.Tensor:
        """Append s_t (a_t still zero) to every row's history; -> its position [N]."""
        full = self.count == self.config.context
        self.states[full] = self.states[full].roll(-1, dims=1)
        self.actions[full] = self.actions[full].roll(-1, dims=1)
        at = torch.clamp(self.count, max=self.config.context - 1)
        rows = torch.arange(self.n, device=self.device)
        self.states[rows, at] = states
        self.actions[rows, at] = 0.0
        self.count = at + 1
        return at

    def raw_actions(self, states: torch.Tensor) -> torch.Tensor:
        cfg, model = self.config, self.model
        at = self._push(states)  # [N]
        m = self.n_world * self.n_policy
        c, h = cfg.context, cfg.horizon
        # Every plan's steps so far, history then plan: [N * M, C + H, .].
        plan_s = torch.cat(
            [self.states, self.states.new_zeros(self.n, h, self.states.shape[-1])], 1
        )
        plan_a = torch.cat(
            [self.actions, self.actions.new_zeros(self.n, h, self.actions.shape[-1])], 1
        )
        plan_s, plan_a = plan_s.repeat_interleave(m, 0), plan_a.repeat_interleave(m, 0)
        now = at.repeat_interleave(m)  # [B] position of s_t
        b = torch.arange(now.shape[0], device=self.device)
        score = torch.zeros(now.shape[0], device=self.device)
        first = torch.zeros(0)
        for k in range(h):
            cur = now + k  # [B] position of the plan's k-th state
            start = torch.clamp(cur + 1 - c, min=0)
            idx = torch.clamp(start[:, None] + torch.arange(c, device=self.device), max=c + h - 1)
            read = cur - start  # [B] the current step inside the model's window

            rows = b[:, None]  # the model's windows: [B, C, .]
            a = model.act_step(plan_s[rows, idx], plan_a[rows, idx], self.z_pi, read)  # [B, A]
            plan_a[b, cur] = a
            first = a if k == 0 else first
            s_next, r, v = model.world_step(plan_s[rows, idx], plan_a[rows, idx], self.z_w, read)
            score = score + cfg.discount**k * r
            if k == h - 1:
                score = score + cfg.discount**h * v
            else:
                plan_s[b, cur + 1] = s_next
        scores = score.view(self.n, self.n_world, self.n_policy)  # [N, W, P]
        policy, pooled = pool_scores(scores, cfg.aggregate)
        # The first action depends on the history and c_pi only: read it at c_w = 0.
        chosen = first.view(self.n, self.n_world, self.n_policy, -1)[:, 0][
            torch.arange(self.n, device=self.device), policy
        ]  # [N, A]
        self.actions[torch.arange(self.n, device=self.device), at] = chosen
        self.info = {
            "policy_latent": policy.cpu().numpy(),
            "plan_score": pooled.cpu().numpy(),
            "plan_spread": (scores.max(1).values - scores.min(1).values)
            .gather(1, policy[:, None])[:, 0].cpu().numpy(),
        }  # fmt: skip
        return chosen.argmax(-1) if model.spec.discrete else chosen


def load_splt_policy(
    out_dir: Path,
    norm: NormStats,
    action_spec: ActionSpec,
    n_envs: int,
    device: torch.device,
    **overrides: Any,
) -> SpltPlanner:
    """The planner of the model in ``out_dir`` for ``n_envs`` envs; ``overrides`` may set the
    ``PLAN_SETTINGS`` (and ``deterministic=True``: SPLT plans deterministically)."""
    model, doc = load_splt(out_dir, device)
    check_action_spec(doc["extra"]["action_spec"], action_spec, out_dir)
    if not overrides.pop("deterministic", True):
        raise ValueError("SPLT's planner is deterministic: it has no sampled actions")
    unknown = set(overrides) - set(PLAN_SETTINGS)
    if unknown:
        raise ValueError(f"SPLT's planner has no setting {', '.join(sorted(unknown))}; "
                         f"it takes {', '.join(PLAN_SETTINGS)}")  # fmt: skip
    config = from_dict(SpltConfig, doc["extra"]["config"])
    config = merge(config, overrides) if overrides else config
    return SpltPlanner(model, norm, action_spec, n_envs, device, config)
