"""Wasserstein-1 distances of batches of one-dimensional Gaussian mixtures ``(loc, scale, weight)``, each
``[*batch, K]``: to the empirical law of samples, and between two batches."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrl_scvar._validation import check_mixture, check_positive_int
from torchrl_scvar.mixture.density import mixture_cdf, normal_pdf, solve_quantile

__all__ = ["wasserstein1_between", "wasserstein1_to_samples"]


def _upper_partial_expectation(point: Tensor, loc: Tensor, scale: Tensor, weight: Tensor) -> Tensor:
    """``E[X 1{X > point}]`` for mixtures ``[*batch, K]`` at points ``[*batch, N]``; returns ``[*batch, N]``."""
    point, loc, scale, weight = point.unsqueeze(-1), loc.unsqueeze(-2), scale.unsqueeze(-2), weight.unsqueeze(-2)
    standardized = (point - loc) / scale
    tail = loc * torch.special.ndtr(-standardized) + scale * normal_pdf(standardized)
    # At -inf: loc * 1 + scale * 0; at +inf: 0. Written out so that inf * 0 never appears.
    tail = torch.where(torch.isneginf(point), loc, torch.where(torch.isposinf(point), torch.zeros_like(tail), tail))
    return (weight * tail).sum(-1)


@torch.no_grad()
def wasserstein1_to_samples(loc: Tensor, scale: Tensor, weight: Tensor, samples: Tensor) -> Tensor:
    """Exact 1-D Wasserstein-1 distance between each mixture and the empirical law of its samples.

    ``W1 = int_0^1 |Q(u) - Q_n(u)| du``, split at the mixture quantiles ``Q(i / n)`` and at ``F(y_i)``, where the
    pieces have closed forms (partial expectations of Gaussians). Computed in float64.

    Args:
        loc, scale, weight: the mixtures, ``[*batch, K]``.
        samples: ``[*batch, n]``.

    Returns:
        ``[*batch]``.
    """
    check_mixture(loc, scale, weight)
    if samples.ndim != loc.ndim or samples.shape[:-1] != loc.shape[:-1]:
        raise ValueError(
            f"samples must have shape [*batch, n] with the mixtures' batch shape {list(loc.shape[:-1])}; "
            f"got {list(samples.shape)}."
        )
    loc, scale, weight = loc.double(), scale.double().clamp_min(1e-300), weight.double()
    sorted_samples = samples.double().sort(-1).values
    n = sorted_samples.shape[-1]
    levels = torch.arange(n + 1, dtype=torch.float64, device=loc.device) / n
    expand = (*loc.shape[:-1], 1, loc.shape[-1])
    quantiles = solve_quantile(
        levels.expand(*loc.shape[:-1], n + 1),
        loc.unsqueeze(-2).expand(expand),
        scale.unsqueeze(-2).expand(expand),
        weight.unsqueeze(-2).expand(expand),
    )
    quantiles[..., 0], quantiles[..., -1] = -math.inf, math.inf
    low_level, high_level = levels[:-1], levels[1:]
    cdf = (
        weight.unsqueeze(-2)
        * torch.special.ndtr((sorted_samples.unsqueeze(-1) - loc.unsqueeze(-2)) / scale.unsqueeze(-2))
    ).sum(-1)
    level = torch.minimum(torch.maximum(cdf, low_level), high_level)
    point = torch.minimum(torch.maximum(sorted_samples, quantiles[..., :-1]), quantiles[..., 1:])
    tail_at_point = _upper_partial_expectation(point, loc, scale, weight)
    tail_at_quantiles = _upper_partial_expectation(quantiles, loc, scale, weight)
    pieces = (
        sorted_samples * (2 * level - low_level - high_level)
        + 2 * tail_at_point
        - tail_at_quantiles[..., :-1]
        - tail_at_quantiles[..., 1:]
    )
    return pieces.sum(-1).clamp_min(0)


@torch.no_grad()
def wasserstein1_between(
    loc: Tensor,
    scale: Tensor,
    weight: Tensor,
    other_loc: Tensor,
    other_scale: Tensor,
    other_weight: Tensor,
    num_points: int = 8193,
) -> Tensor:
    """1-D Wasserstein-1 distance ``int |F_a(x) - F_b(x)| dx`` between two batches of mixtures ``[*batch, K]``.

    The integral runs by the trapezoid rule over ``num_points`` points spanning both mixtures' components to
    +-10 scales (float64); with the default grid the relative error is about 1e-6.

    Returns:
        ``[*batch]``.
    """
    check_mixture(loc, scale, weight)
    check_mixture(other_loc, other_scale, other_weight, prefix="other_")
    if loc.shape[:-1] != other_loc.shape[:-1]:
        raise ValueError(
            f"both mixtures must share the batch shape; got {list(loc.shape)} and {list(other_loc.shape)}."
        )
    check_positive_int(num_points, "num_points", minimum=3)
    first = [t.double() for t in (loc, scale, weight)]
    second = [t.double() for t in (other_loc, other_scale, other_weight)]
    low = torch.minimum((first[0] - 10 * first[1]).amin(-1), (second[0] - 10 * second[1]).amin(-1))
    high = torch.maximum((first[0] + 10 * first[1]).amax(-1), (second[0] + 10 * second[1]).amax(-1))
    steps = torch.linspace(0, 1, num_points, dtype=torch.float64, device=loc.device)
    grid = low.unsqueeze(-1) + (high - low).unsqueeze(-1) * steps
    gap = (mixture_cdf(grid, *first) - mixture_cdf(grid, *second)).abs()
    return torch.trapezoid(gap, grid, dim=-1)
