"""DoC: Dichotomy of Control (Yang, Schuurmans, Abbeel & Nachum, ICLR 2023).

Paper: "Dichotomy of Control: Separating What You Can Control from What You Cannot",
https://arxiv.org/abs/2211.13011; public code: google-research/google-research,
``dichotomy_of_control`` (TensorFlow: a tabular DoC and a transformer one).

A policy conditioned on a high return copies whatever reached it, luck included. DoC
conditions the policy on a latent z of the future instead, and constrains z to carry no
information about what the environment did (the reward r_t and the next state s_{t+1}) beyond
what the state and the action already say: z may say which behaviour was chosen, not how the
dice fell. Then E[R_t | s_t, z] is what behaviour z earns on average, and a value function can
choose the behaviour at test time:

1. Encoder q(z_t | future of t): a latent of the step and its future (Sec. 4).
2. Policy pi(a_t | s_t, z_t), by behaviour cloning (Eq. 4's first term).
3. Mutual-information constraint, beta * MI(z_t; (r_t, s_{t+1}) | s_t, a_t) (Sec. 4.2),
   estimated contrastively: an energy f(s, a, z, o) scores the step's own outcome
   o = (s_{t+1}, r_t) against the outcomes of the other steps in the batch (the paper's
   marginal rho); the energy maximises that InfoNCE bound, the encoder minimises it.
4. Prior p(z_t | s_t), fitted to the encoder's latents (Sec. 4.3).
5. Value V(s_t, z_t), a regression of the return-to-go R_t (Sec. 4.3).

At test time (Alg. 1): sample ``n_samples`` latents from p(z | s_t), act with
pi(. | s_t, z*), z* the sample of the highest V(s_t, z).

Deviations from the paper and its public code (for a small, CPU-sized implementation):

* Latent: discrete, ``n_latents`` categories, hard straight-through Gumbel-softmax samples
  while training (as the public code's tabular DoC, and ESPER's clusters here), not the neural
  code's 32-dim Gaussian latent; the prior is a categorical.
* Code usage (ours): the loss subtracts ``usage_weight`` times the entropy of the batch's mean
  posterior. Without it, on a third of Gambling's data seeds two actions settled on one code
  early (q saturated, so the straight-through gradient could no longer split it), the policy
  on that code mixed them and the value could not tell them apart; a continuous latent, as the
  public neural code's, does not have this failure. Several codes per behaviour are harmless
  (they share a value), and a split by the outcome is what the constraint forbids.
* One latent per step, z_t, from a one-layer GRU run backward over (s, a, r) from the end of the
  segment (ESPER's encoder, ``esper.encode_backward``), and MLPs for the policy, the prior and
  the value on (s_t, z_t), not a transformer over a context window with one latent for the
  window's future: the tasks are Markov and this stays CPU-sized. The constraint is therefore
  on each step's own transition (r_t, s_{t+1}) given (s_t, a_t), not on every later transition
  given the history.
* The constraint's direction: the energy maximises the contrastive bound and the encoder
  minimises it through the energy's detached weights, in one AdamW step (as ESPER's adversary
  here). The public code minimises one joint loss in which the encoder's gradient through the
  energy term has the energy's own sign, which makes z more, not less, predictive of the
  outcome; we follow the paper's constraint.
* Negatives: the other real steps of the batch (in-batch InfoNCE; at most
  ``contrastive_steps`` steps drawn from it, for CPU), so rho is the batch's outcome marginal.
  The energy is the dot product of an MLP of (s, a, z) and one of (s_{t+1}, r_t). A z-free
  reference energy is fitted beside it so that the summary reports the MI estimate (the bound
  with z minus the bound without); the paper does not need it.
* The value and the prior read the latent detached, so that only behaviour cloning and the
  constraint shape z (in the public code the value loss reaches the encoder as well, pulling z
  toward the return, the information the constraint removes). The prior is fitted by
  cross-entropy to q (the KL up to q's entropy) and does not pull q toward it.
* Value: MSE of the undiscounted return-to-go in units of the data's return scale (the public
  code: MSE with a tanh head on the scaled return-to-go).
* Box actions: the policy's mean (MSE, as DT here), always deterministic; discrete actions are
  sampled or taken as the argmax, as the evaluation asks (``deterministic``).
* Test time: the latent is chosen afresh at every step from p(z | s_t) (the public code's
  ``sample_per_step``), the prior's samples drawn from each episode's own seed.
* Long episodes: segments of at most ``segment`` steps, as ESPER's. One optimiser, one learning
  rate and a fixed number of steps for every network.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from unrest.baselines.common import check_action_spec, detached_params, mlp, read_fitted
from unrest.baselines.esper import (
    EpisodeBatch,
    EpisodeSampler,
    behaviour_loss,
    encode_backward,
    masked_mean,
)
from unrest.config import DocConfig, to_dict
from unrest.data.episode import ActionSpec, EpisodeDataset, NormStats
from unrest.data.windows import PackedDataset, unscale_actions
from unrest.engine.checkpoint import (
    load_weights,
    save_model,
)
from unrest.engine.inference import inference
from unrest.engine.trainer import LossFn, clear_checkpoints, train

NAME = "doc"
"""The model's file name in its stage directory (``RUN/doc/doc.{safetensors,json}``)."""


