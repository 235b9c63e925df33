"""Typed, frozen configuration for every stage, with validation and ``--help`` text.

Each field carries its help text and its allowed range in ``dataclasses.field`` metadata, so
the CLI prints the same words that document the field here, and a bad value (an unknown key, a
wrong type, a negative eps, c < 1, ...) is refused before any work starts.

Overrides come as nested dicts (a ``--config`` JSON file, a preset) or as ``key=value``
strings with dotted keys (``--set segmentation.eps=2.5``).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the key."""


def option(
    default: Any,
    help: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
) -> Any:
    """A config field: its default, the help text shown by ``--help``, and its range."""
    kwargs: dict[str, Any] = {"metadata": {"help": help, "ge": ge, "gt": gt, "le": le}}
    if isinstance(default, list | dict):
        kwargs["default_factory"] = lambda: type(default)(default)
    else:
        kwargs["default"] = default
    return field(**kwargs)


# ---------------------------------------------------------------------------------------------
# Models and training


@dataclass(frozen=True)
class GPTConfig:
    """The causal transformer trunk shared by every sequence model."""

    n_layer: int = option(4, "transformer blocks", ge=1)
    n_head: int = option(8, "attention heads per block", ge=1)
    n_embd: int = option(128, "embedding width (a multiple of n_head)", ge=1)
    dropout: float = option(0.1, "dropout on embeddings, attention and MLP outputs", ge=0.0, le=0.9)
    position_encoding: Literal["learned", "none"] = option(
        "learned", "position encoding: 'learned' absolute per token (the paper's), or 'none'"
    )


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation of one model (AdamW, linear warm-up, gradient clipping)."""

    lr: float = option(1e-4, "AdamW learning rate", gt=0.0)
    weight_decay: float = option(
        0.0, "AdamW weight decay on matrices only (p.dim() >= 2); the paper uses none", ge=0.0
    )
    batch_size: int = option(256, "windows per optimiser step", ge=1)
    warmup_steps: int = option(1000, "linear learning-rate warm-up steps (always applied)", ge=0)
    grad_clip: float = option(0.25, "gradient-norm clip (0 disables)", ge=0.0)
    n_ref: float = option(
        50.0,
        "the paper's reference epochs: steps = int(1e6 / len(dataset) * n_ref) epochs of "
        "len(dataset) / batch_size steps each, unless --steps is set",
        gt=0.0,
    )
    steps: int = option(0, "optimiser steps; 0 derives them from the paper's epoch rule", ge=0)
    max_steps: int = option(
        200_000,
        "upper cap on derived steps: the epoch rule grows as the data shrinks (3,368 "
        "transitions would give the returns stage 207,830 steps); 0: no cap",
        ge=0,
    )
    checkpoint_every: int = option(500, "steps between resumable checkpoints", ge=1)
    log_every: int = option(50, "steps between CSV / TensorBoard log rows", ge=1)


@dataclass(frozen=True)
class ReturnModelConfig:
    """Return transformers A (without s_t) and S (with s_t), docs/method.md §1."""

    gpt: GPTConfig = option(GPTConfig(), "trunk of both return transformers")
    train: TrainConfig = option(TrainConfig(), "optimisation of both ensembles")
    ensemble_size: int = option(5, "members K per ensemble (1: the w/o-ensemble ablation)", ge=1)
    mask_prob: float = option(
        0.6,
        "probability that a member trains on a given window (its bootstrap mask)",
        gt=0.0,
        le=1.0,
    )
    discount: float = option(
        0.95, "discount of the returns R_t these models predict", ge=0.0, le=1.0
    )
    context: int = option(10, "timesteps per training window", ge=1)
    label_context: int = option(
        10, "timesteps of history (current included) each step sees when u_t is labelled", ge=1
    )
    min_log_var: float = option(-10.0, "lower soft bound of the predicted log-variance")
    max_log_var: float = option(4.0, "upper soft bound of the predicted log-variance")


@dataclass(frozen=True)
class SegmentationConfig:
    """Uncertainty threshold and segmentation, docs/method.md §2."""

    mode: Literal["uncertainty", "fixed"] = option(
        "uncertainty",
        "'uncertainty' (UNREST) or 'fixed': every H steps, no uncertainty (ablation)",
    )
    eps: float = option(3.0, "threshold on u_t: uncertain when u_t > eps", ge=0.0)
    eps_quantile: float = option(
        0.95,
        "if in (0, 1): eps is this quantile of u_t over the labelled steps (t > 0), the default "
        "in every preset; -1 uses the value of eps (the paper's 3.0 was tuned on the authors' "
        "inflated KL and flags almost nothing on the correct one, docs/method.md)",
        le=1.0,
    )
    min_uncertain: int = option(20, "c: an uncertain part ends after c - 1 certain steps", ge=1)
    horizon: int = option(100, "H: certain parts are cut into chunks of at most H steps", ge=1)
    kl: Literal["correct", "authors"] = option(
        "correct",
        "u_t formula: the correct Gaussian KL, or the authors' form (variances where standard "
        "deviations belong, docs/method.md §6)",
    )


@dataclass(frozen=True)
class PolicyConfig:
    """The decision transformer, docs/method.md §3 (and the DT / BC baselines on the same trunk)."""

    gpt: GPTConfig = option(GPTConfig(), "trunk of the policy")
    train: TrainConfig = option(TrainConfig(n_ref=200.0), "optimisation of the policy")
    context: int = option(10, "timesteps per training window", ge=1)
    use_global_return: bool = option(
        True, "concatenate a one-hot of the global return R_t to the action head (UNREST only)"
    )
    return_bins: int = option(50, "bins of the global-return one-hot", ge=2)
    use_span_embedding: bool = option(
        True, "add the return-span embedding f_h(h) to the return token (off: ablation)"
    )
    span_as_token: bool = option(
        False, "give the return span its own token instead of adding it (variant)"
    )
    uncertain_policy: Literal["shared", "separate_bc"] = option(
        "shared",
        "in uncertain parts: the same policy on the dummy token, or a separate BC model (variant)",
    )
    uncertain_weighting: Literal["none", "advantage"] = option(
        "none",
        "weight the loss of uncertain steps by exp(advantage / beta), advantage-reweighted BC "
        "(variant; the advantage is R_t minus model S's mean)",
    )
    advantage_beta: float = option(1.0, "temperature beta of the advantage weights", gt=0.0)
    global_return: Literal["episode", "window"] = option(
        "episode",
        "what the global-return one-hot encodes: 'episode', the return-to-go R_t (the paper's "
        "words), or 'window', the sum of the next global_return_window rewards (the authors' "
        "code)",
    )
    global_return_window: int = option(
        100, "rewards summed by the 'window' global return (steps)", ge=1
    )


@dataclass(frozen=True)
class TruncatedReturnConfig:
    """The truncated-return predictor R^h_phi(tau, h, s, eta), docs/method.md §4."""

    gpt: GPTConfig = option(GPTConfig(), "trunk of the truncated-return predictor")
    train: TrainConfig = option(TrainConfig(), "optimisation of the predictor")
    context: int = option(10, "timesteps per training window", ge=1)
    targets: Literal["segments", "windows"] = option(
        "segments",
        "what R^h_phi learns: 'segments', the certain steps' own (h_t, R^h_t) labels, the "
        "conditions the policy was trained on; 'windows', the next h rewards for random h in "
        "1..H, which may hold an uncertain step whose lucky outcome the eta quantile then asks "
        "for",
    )


@dataclass(frozen=True)
class PredictorConfig:
    """The test-time uncertainty predictor u_psi(s), docs/method.md §4."""

    kind: Literal["kdtree", "network", "heuristic"] = option(
        "kdtree", "'kdtree' (paper), 'network' (a classifier) or 'heuristic' (state dimensions)"
    )
    target: Literal["part", "step"] = option(
        "part",
        "what u_psi flags: 'part', states that training put in uncertain parts (the kdtree "
        "flags when most of the k nearest dataset states are in one), so the dummy token "
        "covers at test time what it covered in training; 'step' (the paper), states whose "
        "own u_t exceeds eps (the kdtree: the mean u of the k nearest), which flags only the "
        "step that reveals a hidden outcome, not the steps after it",
    )
    neighbours: int = option(5, "k nearest dataset states whose mean u is the estimate", ge=1)
    knn_backend: Literal["auto", "ivf", "hnsw", "kdtree", "exact"] = option(
        "auto",
        "nearest-neighbour search of the kdtree predictor: 'auto' (exact brute force up to 50k "
        "states, the IVF index above), 'ivf' (k-means cells, recall-calibrated), 'hnsw' "
        "(needs hnswlib), 'kdtree' (the paper's scipy cKDTree) or 'exact'",
    )
    heuristic_dims: tuple[int, ...] = option(
        (), "state dimensions the heuristic thresholds (each fitted to the labels)"
    )
    network_hidden: int = option(128, "hidden width of the classifier network", ge=1)
    network_steps: int = option(2000, "training steps of the classifier network", ge=1)


@dataclass(frozen=True)
class PlannerConfig:
    """Uncertainty-guided planning, Algorithm 1."""

    max_history: int = option(5, "past timesteps kept in the policy's context", ge=0)
    reset_span: Literal["data", "horizon"] = option(
        "data",
        "h_t at a span reset: 'data', the longest span that a tenth of the training's certain "
        "chunks reach (capped by H), so the policy is asked a span it was trained on; "
        "'horizon', H as Algorithm 1 writes it (never seen when certain parts are short)",
    )
    eta: float = option(0.7, "upper quantile of the predicted truncated return", gt=0.0, le=1.0)
    guided: bool = option(
        True, "test-time uncertainty (off: the w/o-guided-planning ablation, never a dummy token)"
    )
    target_return: float | None = option(
        None,
        "global target R_1 of DT's return-to-go, counted down by the rewards; None: the highest "
        "episode return in the data. Set, it also drives UNREST's global-return one-hot",
    )
    global_target: Literal["quantile", "countdown"] = option(
        "quantile",
        "UNREST's global-return one-hot at test time: 'quantile', the global_quantile of the "
        "training data's global returns at the same timestep (where training data is dense); "
        "'countdown', the DT convention (target_return or the highest episode return, lowered "
        "by each reward; episode definition only)",
    )
    global_quantile: float = option(0.5, "quantile of the 'quantile' global target", ge=0.0, le=1.0)
    hold_uncertain: int = option(
        0,
        "steps the dummy token is kept once the predictor flags a state: 0 is the hold the fit "
        "calibrated, the smallest (at most c) whose dummy token covers 90% of the training "
        "episodes' uncertain-part steps under leave-one-out flags; 1 is Algorithm 1 (every "
        "state on its own)",
        ge=0,
    )
    deterministic: bool = option(
        True,
        "take the most likely action (the paper's choice); false samples discrete actions from "
        "the policy's softmax (Box actions are always the predicted mean)",
    )
    sample_seed: int = option(0, "seed of the sampler when deterministic is false")


# ---------------------------------------------------------------------------------------------
# Offline-RL baselines (MARWIL, IQL, CQL; ``unrest.baselines``). Every default names its source
# in its help text. They train through the project's one loop (``unrest.engine.trainer``): a
# single AdamW over all of a method's networks, one learning rate; where a reference uses
# separate optimisers with different rates, the help text says which one we took.

HIDDEN_HELP = "hidden layer widths of every MLP"


@dataclass(frozen=True)
class MarwilConfig:
    """MARWIL, advantage-weighted behaviour cloning (Wang et al. 2018).

    Paper: https://papers.nips.cc/paper/7866-exponentially-weighted-imitation-learning-for-batched-historical-data
    Defaults: RLlib's ``MARWILConfig`` (rllib/algorithms/marwil/marwil.py).
    """

    train: TrainConfig = option(
        TrainConfig(lr=1e-4, batch_size=2000, warmup_steps=0, grad_clip=0.0),
        "optimisation (RLlib MARWIL: lr 1e-4, train_batch_size 2000, no grad clip, no warm-up)",
    )
    hidden: tuple[int, ...] = option(
        (256, 256), f"{HIDDEN_HELP} (RLlib's default fcnet_hiddens [256, 256])"
    )
    beta: float = option(
        1.0, "inverse temperature of the advantage weights; 0 is plain BC (RLlib: 1.0)", ge=0.0
    )
    vf_coeff: float = option(1.0, "weight of the value-function loss (RLlib: 1.0)", ge=0.0)
    discount: float = option(
        0.99,
        "discount of the returns-to-go the value net regresses (RLlib's gamma: 0.99)",
        ge=0.0,
        le=1.0,
    )
    moving_average_sqd_adv_norm_start: float = option(
        100.0,
        "start value of the running mean of A^2 whose square root c normalises A (RLlib: 100.0)",
        gt=0.0,
    )
    moving_average_sqd_adv_norm_update_rate: float = option(
        1e-8,
        "update rate of that running mean (RLlib: 1e-8, so c stays ~10 return units)",
        ge=0.0,
        le=1.0,
    )
    max_weight: float = option(
        20.0,
        "clip of the weights exp(beta A / c); RLlib does not clip, AWR (Peng et al. 2019, "
        "https://arxiv.org/abs/1910.00177) clips at 20",
        gt=0.0,
    )


@dataclass(frozen=True)
class IQLConfig:
    """IQL, implicit Q-learning (Kostrikov et al. 2021), https://arxiv.org/abs/2110.06169.

    Defaults: the paper's Gym-MuJoCo settings (Appendix B, and github.com/ikostrikov/
    implicit_q_learning), which d3rlpy's ``IQLConfig`` repeats.
    """

    train: TrainConfig = option(
        TrainConfig(lr=3e-4, batch_size=256, warmup_steps=0, grad_clip=0.0),
        "optimisation (IQL paper: Adam lr 3e-4 for every network, batch 256, no clip)",
    )
    hidden: tuple[int, ...] = option((256, 256), f"{HIDDEN_HELP} (IQL paper: 2 x 256)")
    expectile: float = option(
        0.7, "expectile tau of the value regression (IQL paper, MuJoCo: 0.7)", gt=0.0, le=1.0
    )
    temperature: float = option(
        3.0, "inverse temperature beta of the advantage weights (IQL paper, MuJoCo: 3.0)", ge=0.0
    )
    discount: float = option(0.99, "discount (IQL paper: 0.99)", ge=0.0, le=1.0)
    tau: float = option(
        0.005, "Polyak rate of the target Q networks (IQL paper: 0.005)", gt=0.0, le=1.0
    )
    max_weight: float = option(
        100.0, "clip of the advantage weights (IQL code and d3rlpy: 100)", gt=0.0
    )
    normalize_rewards: bool = option(
        True,
        "scale rewards by 1000 / (max - min episode return), as the IQL code does for "
        "locomotion, so that the temperature means the same on every dataset",
    )


@dataclass(frozen=True)
class CQLConfig:
    """CQL, conservative Q-learning (Kumar et al. 2020), https://arxiv.org/abs/2006.04779.

    Box actions: SAC with the CQL(H) penalty over sampled actions; defaults from the
    reproduction github.com/young-geng/JaxCQL (``ConservativeSAC.get_default_config``), which
    uses one learning rate for all networks as our trainer does. Discrete actions: a double
    DQN with the CQL(H) penalty on the Q-values (d3rlpy's ``DiscreteCQL``).
    """

    train: TrainConfig = option(
        TrainConfig(lr=3e-4, batch_size=256, warmup_steps=0, grad_clip=0.0),
        "optimisation (JaxCQL: policy_lr = qf_lr = 3e-4, batch 256, no clip)",
    )
    hidden: tuple[int, ...] = option((256, 256), f"{HIDDEN_HELP} (CQL paper: 2 x 256)")
    alpha: float = option(
        5.0, "weight of the CQL penalty, Box actions (JaxCQL cql_min_q_weight: 5.0)", ge=0.0
    )
    discrete_alpha: float = option(
        1.0, "weight of the CQL penalty, discrete actions (d3rlpy DiscreteCQL alpha: 1.0)", ge=0.0
    )
    discount: float = option(0.99, "discount (CQL paper and JaxCQL: 0.99)", ge=0.0, le=1.0)
    tau: float = option(
        0.005, "Polyak rate of the target Q networks (JaxCQL soft_target_update_rate)", gt=0.0
    )
    n_action_samples: int = option(
        10, "actions sampled per state (random, pi(s), pi(s')) for the penalty (JaxCQL: 10)", ge=1
    )
    cql_temp: float = option(1.0, "temperature of the penalty's logsumexp (JaxCQL: 1.0)", gt=0.0)
    backup_entropy: bool = option(
        False, "subtract the entropy term in the TD target, as SAC does (JaxCQL: false)"
    )


@dataclass(frozen=True)
class EsperConfig:
    """ESPER's clustering and return labels (Paster, McIlraith & Ba, NeurIPS 2022,
    https://arxiv.org/abs/2205.15967); its policy is the decision model of ``policy``.

    Defaults: the paper's loss weights (action 1.0, adversary 1.0, Sec. 4); sizes are ours,
    for CPU (``unrest.baselines.esper`` lists every deviation).
    """

    train: TrainConfig = option(
        TrainConfig(lr=1e-3, batch_size=32, warmup_steps=0, grad_clip=1.0, steps=2000),
        "optimisation of each of its two stages (clusters, then return labels); batch_size "
        "counts episode segments (our CPU sizes)",
    )
    n_clusters: int = option(8, "clusters K of the discrete assignment (paper: 4-8)", ge=2)
    hidden: tuple[int, ...] = option((128, 128), f"{HIDDEN_HELP} (ours)")
    encoder_width: int = option(128, "width of the trajectory encoder's GRU (ours)", ge=1)
    segment: int = option(
        64,
        "longest stretch of an episode the encoder reads: longer episodes are cut into segments "
        "of this many steps (ours, for CPU; the paper reads whole trajectories)",
        ge=1,
    )
    action_weight: float = option(
        1.0, "weight of the clusters' behaviour-cloning term (paper: 1.0)", ge=0.0
    )
    adversary_weight: float = option(
        1.0,
        "weight with which the clusters maximise the adversary's dynamics loss (paper: 1.0)",
        ge=0.0,
    )


Method = Literal["unrest", "dt", "bc", "marwil", "iql", "cql", "esper"]
# The FitConfig sections holding a trained model's ``train: TrainConfig``.
TRAINED_MODELS = ("returns", "policy", "truncated", "marwil", "iql", "cql", "esper")


@dataclass(frozen=True)
class FitConfig:
    """Everything ``unrest fit`` needs; each stage writes its part beside its artifacts."""

    method: Method = option(
        "unrest",
        "unrest, dt (global return-to-go), bc (no return token), or the offline-RL baselines "
        "marwil, iql, cql, and esper (a decision model on ESPER's expected-return labels)",
    )
    seed: int = option(0, "seed of every random choice (weights, batches, dropout, masks)")
    device: str = option("auto", "torch device: auto (cuda when present), cpu, cuda, cuda:1 ...")
    returns: ReturnModelConfig = option(ReturnModelConfig(), "return transformers")
    segmentation: SegmentationConfig = option(SegmentationConfig(), "segmentation")
    policy: PolicyConfig = option(PolicyConfig(), "decision model")
    truncated: TruncatedReturnConfig = option(TruncatedReturnConfig(), "truncated returns")
    predictor: PredictorConfig = option(PredictorConfig(), "test-time uncertainty predictor")
    planner: PlannerConfig = option(PlannerConfig(), "planner")
    marwil: MarwilConfig = option(MarwilConfig(), "MARWIL baseline")
    iql: IQLConfig = option(IQLConfig(), "IQL baseline")
    cql: CQLConfig = option(CQLConfig(), "CQL baseline")
    esper: EsperConfig = option(EsperConfig(), "ESPER's clusters and return labels")


# ---------------------------------------------------------------------------------------------
# Presets: the paper's sizes (the defaults) and a tiny one for CPU smoke runs and tests.

_TINY_GPT = {"n_layer": 2, "n_head": 2, "n_embd": 32, "dropout": 0.1}
_TINY_TRAIN = {
    "batch_size": 64,
    "warmup_steps": 50,
    "lr": 1e-3,
    "steps": 600,
    "checkpoint_every": 200,
    "log_every": 50,
}
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "tiny": {
        "returns": {"gpt": _TINY_GPT, "train": _TINY_TRAIN},
        "policy": {"gpt": _TINY_GPT, "train": _TINY_TRAIN},
        "truncated": {"gpt": _TINY_GPT, "train": _TINY_TRAIN},
        "predictor": {"network_steps": 300},
        "esper": {"train": _TINY_TRAIN, "hidden": [32, 32], "encoder_width": 32},
    },
}


# ---------------------------------------------------------------------------------------------
# Building, validating and serialising configs


def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against annotation ``tp``, converting where the JSON form differs."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")


def _check_range(value: Any, meta: Mapping[str, Any], key: str) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return
    if value != value:  # NaN (JSON's NaN parses) would pass every comparison below
        raise ConfigError(f"{key}: NaN is not a valid value")
    if meta.get("ge") is not None and value < meta["ge"]:
        raise ConfigError(f"{key}: {value} is below its minimum {meta['ge']}")
    if meta.get("gt") is not None and value <= meta["gt"]:
        raise ConfigError(f"{key}: {value} must be greater than {meta['gt']}")
    if meta.get("le") is not None and value > meta["le"]:
        raise ConfigError(f"{key}: {value} is above its maximum {meta['le']}")


def merge(config: T, overrides: Mapping[str, Any], prefix: str = "") -> T:
    """A copy of ``config`` with nested ``overrides`` applied and validated."""
    assert is_dataclass(config)
    hints = _type_hints(type(config))
    known = {f.name: f for f in fields(config)}
    changes: dict[str, Any] = {}
    for name, value in overrides.items():
        key = f"{prefix}{name}"
        if name not in known:
            raise ConfigError(
                f"unknown config key {key!r}; known keys here: {', '.join(sorted(known))}"
            )
        current = getattr(config, name)
        if is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{key}: expected a table of settings, got {value!r}")
            changes[name] = merge(current, value, prefix=f"{key}.")
        else:
            coerced = _coerce(value, hints[name], key)
            _check_range(coerced, known[name].metadata, key)
            changes[name] = coerced
    result = replace(config, **changes)  # type: ignore[type-var]
    validate(result, prefix)
    return result


def validate(config: Any, prefix: str = "") -> None:
    """Cross-field checks that a single field's range cannot express."""
    if isinstance(config, GPTConfig) and config.n_embd % config.n_head:
        raise ConfigError(
            f"{prefix}n_embd: {config.n_embd} is not a multiple of n_head {config.n_head}"
        )
    if isinstance(config, ReturnModelConfig) and config.min_log_var >= config.max_log_var:
        raise ConfigError(f"{prefix}min_log_var must be below max_log_var")
    if (
        isinstance(config, ReturnModelConfig)
        and config.gpt.position_encoding == "learned"
        and config.label_context > config.context
    ):
        # The models hold learned positions for `context` steps only: longer labelling
        # windows would fail after the return models had been trained.
        raise ConfigError(
            f"{prefix}label_context: {config.label_context} exceeds context {config.context}, "
            "the steps the return models hold positions for"
        )
    if isinstance(config, PlannerConfig) and not config.eta < 1.0:
        raise ConfigError(
            f"{prefix}eta: {config.eta} must be below 1 (its normal quantile is infinite)"
        )
    if (
        isinstance(config, SegmentationConfig)
        and config.eps_quantile not in (-1.0,)
        and not (0.0 < config.eps_quantile < 1.0)
    ):
        raise ConfigError(
            f"{prefix}eps_quantile: {config.eps_quantile} must be in (0, 1), "
            "or -1 to use eps as given"
        )


def parse_assignment(text: str) -> dict[str, Any]:
    """``"a.b=1"`` -> ``{"a": {"b": 1}}``; the value is read as JSON, else kept as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def deep_update(
    base: dict[str, Any], update: Mapping[str, Any], prefix: str = ""
) -> dict[str, Any]:
    """``base`` with ``update`` merged in, table by table. A table may not land on a value:
    ``--set returns=5 --set returns.train.steps=3`` would otherwise drop the 5 unseen (the
    reverse, a value over a table, reaches ``merge``, which refuses it for a section)."""
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, Mapping) and k in out and not isinstance(out[k], Mapping):
            raise ConfigError(
                f"{prefix}{k}: set to {out[k]!r}, then given keys of its own; it is either a "
                "value or a table of settings"
            )
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_update(dict(out[k]), v, f"{prefix}{k}.")
        else:
            out[k] = v
    return out


def resolve_fit_config(
    preset: str = "paper",
    config_file: Path | None = None,
    assignments: Iterable[str] = (),
    **top_level: Any,
) -> FitConfig:
    """Defaults <- preset <- config file <- ``--set`` assignments <- explicit flags."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    overrides: dict[str, Any] = dict(PRESETS[preset])
    if config_file is not None:
        if not config_file.is_file():
            raise ConfigError(f"config file not found: {config_file}")
        try:
            loaded = json.loads(config_file.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"config file {config_file} is not valid JSON: {e}") from e
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {config_file}: expected a JSON object")
        overrides = deep_update(overrides, loaded)
    for text in assignments:
        overrides = deep_update(overrides, parse_assignment(text))
    overrides = deep_update(overrides, {k: v for k, v in top_level.items() if v is not None})
    return merge(FitConfig(), overrides)


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """Rebuild a config from its ``to_dict`` form (validated like any override)."""
    return merge(cls(), data)


def field_help(cls: type) -> dict[str, str]:
    """Dotted key -> help text with default, for every leaf field of a config class."""
    out: dict[str, str] = {}
    instance = cls()

    def walk(obj: Any, prefix: str) -> None:
        for f in fields(obj):
            value = getattr(obj, f.name)
            if is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            else:
                out[f"{prefix}{f.name}"] = f"{f.metadata.get('help', '')} (default: {value!r})"

    walk(instance, "")
    return out
