"""Offline-RL baselines beside UNREST: MARWIL, IQL and CQL, native in torch.

They train through the project's one loop (``unrest.engine.trainer.train``: resumable,
deterministic per step, CSV / TensorBoard logs), save safetensors + JSON with
``unrest.engine.checkpoint.save_model``, and act through ``BaselinePolicy``, a ``BatchPolicy``,
so evaluation has one code path for every method.

Why not d3rlpy: it pins gymnasium==1.0.0, has no discrete IQL, and trains with its own loop
and optimisers and saves with torch.save / pickle, none of which fits a resumable run through
our trainer with safetensors checkpoints.

Files ``fit_baseline`` writes in ``out_dir``: ``METHOD.safetensors`` and ``METHOD.json``
(spec, config, normalisation, action spec), ``logs/METHOD.csv``, ``tensorboard/METHOD/``,
and, while training, ``checkpoints/METHOD/`` (removed once the final weights are saved).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from unrest.baselines.common import (
    BaselineModule,
    BaselinePolicy,
    TransitionSampler,
    check_action_spec,
    transitions,
)
from unrest.baselines.cql import CQL
from unrest.baselines.iql import IQL
from unrest.baselines.marwil import Marwil, return_stats
from unrest.config import CQLConfig, IQLConfig, MarwilConfig, from_dict, to_dict
from unrest.data.episode import ActionSpec, EpisodeDataset, NormStats
from unrest.data.windows import PackedDataset
from unrest.engine.checkpoint import CheckpointError, load_model_document, load_weights, save_model
from unrest.engine.trainer import LossFn, clear_checkpoints, train

BASELINE_CONFIGS: dict[str, type] = {
    "marwil": MarwilConfig,
    "iql": IQLConfig,
    "cql": CQLConfig,
}
"""Method name -> its config class (``unrest.config.field_help`` gives the CLI its help)."""

BaselineConfig = MarwilConfig | IQLConfig | CQLConfig

__all__ = [
    "BASELINE_CONFIGS",
    "BaselinePolicy",
    "CQLConfig",
    "IQLConfig",
    "MarwilConfig",
    "build_baseline",
    "fit_baseline",
    "load_baseline_policy",
]


def _check_method(method: str, config: Any = None) -> None:
    if method not in BASELINE_CONFIGS:
        raise ValueError(f"unknown baseline {method!r}; choose from {', '.join(BASELINE_CONFIGS)}")
    if config is not None and not isinstance(config, BASELINE_CONFIGS[method]):
        raise TypeError(
            f"{method} needs a {BASELINE_CONFIGS[method].__name__}, got {type(config).__name__}"
        )


def iql_reward_scale(dataset: EpisodeDataset) -> float:
    """1000 / (max - min episode return): the IQL code's locomotion normalisation."""
    returns = np.array([ep.total_reward for ep in dataset.episodes], dtype=np.float64)
    spread = float(returns.max() - returns.min())
    return 1000.0 / spread if spread > 1e-8 else 1.0


def _module(method: str, spec: dict[str, Any], config: BaselineConfig) -> BaselineModule:
    """Rebuild a method's module from its saved spec (the same call at fit and at load)."""
    action_spec = ActionSpec.from_json(spec["action_spec"])
    obs_dim = int(spec["obs_dim"])
    if method == "marwil":
        assert isinstance(config, MarwilConfig)
        return Marwil(obs_dim, action_spec, config, spec["return_mean"], spec["return_std"])
    if method == "iql":
        assert isinstance(config, IQLConfig)
        return IQL(obs_dim, action_spec, config)
    assert isinstance(config, CQLConfig)
    return CQL(obs_dim, action_spec, config)


