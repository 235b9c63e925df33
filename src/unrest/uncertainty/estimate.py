"""u_t for every step of a dataset, in batched forward passes (docs/method.md §2).

Every step t is read from a window of up to ``context`` steps that ends at t, at the position
holding t: a causal model there has seen exactly (s_<t, a_<t) for model A and also s_t for
model S. All windows go through the ensembles in large batches; the authors' code instead ran
one timestep at a time with batch size 1 (github.com/Emiyalzn/CoRL24-UNREST, docs/method.md §2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from unrest.data.windows import PackedDataset, gather, history_index
from unrest.engine.inference import inference
from unrest.models.return_model import ReturnTransformer, mixture_moments
from unrest.uncertainty.kl import KLForm, kl_divergence


@dataclass(frozen=True, eq=False)
class UncertaintyLabels:
    """Per-step results over the flat index of a packed dataset, each ``[N]`` float64."""

    u: np.ndarray
    mean_a: np.ndarray
    var_a: np.ndarray
    mean_s: np.ndarray
    var_s: np.ndarray


def ensemble_prediction(
    model: ReturnTransformer, states: torch.Tensor, actions: torch.Tensor, read: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mixture (mean, var) ``[B]`` of an ensemble at position ``read`` [B] of each window."""
    mean, var = model.predict(states, actions, read=read)  # [K, B]
    return mixture_moments(mean, var)


def label_uncertainty(
    model_a: ReturnTransformer,
    model_s: ReturnTransformer,
    packed: PackedDataset,
    *,
    context: int,
    kl: KLForm = "correct",
    batch_size: int = 2048,
    progress: bool = False,
) -> UncertaintyLabels:
    """u_t = KL( p_S(R_t | tau_<t, s_t) || p_A(R_t | tau_<t) ) for every step."""
    device = next(model_a.parameters()).device
    windows, read_pos = history_index(packed, context)
    n = packed.n_steps
    out = {k: np.empty(n, dtype=np.float64) for k in ("u", "mean_a", "var_a", "mean_s", "var_s")}
    from tqdm.auto import tqdm

    with inference(model_a), inference(model_s):
        for lo in tqdm(
            range(0, n, batch_size), desc="uncertainty", disable=not progress, leave=False
        ):
            hi = min(lo + batch_size, n)
            sub = type(windows)(index=windows.index[lo:hi], mask=windows.mask[lo:hi])
            states = torch.from_numpy(gather(packed.states, sub)).to(device)
            actions = torch.from_numpy(gather(packed.actions, sub)).to(device)
            read = torch.from_numpy(read_pos[lo:hi]).to(device)
            mean_a, var_a = ensemble_prediction(model_a, states, actions, read)
            mean_s, var_s = ensemble_prediction(model_s, states, actions, read)
            u = kl_divergence(kl, mean_s.double(), var_s.double(), mean_a.double(), var_a.double())
            for key, value in (
                ("u", u),
                ("mean_a", mean_a),
                ("var_a", var_a),
                ("mean_s", mean_s),
                ("var_s", var_s),
            ):
                out[key][lo:hi] = value.double().cpu().numpy()
    return UncertaintyLabels(**out)


def without_empty_history(u: np.ndarray, timestep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u_t [N] with 0 at every t = 0, and the [N] bool mask of the labelled steps (t > 0).

    At t = 0 model A has seen only its start token, so the KL compares "no history" with s_0
    and would open an uncertain part at the start of every episode; the authors never label
    an empty-history step, so neither do we.
    """
    labelled = timestep > 0
    return np.where(labelled, u, 0.0), labelled


def resolve_threshold(u: np.ndarray, eps: float, quantile: float) -> float:
    """eps as given, or as a quantile of the dataset's u when ``quantile`` is in (0, 1)."""
    if 0.0 < quantile < 1.0:
        return float(np.quantile(u, quantile))
    return float(eps)
