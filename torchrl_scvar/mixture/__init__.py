"""Operations on batches of one-dimensional Gaussian mixtures.

A batch of K-component mixtures is three tensors ``loc``, ``scale``, ``weight`` of shape ``[*batch, K]``: the
component axis is always the last. Samples of a mixture are ``[*batch, N]``.

- :mod:`~torchrl_scvar.mixture.sampling`: the sampling operator of Eq. 10-11 and its variants;
- :mod:`~torchrl_scvar.mixture.em`: the EM iteration of Eq. 13-16, and the revival of dead components;
- :mod:`~torchrl_scvar.mixture.density`: densities, CDFs, moments, quantiles;
- :mod:`~torchrl_scvar.mixture.distance`: Wasserstein-1 distances.

docs/paper_errata.md §5 gives the conventions the paper leaves implicit.
"""

from torchrl_scvar.mixture.density import (
    DEFAULT_MIN_SCALE,
    mixture_cdf,
    mixture_from_statistics,
    mixture_log_prob,
    mixture_moments,
    mixture_quantile,
    mixture_statistics,
)
from torchrl_scvar.mixture.distance import wasserstein1_between, wasserstein1_to_samples
from torchrl_scvar.mixture.em import DEAD_WEIGHT, em_step, reseed_dead_component
from torchrl_scvar.mixture.sampling import SAMPLING_METHODS, component_counts, sample_mixture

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
