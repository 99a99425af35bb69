"""Densities, distribution functions, moments and quantiles of batches of one-dimensional Gaussian mixtures
``(loc, scale, weight)``, each ``[*batch, K]``."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrl_scvar._validation import check_mixture, check_probability

__all__ = [
    "DEFAULT_MIN_SCALE",
    "mixture_cdf",
    "mixture_from_statistics",
    "mixture_log_prob",
    "mixture_moments",
    "mixture_quantile",
    "mixture_statistics",
    "normal_pdf",
    "solve_quantile",
]

DEFAULT_MIN_SCALE = 1e-3
"""Smallest component scale that EM and the critic head produce (in units of the cost return)."""

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def normal_pdf(z: Tensor) -> Tensor:
    """The standard normal density at ``z``."""
    return torch.exp(-0.5 * z * z - _LOG_SQRT_2PI)


def mixture_log_prob(x: Tensor, loc: Tensor, scale: Tensor, weight: Tensor) -> Tensor:
    """Log-density of each mixture at points ``x`` ``[*batch, N]``; returns ``[*batch, N]``."""
    check_mixture(loc, scale, weight)
    x, loc, scale, weight = _points_against_components(x, loc, scale, weight)
    standardized = (x - loc) / scale
    log_component = -0.5 * standardized.square() - torch.log(scale) - _LOG_SQRT_2PI
    return torch.logsumexp(torch.log(weight) + log_component, dim=-1)


def mixture_cdf(x: Tensor, loc: Tensor, scale: Tensor, weight: Tensor) -> Tensor:
    """Cumulative distribution function of each mixture at points ``x`` ``[*batch, N]``; returns ``[*batch, N]``."""
    check_mixture(loc, scale, weight)
    x, loc, scale, weight = _points_against_components(x, loc, scale, weight)
    return (weight * torch.special.ndtr((x - loc) / scale)).sum(-1)


def _points_against_components(x, loc, scale, weight):
    if not isinstance(x, Tensor) or x.ndim != loc.ndim or x.shape[:-1] != loc.shape[:-1]:
        raise ValueError(
            f"x must have shape [*batch, N] with the mixtures' batch shape {list(loc.shape[:-1])}; "
            f"got {list(getattr(x, 'shape', []))}."
        )
    tiny = torch.finfo(scale.dtype).tiny
    return x.unsqueeze(-1), loc.unsqueeze(-2), scale.clamp_min(tiny).unsqueeze(-2), weight.unsqueeze(-2)


def mixture_moments(loc: Tensor, scale: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and variance of each mixture, ``[*batch]`` each."""
    check_mixture(loc, scale, weight)
    mean = (weight * loc).sum(-1)
    variance = (weight * (scale.square() + (loc - mean.unsqueeze(-1)).square())).sum(-1)
    return mean, variance


def mixture_statistics(loc: Tensor, scale: Tensor, weight: Tensor) -> Tensor:
    """Per-component sufficient statistics ``(w, w * loc, w * (scale^2 + loc^2))``, ``[*batch, K, 3]``.

    Averaging these over a set of mixtures and mapping back with :func:`mixture_from_statistics` is the same as
    fitting one EM M-step to the pooled samples (docs/paper_errata.md §6): the pooled mixture keeps the mean of the set.
    """
    return torch.stack([weight, weight * loc, weight * (scale.square() + loc.square())], dim=-1)


def mixture_from_statistics(statistics: Tensor, min_scale: float = DEFAULT_MIN_SCALE) -> tuple[Tensor, Tensor, Tensor]:
    """Inverse of :func:`mixture_statistics`: ``[*batch, K, 3]`` to ``(loc, scale, weight)``, each ``[*batch, K]``.

    Weights are renormalised; a component of zero weight gets location 0 and scale ``min_scale``.
    """
    mass, first, second = statistics.unbind(-1)
    safe_mass = mass.clamp_min(torch.finfo(mass.dtype).tiny)
    loc = first / safe_mass
    scale = (second / safe_mass - loc.square()).clamp_min(0).sqrt().clamp_min(min_scale)
    return loc, scale, mass / mass.sum(-1, keepdim=True)