def info_nce(queries: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """queries, keys [N, E] -> the InfoNCE bound on the MI between what made them: each
    query's score of its own key against every key of the batch, mean over N (nats)."""
    scores = queries @ keys.T  # [N, N]
    return (scores.diagonal() - scores.logsumexp(-1)).mean() + math.log(scores.shape[0])


class DocModel(nn.Module):
    """Encoder, policy, energy (with its z-free reference), prior and value, in one module."""

    def __init__(self, obs_dim: int, spec: ActionSpec, config: DocConfig) -> None:
        super().__init__()
        k, act, e = config.n_latents, spec.model_dim, config.energy_width
        width = config.encoder_width
        self.config, self.discrete = config, spec.is_discrete
        self.embed = nn.Linear(obs_dim + act + 1, width)
        self.encoder = nn.GRU(width, width, batch_first=True)
        self.to_logits = nn.Linear(width, k)
        self.policy = mlp(obs_dim + k, act, config.hidden)
        self.energy_query = mlp(obs_dim + act + k, e, config.hidden)  # g(s, a, z)
        self.energy_key = mlp(obs_dim + 1, e, config.hidden)  # h(s', r)
        self.reference_query = mlp(obs_dim + act, e, config.hidden)  # g0(s, a)
        self.reference_key = mlp(obs_dim + 1, e, config.hidden)
        self.prior = mlp(obs_dim, k, config.hidden)
        self.value = mlp(obs_dim + k, 1, config.hidden)

    def posterior_logits(self, b: EpisodeBatch) -> torch.Tensor:
        """[B, T, K]: q(z_t | step t and its future), as logits."""
        return self.to_logits(encode_backward(self.embed, self.encoder, b))

    def values(self, states: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """states [..., obs_dim], z [..., K] one-hot -> V(s, z) [...], in return-scale units."""
        return self.value(torch.cat([states, z], -1))[..., 0]

    def losses(self, b: EpisodeBatch) -> dict[str, torch.Tensor]:
        """Every term of one training step; ``loss`` sums them with their weights."""
        cfg = self.config
        logits = self.posterior_logits(b)
        z = F.gumbel_softmax(logits, hard=True)  # [B, T, K] one-hot, straight-through
        bc = behaviour_loss(self.policy(torch.cat([b.states, z], -1)), b, self.discrete)

        # The constraint, over the batch's real steps, at most ``contrastive_steps`` of them (the
        # score matrix is quadratic in their number): [N, ...] each.
        real = b.mask.bool()
        pick = real.flatten().nonzero()[:, 0]  # [N'] flat indices of the real steps
        if len(pick) > cfg.contrastive_steps:
            pick = pick[torch.randperm(len(pick), device=pick.device)[: cfg.contrastive_steps]]
        sa = torch.cat([b.states, b.actions], -1).flatten(0, 1)[pick]  # [N, obs_dim + act]
        outcome = torch.cat([b.next_states, b.rewards[..., None]], -1).flatten(0, 1)[pick]
        zr = z.flatten(0, 1)[pick]  # [N, K]
        keys = self.energy_key(outcome)
        energy_fit = -info_nce(self.energy_query(torch.cat([sa, zr.detach()], -1)), keys)
        reference_bound = info_nce(self.reference_query(sa), self.reference_key(outcome))
        frozen = detached_params(self.energy_query)
        leak_query = torch.func.functional_call(
            self.energy_query, frozen, (torch.cat([sa, zr], -1),)
        )
        leak = info_nce(leak_query, keys.detach())  # what the energy reads from z, to minimise

        # Code usage: the entropy of the batch's mean q, kept up so that two behaviours do not
        # settle on one code (a saturated q passes no straight-through gradient to split it).
        mean_q = logits.softmax(-1)[real].mean(0)  # [K]
        usage = -(mean_q * mean_q.clamp_min(1e-8).log()).sum()

        # The prior and the value on the latent as the encoder drew it, detached.
        prior_fit = -(logits.softmax(-1).detach() * self.prior(b.states).log_softmax(-1)).sum(-1)
        value_fit = (self.values(b.states, z.detach()) - b.returns).pow(2)
        terms = {
            "bc": bc,
            "energy_fit": energy_fit,
            "reference_fit": -reference_bound,
            "leak": leak,
            "prior_fit": masked_mean(prior_fit, b.mask),
            "value_fit": masked_mean(value_fit, b.mask),
            "usage": usage,
        }
        terms["loss"] = (
            bc
            + energy_fit
            + terms["reference_fit"]
            + cfg.energy_weight * leak
            + cfg.prior_weight * terms["prior_fit"]
            + cfg.value_weight * terms["value_fit"]
            - cfg.usage_weight * usage
        )
        # The MI estimate, for the summary: the energy's bound with z minus the bound without.
        terms["mi_estimate"] = (-energy_fit - reference_bound).detach()
        return terms

    @torch.no_grad()
    def choose(
        self, states: torch.Tensor, uniforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Test-time latent choice: states [N, obs_dim], uniforms [N, S] in [0, 1) (one per
        prior sample) -> the chosen latent [N] int64 and its value V(s, z*) [N]."""
        k = self.config.n_latents
        cdf = self.prior(states).softmax(-1).cumsum(-1)  # [N, K]
        # Inverse-CDF draws from the prior; the clamp guards the cdf's round-off at 1.
        samples = torch.searchsorted(cdf, uniforms.contiguous()).clamp_max(k - 1)  # [N, S]
        z = F.one_hot(samples, k).to(states.dtype)  # [N, S, K]
        v = self.values(states[:, None].expand(-1, samples.shape[1], -1), z)  # [N, S]
        best = v.argmax(-1)  # [N]
        rows = torch.arange(len(states))
        return samples[rows, best], v[rows, best]

    @torch.no_grad()
    def action_output(self, states: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """states [N, obs_dim], latents [N] int64 -> logits, or Box actions in [-1, 1]."""
        z = F.one_hot(latents, self.config.n_latents).to(states.dtype)
        out = self.policy(torch.cat([states, z], -1))
        return out if self.discrete else torch.tanh(out)


# ---------------------------------------------------------------------------------------------
# Building, fitting, loading


def build_doc(
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: DocConfig,
    device: torch.device,
    seed: int = 0,
) -> tuple[DocModel, EpisodeSampler, LossFn]:
    """The module (initialised from ``seed``), its sampler and its per-step loss."""
    torch.manual_seed(seed)
    model = DocModel(dataset.obs_dim, dataset.action_spec, config).to(device)
    sampler = EpisodeSampler(dataset, packed, config.segment, device)

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        return model.losses(sampler.sample(rng, config.train.batch_size))["loss"]

    return model, sampler, loss_fn


@torch.no_grad()
def diagnostics(model: DocModel, sampler: EpisodeSampler, seed: int) -> dict[str, Any]:
    """Each term's value on up to 256 segments and the latents' shares (argmax of q)."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(seed)
    b = sampler.batch(rng.permutation(sampler.n_episodes)[:256])
    terms = {k: float(v) for k, v in model.losses(b).items()}
    latents = model.posterior_logits(b).argmax(-1)[b.mask.bool()]
    model.train(was_training)
    shares = torch.bincount(latents, minlength=model.config.n_latents) / max(len(latents), 1)
    return {**terms, "latent_shares": [round(float(s), 4) for s in shares]}


def fit_doc(
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: DocConfig,
    out_dir: Path,
    *,
    seed: int,
    device: torch.device,
    progress: bool,
) -> dict[str, Any]:
    """Train every network (resumable), save ``out_dir/doc.{safetensors,json}``; return a
    summary (steps, final loss, each term and the MI estimate on the data)."""
    model, sampler, loss_fn = build_doc(dataset, packed, config, device, seed)
    result = train(model, loss_fn, config.train, n_samples=packed.n_steps, work_dir=out_dir,
                   name=NAME, seed=seed, progress=progress)  # fmt: skip
    spec = {"obs_dim": dataset.obs_dim, "action_spec": dataset.action_spec.to_json()}
    extra = {"config": to_dict(config), "norm": packed.norm.to_json(), "seed": seed,
             "return_scale": packed.norm.return_scale}  # fmt: skip
    save_model(out_dir, NAME, model, spec, extra)
    clear_checkpoints(out_dir, NAME)
    return {
        "steps": result.steps,
        "final_loss": result.final_loss,
        "resumed_from": result.resumed_from,
        "seconds": result.seconds,
        "on_data": diagnostics(model, sampler, seed),
    }


def load_doc(directory: Path, device: torch.device) -> tuple[DocModel, dict[str, Any]]:
    """The model ``fit_doc`` saved in ``directory`` and its JSON document."""
    f = read_fitted(directory, NAME, DocConfig)
    model = DocModel(f.obs_dim, f.action_spec, f.config).to(device)
    load_weights(directory, NAME, model, device)
    return model, f.doc


# ---------------------------------------------------------------------------------------------
# The test-time policy


class DocPolicy:
    """A fitted DoC as a ``BatchPolicy`` for N environments: every step, each row draws
    ``n_samples`` latents from the prior, keeps the one of highest value and acts with the
    policy on it. Each row's random numbers come from its episode's seed, so an episode does not
    depend on the row or the batch that runs it. ``info["value"]``: V(s, z*) in return units."""

    def __init__(
        self,
        model: DocModel,
        norm: NormStats,
        action_spec: ActionSpec,
        n_envs: int,
        device: torch.device,
        return_scale: float,
        deterministic: bool = True,
        n_samples: int | None = None,
    ) -> None:
        self.model, self.norm, self.spec, self.n = model.eval(), norm, action_spec, n_envs
        self.device, self.return_scale, self.deterministic = device, return_scale, deterministic
        self.n_samples = n_samples or model.config.n_samples
        self.rngs = [np.random.default_rng(row) for row in range(n_envs)]
        self.info: dict[str, np.ndarray] = {}

    def reset(self, rows: np.ndarray | None = None, seeds: np.ndarray | None = None) -> None:
        rows = np.arange(self.n) if rows is None else np.asarray(rows)
        seeds = rows if seeds is None else np.asarray(seeds)
        for row, seed in zip(rows, seeds, strict=True):
            self.rngs[int(row)] = np.random.default_rng(int(seed))

    def act(self, observations: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """observations [N, obs_dim], rewards [N] (unused) -> [N, act_dim] floats in the env's
        bounds, or [N] int64."""
        obs = np.asarray(observations, dtype=np.float32).reshape(self.n, -1)
        states = torch.from_numpy(self.norm.normalize(obs)).to(self.device)
        uniforms = np.stack([rng.random(self.n_samples) for rng in self.rngs])  # [N, S]
        with inference(self.model):
            latents, value = self.model.choose(
                states, torch.from_numpy(uniforms.astype(np.float32)).to(self.device)
            )
            out = self.model.action_output(states, latents).cpu().numpy().astype(np.float64)
        self.info = {"value": value.cpu().numpy() * self.return_scale}
        if self.spec.is_discrete:
            if self.deterministic:
                return out.argmax(-1).astype(np.int64)
            probs = np.exp(out - out.max(-1, keepdims=True))
            probs /= probs.sum(-1, keepdims=True)
            rows = zip(self.rngs, probs, strict=True)
            return np.array([rng.choice(len(p), p=p) for rng, p in rows], dtype=np.int64)
        low, high = np.asarray(self.spec.low), np.asarray(self.spec.high)
        return np.clip(unscale_actions(out, low, high), low, high).astype(np.float32)


def load_doc_policy(
    directory: Path,
    norm: NormStats,
    action_spec: ActionSpec,
    n_envs: int,
    device: torch.device,
    **overrides: Any,
) -> DocPolicy:
    """The fitted DoC in ``directory`` as a ``BatchPolicy``; ``overrides``: ``deterministic``
    (discrete actions: argmax, else sampled; default True) and ``n_samples``."""
    unknown = set(overrides) - {"deterministic", "n_samples"}
    if unknown:
        raise ValueError(f"DoC takes the overrides deterministic and n_samples, not {unknown}")
    model, doc = load_doc(directory, device)
    check_action_spec(doc["spec"]["action_spec"], action_spec, directory)
    return DocPolicy(model, norm, action_spec, n_envs, device, float(doc["extra"]["return_scale"]),
                     **overrides)  # fmt: skip
