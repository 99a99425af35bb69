"""TorchRL environments with costs: velocity-constrained MuJoCo tasks, the Safety-Gymnasium car tasks and the
risk toy CMDPs, all made by :func:`make_env`."""

from torchrl_scvar.envs.make import (
    ENVS,
    DiscountedCostSum,
    EnvInfo,
    EpisodeCostSum,
    check_cost_spec,
    env_info,
    make_env,
)
from torchrl_scvar.envs.risk_toy import RiskToyEnv
from torchrl_scvar.envs.spread_toy import SpreadRiskToyEnv
