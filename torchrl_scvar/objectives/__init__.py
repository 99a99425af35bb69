"""TorchRL loss modules: the risk constraint, safe SAC and the algorithm presets."""

from torchrl_scvar.objectives.constraint import ConstrainedLoss, CostConstraint, adopt_targets
from torchrl_scvar.objectives.cost_critics import (
    CostCritic,
    EnsembleCostCritic,
    GaussianCostCritic,
    GMMCostCritic,
    ScalarCostCritic,
)
from torchrl_scvar.objectives.lagrange import LagrangeMultiplier
from torchrl_scvar.objectives.presets import (
    ALGORITHMS,
    PPO_ALGORITHMS,
    Algorithm,
    make_constraint,
    make_risk,
    make_safe_ppo_loss,
    make_safe_sac_loss,
)
from torchrl_scvar.objectives.safe_ppo import SafePPOLoss
from torchrl_scvar.objectives.safe_sac import SafeSACLoss

__all__ = [
    "ALGORITHMS",
    "Algorithm",
    "ConstrainedLoss",
    "CostConstraint",
    "CostCritic",
    "EnsembleCostCritic",
    "GMMCostCritic",
    "GaussianCostCritic",
    "LagrangeMultiplier",
    "PPO_ALGORITHMS",
    "SafePPOLoss",
    "SafeSACLoss",
    "ScalarCostCritic",
    "adopt_targets",
    "make_constraint",
    "make_risk",
    "make_safe_ppo_loss",
    "make_safe_sac_loss",
]
