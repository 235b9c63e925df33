"""KL between Gaussians: the correct form and the authors' form (docs/method.md §2, §6)."""

from __future__ import annotations

from typing import Literal

import torch

KLForm = Literal["correct", "authors"]


def gaussian_kl(
    mean_p: torch.Tensor, var_p: torch.Tensor, mean_q: torch.Tensor, var_q: torch.Tensor
) -> torch.Tensor:
    """KL( N(mean_p, var_p) || N(mean_q, var_q) ), elementwise, >= 0.

    = log(sd_q / sd_p) + (var_p + (mean_p - mean_q)^2) / (2 var_q) - 1/2
    """
    return (
        0.5 * (torch.log(var_q) - torch.log(var_p))
        + (var_p + (mean_p - mean_q) ** 2) / (2.0 * var_q)
        - 0.5
    )


def authors_kl(
    mean_p: torch.Tensor, var_p: torch.Tensor, mean_q: torch.Tensor, var_q: torch.Tensor
) -> torch.Tensor:
    """The authors' form: variances passed where the formula expects standard deviations.

    Deviation note: github.com/Emiyalzn/CoRL24-UNREST computes
    log(var_q / var_p) + (var_p^2 + (mean_p - mean_q)^2) / (2 var_q^2) - 1/2, which inflates
    large divergences and is not invariant to the return scale. Their eps = 3.0 was tuned on
    it; kept only as a named option (``segmentation.kl = "authors"``).
    """
    return (
        torch.log(var_q)
        - torch.log(var_p)
        + (var_p**2 + (mean_p - mean_q) ** 2) / (2.0 * var_q**2)
        - 0.5
    )


def kl_divergence(
    form: KLForm,
    mean_p: torch.Tensor,
    var_p: torch.Tensor,
    mean_q: torch.Tensor,
    var_q: torch.Tensor,
) -> torch.Tensor:
    if form == "correct":
        return gaussian_kl(mean_p, var_p, mean_q, var_q)
    if form == "authors":
        return authors_kl(mean_p, var_p, mean_q, var_q)
    raise ValueError(f"unknown KL form {form!r}")
