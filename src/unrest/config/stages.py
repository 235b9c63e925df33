"""The configs of UNREST's stages and the planner: model sizes, training, segmentation,
the decision model, truncated returns, the test-time predictor."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from unrest.config.options import MAX_STEPS, ConfigError, option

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

    def check(self, prefix: str) -> None:
        if self.n_embd % self.n_head:
            raise ConfigError(
                f"{prefix}n_embd: {self.n_embd} is not a multiple of n_head {self.n_head}"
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
    steps: int = option(
        0, "optimiser steps; 0 derives them from the paper's epoch rule", ge=0, le=MAX_STEPS
    )
    max_steps: int = option(
        200_000,
        "upper cap on derived steps: the epoch rule grows as the data shrinks (3,368 "
        "transitions would give the returns stage 207,830 steps); 0: no cap",
        ge=0,
        le=MAX_STEPS,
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

    def check(self, prefix: str) -> None:
        if self.min_log_var >= self.max_log_var:
            raise ConfigError(f"{prefix}min_log_var must be below max_log_var")
        if self.gpt.position_encoding == "learned" and self.label_context > self.context:
            # The models hold learned positions for `context` steps only: longer labelling
            # windows would fail after the return models had been trained.
            raise ConfigError(
                f"{prefix}label_context: {self.label_context} exceeds context {self.context}, "
                "the steps the return models hold positions for"
            )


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

    def check(self, prefix: str) -> None:
        if self.eps_quantile != -1.0 and not 0.0 < self.eps_quantile < 1.0:
            raise ConfigError(
                f"{prefix}eps_quantile: {self.eps_quantile} must be in (0, 1), "
                "or -1 to use eps as given"
            )


@dataclass(frozen=True)
class PolicyConfig:
    """The decision transformer, docs/method.md §3 (and the DT / BC baselines on the same trunk)."""

    gpt: GPTConfig = option(GPTConfig(), "trunk of the policy")
    train: TrainConfig = option(TrainConfig(n_ref=200.0), "optimisation of the policy")
    context: int = option(10, "timesteps per training window", ge=1)
    past_actions: bool = option(
        True,
        "feed the window's past actions to the policy; false reads states and returns only, "
        "the copycat fix for a history (Wen et al. 2020; results/history)",
    )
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
        "states, the IVF index above), 'ivf' (faiss's IVF-Flat, recall-calibrated; needs "
        "faiss-cpu, the 'faiss' extra, else the KD-tree), 'hnsw' (needs hnswlib), 'kdtree' "
        "(the paper's scipy cKDTree) or 'exact'",
    )
    heuristic_dims: tuple[int, ...] = option(
        (), "state dimensions the heuristic thresholds (each fitted to the labels)"
    )
    network_hidden: int = option(128, "hidden width of the classifier network", ge=1)
    network_steps: int = option(
        2000, "training steps of the classifier network", ge=1, le=MAX_STEPS
    )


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
        "episodes' uncertain-part steps under leave-episode-out flags; 1 is Algorithm 1 (every "
        "state on its own)",
        ge=0,
    )
    deterministic: bool = option(
        True,
        "take the most likely action (the paper's choice); false samples discrete actions from "
        "the policy's softmax (Box actions are always the predicted mean)",
    )
    sample_seed: int = option(0, "seed of the sampler when deterministic is false")

    def check(self, prefix: str) -> None:
        if not self.eta < 1.0:
            raise ConfigError(
                f"{prefix}eta: {self.eta} must be below 1 (its normal quantile is infinite)"
            )