def build_baseline(
    method: str,
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: BaselineConfig,
    device: torch.device,
    seed: int = 0,
) -> tuple[BaselineModule, LossFn, dict[str, Any]]:
    """The module (initialised from ``seed``), its per-step loss and its spec, ready for
    ``train``; ``fit_baseline`` is this plus training and saving (tests use it directly)."""
    _check_method(method, config)
    spec: dict[str, Any] = {
        "method": method,
        "obs_dim": dataset.obs_dim,
        "action_spec": dataset.action_spec.to_json(),
        "reward_scale": 1.0,
    }
    returns: torch.Tensor | None = None
    if isinstance(config, MarwilConfig):
        returns_np = packed.returns(config.discount)
        spec["return_mean"], spec["return_std"] = return_stats(returns_np)
        returns = torch.from_numpy(returns_np.astype(np.float32)).to(device)
    if isinstance(config, IQLConfig) and config.normalize_rewards:
        spec["reward_scale"] = iql_reward_scale(dataset)
    torch.manual_seed(seed)
    module = _module(method, spec, config).to(device)
    sampler = TransitionSampler(transitions(dataset, packed), device, float(spec["reward_scale"]))
    batch_size = config.train.batch_size

    def loss_fn(rng: np.random.Generator) -> torch.Tensor:
        batch = sampler.sample(rng, batch_size)
        if isinstance(module, Marwil):
            assert returns is not None
            return module.loss(batch, returns[batch.index])
        assert isinstance(module, IQL | CQL)
        return module.loss(batch)

    return module, loss_fn, spec


def fit_baseline(
    method: str,
    dataset: EpisodeDataset,
    packed: PackedDataset,
    config: BaselineConfig,
    out_dir: Path,
    *,
    seed: int,
    device: torch.device,
    progress: bool,
) -> dict[str, Any]:
    """Train ``method`` on the dataset, resuming from ``out_dir/checkpoints/METHOD`` if an
    interrupted run left one; save ``out_dir/METHOD.{safetensors,json}``; return a summary."""
    out_dir = Path(out_dir)
    module, loss_fn, spec = build_baseline(method, dataset, packed, config, device, seed)
    result = train(
        module,
        loss_fn,
        config.train,
        n_samples=packed.n_steps,
        work_dir=out_dir,
        name=method,
        seed=seed,
        progress=progress,
    )
    extra = {
        "config": to_dict(config),
        "norm": packed.norm.to_json(),
        "action_spec": dataset.action_spec.to_json(),
        "seed": seed,
    }
    save_model(out_dir, method, module, spec, extra)
    clear_checkpoints(out_dir, method)
    return {
        "method": method,
        "steps": result.steps,
        "final_loss": result.final_loss,
        "resumed_from": result.resumed_from,
        "seconds": result.seconds,
        "n_transitions": packed.n_steps,
        "reward_scale": spec["reward_scale"],
    }


def load_baseline_module(
    method: str, out_dir: Path, device: torch.device
) -> tuple[BaselineModule, dict[str, Any]]:
    """The trained module in ``out_dir`` and its JSON document (spec and extra)."""
    _check_method(method)
    out_dir = Path(out_dir)
    doc = load_model_document(out_dir, method)
    spec, extra = doc["spec"], doc["extra"]
    if spec.get("method") != method:
        raise CheckpointError(f"{out_dir / method}.json holds a {spec.get('method')!r} model")
    config: BaselineConfig = from_dict(BASELINE_CONFIGS[method], extra["config"])
    module = _module(method, spec, config).to(device)
    load_weights(out_dir, method, module, device)
    return module, doc


def load_baseline_policy(
    method: str,
    out_dir: Path,
    norm: NormStats,
    action_spec: ActionSpec,
    n_envs: int,
    device: torch.device,
) -> BaselinePolicy:
    """The trained baseline in ``out_dir`` as a deterministic ``BatchPolicy`` for ``n_envs``
    envs."""
    module, doc = load_baseline_module(method, out_dir, device)
    check_action_spec(doc["spec"]["action_spec"], action_spec, out_dir)
    return BaselinePolicy(module, norm, action_spec, n_envs, device, method)
