"""Product-of-Experts fusion of per-view posteriors (paper eq. 4 and the V2 rule).

Views are an axis of the tensors (never a Python list); `mask` (..., V) of booleans drops missing
cameras, so a camera absent at run time is simply left out of the product. At least one view must be
present wherever a fusion is asked for.
"""

from __future__ import annotations

import torch

from mvd_pipeline.errors import UserError


def check_view_mask(mask: torch.Tensor) -> None:
    """A UserError unless every sample of a (..., V) camera mask has a camera present.

    One host sync; only paid when a mask is given (run-time missing cameras), never in the
    maskless training path."""
    if not bool(mask.any(dim=-1).all()):
        raise UserError("view_mask has a sample with no camera present; at least one camera is needed")


def fuse_gaussian_experts(
    mean: torch.Tensor, std: torch.Tensor, mask: torch.Tensor | None = None, check: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Precision-weighted product of V Gaussian experts, on (..., V, D) tensors.

    mean_V = sum_v mean_v / std_v^2 / sum_v 1 / std_v^2 and var_V = 1 / sum_v 1 / std_v^2.
    Computed in log-precision: the weights are a softmax over views of -2 log std, and the fused
    log-precision is their logsumexp, so neither tiny nor huge stds overflow.
    """
    log_precision = -2.0 * torch.log(std)
    if mask is not None:
        if check:
            check_view_mask(mask)
        log_precision = log_precision.masked_fill(~mask[..., None], float("-inf"))
    total = torch.logsumexp(log_precision, dim=-2)  # (..., D)
    weights = torch.exp(log_precision - total.unsqueeze(-2))  # softmax over views, 0 where masked
    fused_mean = (weights * mean).sum(dim=-2)
    fused_std = torch.exp(-0.5 * total)
    return fused_mean, fused_std


CATEGORICAL_RULES = ("mean", "product")


def fuse_categorical_experts(
    probs: torch.Tensor, mask: torch.Tensor | None = None, check: bool = True, rule: str = "mean"
) -> torch.Tensor:
    """Fuse the class probabilities of V experts, on (..., V, N, C) tensors.

    rule "mean": their average (the paper's V2 rule). "product": the normalised product
    p ~ prod_v p_v, a softmax over the summed log-probabilities: a true product of experts, as the
    Gaussian rule is, so a view that is sure of a class is not diluted by one that cannot see it.
    A masked view contributes nothing (factor 1 in the product, weight 0 in the mean).
    """
    if rule not in CATEGORICAL_RULES:
        raise ValueError(f"unknown categorical fusion rule {rule!r}; known: {', '.join(CATEGORICAL_RULES)}")
    if mask is not None and check:
        check_view_mask(mask)
    if rule == "product":
        log_probs = torch.log(probs)
        if mask is not None:
            log_probs = log_probs.masked_fill(~mask[..., None, None], 0.0)
        return torch.softmax(log_probs.sum(dim=-3), dim=-1)
    if mask is None:
        return probs.mean(dim=-3)
    weights = mask.to(probs.dtype)[..., None, None]
    return (probs * weights).sum(dim=-3) / weights.sum(dim=-3).clamp(min=1.0)