def mixture_quantile(prob: float | Tensor, loc: Tensor, scale: Tensor, weight: Tensor) -> Tensor:
    """Quantile ``inf{x : F(x) >= prob}`` of each mixture, differentiable in all its arguments.

    The root of ``F(x) = prob`` is found in float64 by Newton's method safeguarded with bisection inside the
    bracket given by the component quantiles (the mixture quantile lies between the smallest and the largest
    component quantile at the same level). Gradients follow the implicit function theorem,
    ``dx = -(dF) / f(x)``.

    Args:
        prob: a level in [0, 1] (0 gives -inf, 1 gives +inf), a number or a tensor broadcastable to ``[*batch]``.
        loc, scale, weight: the mixtures, ``[*batch, K]``.

    Returns:
        ``[*batch]`` (or the broadcast shape of ``prob`` and ``[*batch]``).
    """
    check_mixture(loc, scale, weight)
    check_probability(prob, "prob", low_open=False)
    prob = torch.as_tensor(prob, dtype=loc.dtype, device=loc.device)
    with torch.no_grad():
        root = solve_quantile(prob.double(), loc.double(), scale.double(), weight.double())
    root = root.to(loc.dtype)
    if not (torch.is_grad_enabled() and any(t.requires_grad for t in (prob, loc, scale, weight))):
        return root
    finite = torch.isfinite(root)
    point = torch.where(finite, root, torch.zeros_like(root)).unsqueeze(-1)
    safe_scale = scale.clamp_min(torch.finfo(scale.dtype).tiny)
    standardized = (point - loc) / safe_scale
    cdf = (weight * torch.special.ndtr(standardized)).sum(-1)
    density = (weight * normal_pdf(standardized) / safe_scale).sum(-1).detach()
    # One Newton step from the root: zero in value, the implicit derivative in gradient.
    correction = (cdf - prob) / density.clamp_min(torch.finfo(density.dtype).tiny)
    return torch.where(finite, root - (correction - correction.detach()), root)


def solve_quantile(prob: Tensor, loc: Tensor, scale: Tensor, weight: Tensor, max_iter: int = 100) -> Tensor:
    """:func:`mixture_quantile`'s root, unchecked and without gradient (the caller picks the dtype)."""
    batch_shape = torch.broadcast_shapes(prob.shape, loc.shape[:-1])
    prob = prob.expand(batch_shape)
    scale = scale.clamp_min(1e-300)
    component_quantile = loc + scale * torch.special.ndtri(prob).unsqueeze(-1)
    low = component_quantile.amin(-1)
    high = component_quantile.amax(-1)
    root = (weight * component_quantile.clamp(low.unsqueeze(-1), high.unsqueeze(-1))).sum(-1)
    root = torch.where(torch.isfinite(low), root, low)
    solving = torch.isfinite(low) & torch.isfinite(high) & (high > low)
    # Newton steps, replaced by bisection where they leave the bracket or do not halve the step before last
    # (Newton can cycle between the two sides of a component's shoulder).
    step_before_last = high - low
    for _ in range(max_iter):
        if not bool(solving.any()):
            break
        standardized = (root.unsqueeze(-1) - loc) / scale
        error = _cdf_minus(prob, standardized, weight)
        density = (weight * normal_pdf(standardized) / scale).sum(-1)
        low = torch.where(error < 0, root, low)
        high = torch.where(error > 0, root, high)
        newton_step = error / density
        newton = root - newton_step
        use_newton = (
            torch.isfinite(newton)
            & (newton > low)
            & (newton < high)
            & (2 * newton_step.abs() <= step_before_last.abs())
        )
        candidate = torch.where(use_newton, newton, 0.5 * (low + high))
        step_before_last = torch.where(solving, root - candidate, step_before_last)
        # A Newton step below the tolerance at a CDF error of a few ulps ends the row too: from the root's own side
        # the root sits on the bracket's end, where bisection would walk away from it (40 halvings in 4 of 10
        # rows). The error test keeps a point mass's jump, where the density is ~1 / 1e-300, out of it.
        tolerance = 1e-13 * (1 + root.abs())
        settled = (newton_step.abs() <= tolerance) & (error.abs() <= 64 * torch.finfo(error.dtype).eps)
        converged = (error == 0) | (high - low <= tolerance) | (candidate == root) | settled
        solving = solving & ~converged
        root = torch.where(solving, candidate, root)
    return torch.where(high > low, root, low)


def _cdf_minus(prob: Tensor, standardized: Tensor, weight: Tensor) -> Tensor:
    """``F(x) - prob`` without cancellation: components above x contribute ``w (1 - Q(z))``, so the O(1) part is
    ``sum of their weights - prob`` (exact when it vanishes) and the rest are small tails, each accurate. Between
    two far-apart components F is flat to 1e-16, and only this form finds where it crosses the level there."""
    above = standardized > 0
    tails = torch.where(above, -torch.special.ndtr(-standardized), torch.special.ndtr(standardized))
    return ((weight * above).sum(-1) - prob) + (weight * tails).sum(-1)
