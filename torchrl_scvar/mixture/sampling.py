"""The sampling operator of Eq. 10-11 (docs/paper_errata.md §5) and its variants, for batches of one-dimensional
Gaussian mixtures ``(loc, scale, weight)``, each ``[*batch, K]``; samples are ``[*batch, N]``.

:func:`sample_mixture` checks its input; the kernels after it (``sample_unchecked``, ``sample_blocks``,
``block_noise``, ``sample_blocks_for_compile``) do not, for :mod:`torchrl_scvar.bellman_em`, whose inputs come
from heads valid by construction.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrl_scvar._validation import check_choice, check_mixture, check_positive_int

__all__ = [
    "SAMPLING_METHODS",
    "block_noise",
    "component_counts",
    "sample_blocks",
    "sample_blocks_for_compile",
    "sample_mixture",
    "sample_unchecked",
]

SAMPLING_METHODS = ("allocate", "stratified", "iid")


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
    return sample_unchecked(loc, scale, weight, num_samples, generator, method)


def sample_unchecked(loc, scale, weight, num_samples, generator, method):
    """:func:`sample_mixture` without its checks."""
    if method == "iid":
        batch_shape, device, dtype = loc.shape[:-1], loc.device, loc.dtype
        uniform = torch.rand(*batch_shape, num_samples, generator=generator, device=device, dtype=dtype)
        cumulative = weight.cumsum(-1).contiguous()
        component = torch.searchsorted(cumulative, uniform, right=True).clamp_max(loc.shape[-1] - 1)
        noise = torch.randn(*batch_shape, num_samples, generator=generator, device=device, dtype=dtype)
        return torch.addcmul(loc.gather(-1, component), scale.gather(-1, component), noise)
    counts = component_counts(weight, num_samples)
    return sample_blocks(loc, scale, counts, num_samples, generator, stratified=method == "stratified")


def sample_blocks(loc, scale, counts, num_samples, generator, stratified):
    """``counts[..., j]`` draws of ``N(loc_j, scale_j)`` for every block j, concatenated in block order.

    ``loc``, ``scale``, ``counts``: ``[*batch, J]``, counts summing to ``num_samples`` over the last axis.
    Returns ``[*batch, num_samples]``.
    """
    mean, spread = _per_slot(counts, num_samples, loc.dtype, loc, scale)
    stratified_counts = counts if stratified else None
    noise = block_noise(loc.shape[:-1], num_samples, generator, loc.dtype, loc.device, stratified_counts)
    return torch.addcmul(mean, spread, noise)


def _per_slot(counts, num_samples, dtype, *values):
    """Each ``[*batch, J]`` value of a block repeated over the block's ``counts`` slots: ``[*batch, num_samples]``
    each, contiguous (which the elementwise ops after prefer)."""
    batch_shape = counts.shape[:-1]
    table = torch.stack([value.to(dtype).flatten() for value in values])
    total = batch_shape.numel() * num_samples
    repeated = torch.repeat_interleave(table, counts.flatten(), dim=1, output_size=total)
    return [row.view(*batch_shape, num_samples) for row in repeated]


def block_noise(batch_shape, num_samples, generator, dtype, device, stratified_counts=None):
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


def sample_blocks_for_compile(loc, scale, counts, noise):
    """:func:`sample_blocks` from given ``noise`` ``[*batch, M]``, written for ``torch.compile``: a slot's block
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
