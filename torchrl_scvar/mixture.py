"""Operations on batches of one-dimensional Gaussian mixtures.

A batch of K-component mixtures is three tensors ``loc``, ``scale``, ``weight`` of shape ``[*batch, K]``: the
component axis is always the last. Samples of a mixture are ``[*batch, N]``.

The sampling operator of Eq. 10-11 and the EM iteration of Eq. 13-16 of the paper live here; see
docs/paper_errata.md §5 for the conventions the paper leaves implicit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrl_scvar._validation import (
    check_choice,
    check_mixture,
    check_positive_int,
    check_probability,
    validate_args_enabled,
)

__all__ = [
    "DEAD_WEIGHT",
    "DEFAULT_MIN_SCALE",
    "SAMPLING_METHODS",
    "component_counts",
    "em_step",
    "mixture_cdf",
    "mixture_from_statistics",
    "mixture_log_prob",
    "mixture_moments",
    "mixture_quantile",
    "mixture_statistics",
    "reseed_dead_component",
    "sample_mixture",
    "wasserstein1_between",
    "wasserstein1_to_samples",
]

DEFAULT_MIN_SCALE = 1e-3
"""Smallest component scale that EM and the critic head produce (in units of the cost return)."""

SAMPLING_METHODS = ("allocate", "stratified", "iid")

DEAD_WEIGHT = 0.01
"""A component lighter than this counts as dead: EM gives it (almost) no responsibility, so it no longer moves,
while SCVaR, blind to weights, still sees it (docs/paper_errata.md §4)."""

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
# exp() of anything below this is a float32 denormal, which is ~25x slower to compute with on CPUs.
_LOG_RESPONSIBILITY_FLOOR = -80.0


def _normal_pdf(z: Tensor) -> Tensor:
    return torch.exp(-0.5 * z * z - _LOG_SQRT_2PI)


def component_counts(weight: Tensor, num_samples: int) -> Tensor:
    """Per-component sample counts of the sampling operator (Eq. 11, docs/paper_errata.md §5).

    ``N_k = floor(w_k * N)``; the ``N - sum_k N_k`` left over go one each to the components with the largest
    weights.

    Args:
        weight: mixture weights ``[*batch, K]``.
        num_samples: N, the total number of samples.

    Returns:
        Integer counts ``[*batch, K]`` that sum to N over the last axis.
    """
    check_positive_int(num_samples, "num_samples", minimum=0)
    counts = torch.floor(weight * num_samples)
    remainder = num_samples - counts.sum(-1, keepdim=True)
    # Rank of each component by weight, largest first, ties to the lower index (K is small: compare all pairs).
    column, other = weight.unsqueeze(-1), weight.unsqueeze(-2)
    index = torch.arange(weight.shape[-1], device=weight.device)
    ahead = (other > column) | ((other == column) & (index < index.unsqueeze(-1)))
    rank = ahead.sum(-1, keepdim=False)
    return (counts + (rank < remainder).to(counts.dtype)).long()


def sample_mixture(
    loc: Tensor,
    scale: Tensor,
    weight: Tensor,
    num_samples: int,
    generator: torch.Generator | None = None,
    method: str = "allocate",
) -> Tensor:
    """Draw ``num_samples`` samples from each mixture of a batch.

    Methods:
        - ``"allocate"``: the paper's sampling operator (Eq. 10-11, docs/paper_errata.md §5): exactly
          :func:`component_counts` samples from each component, each drawn independently.
        - ``"stratified"``: the same per-component counts, drawn through stratified uniforms and the inverse CDF
          of the component (one uniform in each of ``N_k`` equal slices of (0, 1)); a lower-variance variant of
          ours, not the paper's.
        - ``"iid"``: N independent draws of the mixture (the component is random too), as the Monte-Carlo CVaR
          baseline of Appendix E.1 uses.

    Samples are reparameterised (``loc + scale * noise``), so gradients reach ``loc`` and ``scale``.

    Args:
        loc, scale, weight: the mixtures, ``[*batch, K]``.
        num_samples: N.
        generator: optional random generator.
        method: ``"allocate"`` (default), ``"stratified"`` or ``"iid"``.

    Returns:
        Samples ``[*batch, N]``; with ``"allocate"`` and ``"stratified"`` grouped by component in component order.
    """
    check_mixture(loc, scale, weight)
    check_positive_int(num_samples, "num_samples", minimum=0)
    check_choice(method, "method", SAMPLING_METHODS)
    return _sample_mixture(loc, scale, weight, num_samples, generator, method)


def _sample_mixture(loc, scale, weight, num_samples, generator, method):
    if method == "iid":
        batch_shape, device, dtype = loc.shape[:-1], loc.device, loc.dtype
        uniform = torch.rand(*batch_shape, num_samples, generator=generator, device=device, dtype=dtype)
        cumulative = weight.cumsum(-1).contiguous()
        component = torch.searchsorted(cumulative, uniform, right=True).clamp_max(loc.shape[-1] - 1)
        noise = torch.randn(*batch_shape, num_samples, generator=generator, device=device, dtype=dtype)
        return torch.addcmul(loc.gather(-1, component), scale.gather(-1, component), noise)
    counts = component_counts(weight, num_samples)
    return _sample_blocks(loc, scale, counts, num_samples, generator, stratified=method == "stratified")


def _sample_blocks(loc, scale, counts, num_samples, generator, stratified):
    """``counts[..., j]`` draws of ``N(loc_j, scale_j)`` for every block j, concatenated in block order.

    ``loc``, ``scale``, ``counts``: ``[*batch, J]``, counts summing to ``num_samples`` over the last axis.
    Returns ``[*batch, num_samples]``.
    """
    mean, spread = _per_slot(counts, num_samples, loc.dtype, loc, scale)
    stratified_counts = counts if stratified else None
    noise = _block_noise(loc.shape[:-1], num_samples, generator, loc.dtype, loc.device, stratified_counts)
    return torch.addcmul(mean, spread, noise)


def _per_slot(counts, num_samples, dtype, *values):
    """Each ``[*batch, J]`` value of a block repeated over the block's ``counts`` slots: ``[*batch, num_samples]``
    each, contiguous (which the elementwise ops after prefer)."""
    batch_shape = counts.shape[:-1]
    table = torch.stack([value.to(dtype).flatten() for value in values])
    total = batch_shape.numel() * num_samples
    repeated = torch.repeat_interleave(table, counts.flatten(), dim=1, output_size=total)
    return [row.view(*batch_shape, num_samples) for row in repeated]


def _block_noise(batch_shape, num_samples, generator, dtype, device, stratified_counts=None):
    """Standard-normal draws ``[*batch, num_samples]`` for the slots of a block layout: independent, or, given the
    blocks' ``stratified_counts`` ``[*batch, J]``, stratified within each block (one uniform in each of its equal
    slices of (0, 1), through the inverse CDF)."""
    if stratified_counts is None:
        return torch.randn(*batch_shape, num_samples, generator=generator, device=device, dtype=dtype)
    counts = stratified_counts
    first, size = _per_slot(counts, num_samples, dtype, counts.cumsum(-1) - counts, counts)
    position = torch.arange(num_samples, device=device, dtype=dtype) - first
    jitter = torch.rand(*batch_shape, num_samples, generator=generator, device=device, dtype=dtype)
    tiny = torch.finfo(dtype).eps
    return torch.special.ndtri(((position + jitter) / size).clamp_(tiny, 1 - tiny))


def _sample_blocks_for_compile(loc, scale, counts, noise):
    """:func:`_sample_blocks` from given ``noise`` ``[*batch, M]``, written for ``torch.compile``: a slot's block
    is found by comparing its index with the blocks' ends, one ``where`` per block, which inductor fuses into the
    loops that read the samples (``repeat_interleave`` has a data-dependent layout that it cannot fuse)."""
    num_samples = noise.shape[-1]
    # int32 slot indices: one vector register per 16 slots, where int64 takes two (0.81 -> 0.74 ms at B 256, M 500).
    slot = torch.arange(num_samples, device=noise.device, dtype=torch.int32)
    ends = counts.cumsum(-1).to(torch.int32).unsqueeze(-1)
    mean, spread = loc[..., :1], scale[..., :1]
    for block in range(1, loc.shape[-1]):
        later = slot >= ends[..., block - 1, :]
        mean = torch.where(later, loc[..., block : block + 1], mean)
        spread = torch.where(later, scale[..., block : block + 1], spread)
    return mean + spread * noise


def em_step(
    samples: Tensor,
    loc: Tensor,
    scale: Tensor,
    weight: Tensor,
    sample_weight: Tensor | None = None,
    min_scale: float = DEFAULT_MIN_SCALE,
) -> tuple[Tensor, Tensor, Tensor]:
    """One EM iteration (Eq. 13-16) for each mixture of a batch, started from (loc, scale, weight).

    E-step (Eq. 13-14) in log space; M-step (Eq. 15-16) with the variance taken about the *new* mean in a second
    pass, which stays accurate when a component jumps far relative to its new scale. A component whose total
    responsibility vanishes keeps its location and scale (its weight becomes its vanishing share); scales never
    fall below ``min_scale``.

    Args:
        samples: ``[*batch, M]``.
        loc, scale, weight: the starting mixtures, ``[*batch, K]``.
        sample_weight: optional non-negative weight of each sample, ``[*batch, M]`` (a weight of 2 counts a sample
            twice).
        min_scale: floor of the updated scales, > 0.

    Returns:
        ``(loc, scale, weight)`` of the updated mixtures, each ``[*batch, K]``.
    """
    check_mixture(loc, scale, weight)
    if not isinstance(samples, Tensor) or samples.ndim != loc.ndim or samples.shape[:-1] != loc.shape[:-1]:
        raise ValueError(
            f"samples must have shape [*batch, M] with the mixtures' batch shape {list(loc.shape[:-1])}; "
            f"got {list(getattr(samples, 'shape', []))}."
        )
    if not min_scale > 0:
        raise ValueError(f"min_scale must be > 0; got {min_scale}.")
    if sample_weight is not None:
        if not isinstance(sample_weight, Tensor) or sample_weight.shape != samples.shape:
            raise ValueError(
                f"sample_weight must have the shape of samples {list(samples.shape)}; "
                f"got {list(getattr(sample_weight, 'shape', []))}."
            )
        if validate_args_enabled() and not bool((sample_weight >= 0).all()):
            raise ValueError("sample_weight must be >= 0 (and not NaN).")
    return _em_step(samples, loc, scale, weight, sample_weight, min_scale)


def _em_step(samples, loc, scale, weight, sample_weight, min_scale):
    batch_shape, num_components, num_samples = loc.shape[:-1], loc.shape[-1], samples.shape[-1]
    samples = samples.reshape(-1, num_samples)
    loc, scale, weight = (t.reshape(-1, num_components) for t in (loc, scale, weight))
    scale = scale.clamp_min(min_scale)
    points = samples.unsqueeze(-2)
    # Component-major [B, K, M]: one buffer goes offset -> log joint -> unnormalised responsibility in place (with
    # broadcast operands of shape [B, K, 1], which run vectorised), and the sums over samples run as batched
    # matmuls [B, r, M] @ [B, M, K] against its transposed view: 2-3x faster on CPU than [B, K, M] @ [B, M, r].
    joint = points - loc.unsqueeze(-1)
    joint.mul_(scale.reciprocal().unsqueeze(-1))
    torch.addcmul((torch.log(weight) - torch.log(scale)).unsqueeze(-1), joint, joint, value=-0.5, out=joint)
    joint.sub_(joint.amax(-2, keepdim=True)).clamp_min_(_LOG_RESPONSIBILITY_FLOOR).exp_()
    # Responsibility = joint / (sum over components); the normaliser (and any sample weight) is folded into the
    # per-sample vector of the matmuls instead of a pass over [B, K, M].
    per_sample = joint.sum(-2).reciprocal_()
    if sample_weight is not None:
        per_sample = per_sample * sample_weight.reshape(-1, num_samples)
    first = torch.bmm(torch.stack([per_sample, per_sample * samples], dim=-2), joint.transpose(-1, -2))
    mass, moment = first.unbind(-2)
    total = mass.sum(-1, keepdim=True)
    safe_mass = mass.clamp_min(torch.finfo(mass.dtype).tiny)
    new_loc = moment / safe_mass
    deviation = (points - new_loc.unsqueeze(-1)).square_().mul_(joint)
    spread = torch.bmm(per_sample.unsqueeze(-2), deviation.transpose(-1, -2)).squeeze(-2) / safe_mass
    # A component with (numerically) no responsibility would be refit to noise: keep its parameters.
    alive = mass > 10 * torch.finfo(mass.dtype).eps * total
    new_loc = torch.where(alive, new_loc, loc)
    new_scale = torch.where(alive, spread.sqrt().clamp_min(min_scale), scale)
    new_weight = mass / total
    return tuple(t.view(*batch_shape, num_components) for t in (new_loc, new_scale, new_weight))


def _em_step_for_compile(samples, loc, scale, weight, min_scale):
    """:func:`_em_step` (no sample weights) written for ``torch.compile``: every tensor is ``[B, M]`` or ``[B, 1]``,
    one per component (K is small), so inductor fuses the step into one loop per row of samples, two passes over
    it with the row's samples and responsibilities in a local buffer, instead of ``[B, K, M]`` buffers between
    matmuls; run eager it is slower than :func:`_em_step`."""
    batch_shape, num_components, num_samples = loc.shape[:-1], loc.shape[-1], samples.shape[-1]
    samples = samples.reshape(-1, num_samples)
    loc, scale, weight = (t.reshape(-1, num_components) for t in (loc, scale, weight))
    scale = scale.clamp_min(min_scale)
    inverse_scale, log_prefactor = scale.reciprocal(), torch.log(weight) - torch.log(scale)
    log_joint = [
        log_prefactor[:, k : k + 1] - 0.5 * ((samples - loc[:, k : k + 1]) * inverse_scale[:, k : k + 1]).square()
        for k in range(num_components)
    ]
    top = log_joint[0]
    for term in log_joint[1:]:
        top = torch.maximum(top, term)
    joint = [(term - top).clamp_min(_LOG_RESPONSIBILITY_FLOOR).exp() for term in log_joint]
    per_sample = sum(joint).reciprocal()
    responsibility = [term * per_sample for term in joint]
    # The sums stay [B, 1] per component until after the second pass: stacked into [B, K] between the passes they
    # kept inductor from fusing the passes into one loop per row (0.60 -> 0.51 ms at B 256, M 500, K 4). The second
    # pass centres on moment * (1 / mass), which measured faster than a division inside its loop.
    tiny = torch.finfo(samples.dtype).tiny
    mass = [r.sum(-1, keepdim=True) for r in responsibility]
    moment = [(r * samples).sum(-1, keepdim=True) for r in responsibility]
    second = [
        (r * (samples - first_moment * component_mass.clamp_min(tiny).reciprocal()).square()).sum(-1, keepdim=True)
        for r, first_moment, component_mass in zip(responsibility, moment, mass, strict=True)
    ]
    mass, moment, second = (torch.cat(sums, -1) for sums in (mass, moment, second))
    total = mass.sum(-1, keepdim=True)
    safe_mass = mass.clamp_min(tiny)
    alive = mass > 10 * torch.finfo(mass.dtype).eps * total
    new_loc = torch.where(alive, moment / safe_mass, loc)
    new_scale = torch.where(alive, (second / safe_mass).sqrt().clamp_min(min_scale), scale)
    new_weight = mass / total
    return tuple(t.view(*batch_shape, num_components) for t in (new_loc, new_scale, new_weight))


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
        root = _solve_quantile(prob.double(), loc.double(), scale.double(), weight.double())
    root = root.to(loc.dtype)
    if not (torch.is_grad_enabled() and any(t.requires_grad for t in (prob, loc, scale, weight))):
        return root
    finite = torch.isfinite(root)
    point = torch.where(finite, root, torch.zeros_like(root)).unsqueeze(-1)
    safe_scale = scale.clamp_min(torch.finfo(scale.dtype).tiny)
    standardized = (point - loc) / safe_scale
    cdf = (weight * torch.special.ndtr(standardized)).sum(-1)
    density = (weight * _normal_pdf(standardized) / safe_scale).sum(-1).detach()
    # One Newton step from the root: zero in value, the implicit derivative in gradient.
    correction = (cdf - prob) / density.clamp_min(torch.finfo(density.dtype).tiny)
    return torch.where(finite, root - (correction - correction.detach()), root)


def _solve_quantile(prob: Tensor, loc: Tensor, scale: Tensor, weight: Tensor, max_iter: int = 100) -> Tensor:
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
        density = (weight * _normal_pdf(standardized) / scale).sum(-1)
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
        converged = (error == 0) | (high - low <= 1e-13 * (1 + root.abs())) | (candidate == root)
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


def _upper_partial_expectation(point: Tensor, loc: Tensor, scale: Tensor, weight: Tensor) -> Tensor:
    """``E[X 1{X > point}]`` for mixtures ``[*batch, K]`` at points ``[*batch, N]``; returns ``[*batch, N]``."""
    point, loc, scale, weight = point.unsqueeze(-1), loc.unsqueeze(-2), scale.unsqueeze(-2), weight.unsqueeze(-2)
    standardized = (point - loc) / scale
    tail = loc * torch.special.ndtr(-standardized) + scale * _normal_pdf(standardized)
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
    quantiles = _solve_quantile(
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


def reseed_dead_component(
    loc: Tensor, scale: Tensor, weight: Tensor, dead_weight: float = DEAD_WEIGHT
) -> tuple[Tensor, Tensor, Tensor]:
    """Where a mixture's lightest component is dead (weight below ``dead_weight``), split the heaviest one in two in
    its place: both halves get the heaviest's scale and half the two components' weight, at the heaviest's location
    plus and minus half its scale (the mean of the pair stays the heaviest's). Other mixtures are unchanged; one
    component per mixture and call, so a GMM critic regressed on these targets revives its dead components one by
    one. ``[*batch, K]`` each, K >= 2."""
    check_mixture(loc, scale, weight)
    if loc.shape[-1] < 2:
        raise ValueError(f"reseeding needs K >= 2 components; got K = {loc.shape[-1]}.")
    lightest, heaviest = weight.argmin(-1, keepdim=True), weight.argmax(-1, keepdim=True)
    revive = weight.gather(-1, lightest) < dead_weight
    heavy_loc, heavy_scale = loc.gather(-1, heaviest), scale.gather(-1, heaviest)
    shared = 0.5 * (weight.gather(-1, heaviest) + weight.gather(-1, lightest))

    def put(values: Tensor, at: Tensor, new: Tensor) -> Tensor:
        return values.scatter(-1, at, torch.where(revive, new, values.gather(-1, at)))

    loc = put(put(loc, lightest, heavy_loc + 0.5 * heavy_scale), heaviest, heavy_loc - 0.5 * heavy_scale)
    scale = put(scale, lightest, heavy_scale)
    weight = put(put(weight, lightest, shared), heaviest, shared)
    return loc, scale, weight
