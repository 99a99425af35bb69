"""The EM iteration of Eq. 13-16 for batches of one-dimensional Gaussian mixtures ``(loc, scale, weight)``, each
``[*batch, K]``, fitted to samples ``[*batch, M]``, and the revival of dead components.

:func:`em_step` checks its input; ``em_step_unchecked`` and ``em_step_for_compile`` do not, for
:mod:`torchrl_scvar.bellman_em`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrl_scvar._validation import check_mixture, validate_args_enabled
from torchrl_scvar.mixture.density import DEFAULT_MIN_SCALE

__all__ = ["DEAD_WEIGHT", "em_step", "em_step_for_compile", "em_step_unchecked", "reseed_dead_component"]

DEAD_WEIGHT = 0.01
"""A component lighter than this counts as dead: EM gives it (almost) no responsibility, so it no longer moves,
while SCVaR, blind to weights, still sees it (docs/paper_errata.md §4)."""

# exp() of anything below this is a float32 denormal, which is ~25x slower to compute with on CPUs.
_LOG_RESPONSIBILITY_FLOOR = -80.0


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
    return em_step_unchecked(samples, loc, scale, weight, sample_weight, min_scale)


def em_step_unchecked(samples, loc, scale, weight, sample_weight, min_scale):
    """:func:`em_step` without its checks."""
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


def em_step_for_compile(samples, loc, scale, weight, min_scale):
    """:func:`em_step_unchecked` (no sample weights) written for ``torch.compile``: every tensor is ``[B, M]`` or
    ``[B, 1]``, one per component (K is small), so inductor fuses the step into one loop per row of samples, two
    passes over it with the row's samples and responsibilities in a local buffer, instead of ``[B, K, M]`` buffers
    between matmuls; run eager it is slower than :func:`em_step_unchecked`."""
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
