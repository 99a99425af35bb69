"""torchrl-scvar: risk-aware safe reinforcement learning for TorchRL.

GMM safety critics fitted by Bellman-EM targets, the SCVaR risk measure, GMM-SSAC / GMM-SPPO and the standard
safe-RL baselines on one code path.
"""

from torchrl_scvar._validation import set_validate_args
from torchrl_scvar.bellman_em import BellmanEMEstimator, bellman_em_target, blend_sizes
from torchrl_scvar.mixture import (
    DEAD_WEIGHT,
    DEFAULT_MIN_SCALE,
    component_counts,
    em_step,
    mixture_cdf,
    mixture_from_statistics,
    mixture_log_prob,
    mixture_moments,
    mixture_quantile,
    mixture_statistics,
    reseed_dead_component,
    sample_mixture,
    wasserstein1_between,
    wasserstein1_to_samples,
)

# Last: the objectives import the math above.
from torchrl_scvar.objectives.constraint import discounted_threshold  # noqa: E402
from torchrl_scvar.risk import (
    CVaRBound,
    Expectation,
    GaussianCVaR,
    MaxRisk,
    MixtureCVaR,
    MonteCarloCVaR,
    RiskMeasure,
    SCVaR,
    SteeredRisk,
    UpperConfidenceBound,
    cvar_bound,
    gaussian_cvar,
    gaussian_cvar_factor,
    mixture_cvar,
    mixture_excess,
    mixture_var,
    monte_carlo_cvar,
    scvar,
)

__version__ = "0.1.0"
