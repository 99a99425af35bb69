"""TorchRL loss modules: the risk constraint, safe SAC and PPO, any TorchRL loss constrained, and the presets."""

from torchrl_scvar.objectives.build import (
    constraint_threshold,
    make_constraint,
    make_risk,
    make_safe_ppo_loss,
    make_safe_sac_loss,
)
from torchrl_scvar.objectives.constrained import ConstrainedLoss, constrained
from torchrl_scvar.objectives.constraint import DUALS, CostConstraint, discounted_threshold
from torchrl_scvar.objectives.cost_critics import (
    REGRESSIONS,
    CostCritic,
    EnsembleCostCritic,
    GaussianCostCritic,
    GMMCostCritic,
    QuantileCostCritic,
    ScalarCostCritic,
)
from torchrl_scvar.objectives.cppo import CPPOLoss
from torchrl_scvar.objectives.cvar_cpo import CVaRCPOLoss
from torchrl_scvar.objectives.host import ConstraintHost
from torchrl_scvar.objectives.lagrange import (
    MEASURED_SIGNALS,
    LagrangeMultiplier,
    MeasuredMultiplier,
    StatewiseLagrange,
)
from torchrl_scvar.objectives.options import ConstraintOptions, TaskConstraint, task_constraint
from torchrl_scvar.objectives.presets import ALGORITHMS, PPO_ALGORITHMS, Algorithm
from torchrl_scvar.objectives.safe_ppo import DUAL_SIGNALS, SafePPOLoss
from torchrl_scvar.objectives.safe_sac import SafeSACLoss
from torchrl_scvar.objectives.sdac import SDACLoss
from torchrl_scvar.objectives.sdpo import SDPOLoss
from torchrl_scvar.objectives.srcpo import SRCPOLoss

__all__ = [
    "ALGORITHMS",
    "Algorithm",
    "CPPOLoss",
    "CVaRCPOLoss",
    "ConstrainedLoss",
    "constraint_threshold",
    "ConstraintHost",
    "ConstraintOptions",
    "CostConstraint",
    "CostCritic",
    "DUALS",
    "DUAL_SIGNALS",
    "EnsembleCostCritic",
    "GMMCostCritic",
    "GaussianCostCritic",
    "LagrangeMultiplier",
    "MEASURED_SIGNALS",
    "MeasuredMultiplier",
    "PPO_ALGORITHMS",
    "QuantileCostCritic",
    "REGRESSIONS",
    "SafePPOLoss",
    "SafeSACLoss",
    "SDACLoss",
    "SDPOLoss",
    "SRCPOLoss",
    "StatewiseLagrange",
    "ScalarCostCritic",
    "TaskConstraint",
    "constrained",
    "discounted_threshold",
    "make_constraint",
    "make_risk",
    "make_safe_ppo_loss",
    "make_safe_sac_loss",
    "task_constraint",
]
