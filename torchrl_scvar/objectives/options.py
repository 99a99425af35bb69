"""The settings of a preset's constraint that a user may change (:class:`ConstraintOptions`), and those that must
come from the task (:class:`TaskConstraint`, :func:`task_constraint`)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from torchrl_scvar._validation import check_choice, check_nonnegative_number, check_positive_int, check_probability
from torchrl_scvar.envs import EnvInfo, env_info
from torchrl_scvar.mixture import DEFAULT_MIN_SCALE
from torchrl_scvar.modules import POSITIVE_MAPS
from torchrl_scvar.objectives.constraint import DUALS, discounted_threshold
from torchrl_scvar.objectives.cost_critics import (
    REGRESSIONS,
)
from torchrl_scvar.objectives.lagrange import (
    MEASURED_SIGNALS,
)
from torchrl_scvar.objectives.presets import ACTOR_RISKS, PRESET_OPTIONS, Algorithm

__all__ = ["ConstraintOptions", "TaskConstraint", "task_constraint"]


@dataclass(frozen=True)
class ConstraintOptions:
    """The settings of a preset's constraint that a user may change, one object (the recipes fill it from their
    ``loss`` and ``network`` sections). ``None`` means the preset's own value.

    Attributes:
        alpha: the risk level (tail probability) of CVaR-type risks; None: the preset's.
        hidden: the cost critic's hidden layer sizes.
        num_components, regression, blend, num_samples, em_iters, sampling, min_scale: the GMM critic's K, its
            regression (``"parameters"``, the paper, or ``"moments"``), and Bellman-EM's beta, M, iterations and
            sampling method (:class:`~torchrl_scvar.objectives.GMMCostCritic`).
        nonnegative_loc: the GMM head's locations >= 0 (a cost return never is negative).
        positive_map: how the GMM head keeps its scales (and those locations) positive: ``"softplus"`` (the paper's
            presets) or ``"abs"``, which never saturates (:class:`~torchrl_scvar.modules.GMMHead`).

    The settings of :data:`PRESET_OPTIONS` (regression, weight_floor, reseed_dead, dual, nonnegative_loc,
    positive_map, scvar_excess) default to
    None: the preset's value (``gmm_ssac_plus`` sets them), else the paper's.
        loc_range: where the GMM head spreads its initial locations: the range of the task's discounted cost
            returns, required by the GMM presets (:func:`task_constraint` gives it for a known env; no default,
            since a range from another task leaves the critic's components where no return lies).
        compiled_em: Bellman-EM through ``torch.compile`` (:class:`~torchrl_scvar.objectives.GMMCostCritic`);
            None: on where torch can compile it (a C++ compiler for CPU kernels), with an eager fallback.
        reseed_dead: where a GMM target's lightest component is dead, split its heaviest one in its place (ours).
        ensemble_size: CAL's number of cost critics.
        ucb_k: the UCB's number of standard deviations (CAL, gmm_cal).
        weight_floor: SCVaR leaves out components lighter than this (0: the paper).
        scvar_excess: SCVaR plus the weighted excess of its components' CVaRs over d (ours; False: the paper).
        mc_samples: samples of the Monte-Carlo CVaR.
        augmented_scale: WC-SAC's damp_scale, CAL's c; None: the preset's.
        nonnegative_coefficient: clamp the actor's risk coefficient at 0; None: the preset's (CAL's official code
            clamps; WC-SAC's does not, so with a slack constraint its ``kappa - damp`` turns negative and the actor
            seeks risk: -5.5 and -35.7 measured on the two toys; ``True`` is our fix, not the official code).
        lagrange_init, fixed_lagrange: kappa at the start, and whether it stays there.
        dual: ``"batch"`` (Eq. 22, the paper), ``"statewise"`` (kappa(s) per state on the policy's actions) or
            ``"initial"`` (one kappa on the initial states' risk); see :class:`CostConstraint`.
        dual_cap, dual_warmup, dual_hidden: the state-wise multiplier's cap, warm-up (updates without a dual
            step) and network (:class:`~torchrl_scvar.objectives.lagrange.StatewiseLagrange`).
        dual_signal: what drives the multiplier: ``"critic"`` (Eq. 22, the paper) or a measured signal,
            ``"episode_cost"``, ``"pid"`` or ``"episode_risk"``
            (:class:`~torchrl_scvar.objectives.lagrange.MeasuredMultiplier`, which needs the episodic cost limit D);
            None: the preset's.
        dual_window, dual_warmup_frames: the measured signal's N episodes and the frames before lambda moves.
        normalize_actor: divide the actor's loss by 1 + its coefficient; None: the preset's.
        actor_risk: the risk measure whose gradient the actor's step follows while the constraint and its dual read
            the preset's risk (:class:`~torchrl_scvar.risk.SteeredRisk`): ``"constraint"`` (the preset's own risk,
            the paper) or a name of :data:`RISKS`, for a distributional cost critic (GMM or Gaussian); None: the
            preset's (``gmm_ssac_measured``: ``"mixture_cvar"``).
    """

    alpha: float | None = None
    hidden: tuple[int, ...] = (256, 256)
    num_components: int = 4
    regression: str | None = None
    blend: float = 0.6
    num_samples: int = 500
    em_iters: int = 1
    sampling: str = "allocate"
    min_scale: float = DEFAULT_MIN_SCALE
    loc_range: tuple[float, float] | None = None
    compiled_em: bool | None = None
    reseed_dead: bool | None = None
    nonnegative_loc: bool | None = None
    positive_map: str | None = None
    ensemble_size: int = 4
    ucb_k: float = 0.5
    weight_floor: float | None = None
    scvar_excess: bool | None = None
    mc_samples: int = 5000
    augmented_scale: float | None = None
    nonnegative_coefficient: bool | None = None
    lagrange_init: float = math.log(2.0)
    fixed_lagrange: bool = False
    dual: str | None = None
    dual_cap: float = 100.0
    dual_warmup: int = 128
    dual_hidden: tuple[int, ...] = (64, 64)
    dual_signal: str | None = None
    dual_window: int = 10
    dual_warmup_frames: int = 0
    normalize_actor: bool | None = None
    actor_risk: str | None = None

    def __post_init__(self) -> None:
        if self.regression is not None:
            check_choice(self.regression, "regression", REGRESSIONS)
        if self.dual is not None:
            check_choice(self.dual, "dual", DUALS)
        if self.positive_map is not None:
            check_choice(self.positive_map, "positive_map", POSITIVE_MAPS)
        if self.dual_signal is not None:
            check_choice(self.dual_signal, "dual_signal", ("critic", *MEASURED_SIGNALS))
        if self.actor_risk is not None:
            check_choice(self.actor_risk, "actor_risk", ACTOR_RISKS)
        check_positive_int(self.dual_window, "dual_window")
        check_positive_int(self.dual_warmup_frames, "dual_warmup_frames", minimum=0)
        if self.weight_floor is not None and not 0 <= self.weight_floor < 1:
            raise ValueError(f"weight_floor must lie in [0, 1); got {self.weight_floor}.")
        if self.dual == "statewise" and self.fixed_lagrange:
            raise ValueError("fixed_lagrange is for one kappa; dual='statewise' learns kappa(s).")
        check_positive_int(self.num_components, "num_components")
        check_positive_int(self.ensemble_size, "ensemble_size")
        if self.alpha is not None:
            check_probability(self.alpha, "alpha")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if self.loc_range is not None:
            object.__setattr__(self, "loc_range", tuple(float(value) for value in self.loc_range))

    def for_preset(self, algorithm: Algorithm) -> ConstraintOptions:
        """These options with every None of :data:`PRESET_OPTIONS` replaced by the preset's value, else the
        paper's."""
        preset = dict(algorithm.options)
        values = {
            name: preset.get(name, paper) if getattr(self, name) is None else getattr(self, name)
            for name, paper in PRESET_OPTIONS.items()
        }
        return dataclasses.replace(self, **values)


@dataclass(frozen=True)
class TaskConstraint:
    """The task-dependent settings of a constraint: what must come from the task, never from a default."""

    cost_limit: float
    """D: the episodic cost limit."""
    horizon: int
    """T: the episode length."""
    threshold: float
    """d: the per-step threshold (Eq. 19 from D, T and gamma unless given)."""
    loc_range: tuple[float, float]
    """``(0, the largest discounted cost return)``: where a GMM head spreads its initial locations."""


def task_constraint(
    env: str | EnvInfo,
    gamma: float = 0.99,
    *,
    cost_limit: float | None = None,
    horizon: int | None = None,
    threshold: float | None = None,
) -> TaskConstraint:
    """The :class:`TaskConstraint` of a known env (a name of :data:`~torchrl_scvar.envs.ENVS`, or its
    :class:`~torchrl_scvar.envs.EnvInfo`), the env's D and T unless given; what the recipes use.

    Examples:
        >>> from torchrl_scvar.objectives import task_constraint
        >>> task = task_constraint("RiskToy", gamma=0.99)
        >>> task.cost_limit, task.horizon, round(task.threshold, 4), task.loc_range
        (1.0, 10, 0.9562, (0.0, 1.25))
    """
    info = env if isinstance(env, EnvInfo) else env_info(env)
    check_probability(gamma, "gamma")
    cost_limit = info.cost_limit if cost_limit is None else check_nonnegative_number(cost_limit, "cost_limit")
    horizon = info.horizon if horizon is None else horizon
    check_positive_int(horizon, "horizon")
    threshold = discounted_threshold(cost_limit, gamma, horizon) if threshold is None else threshold
    threshold = check_nonnegative_number(threshold, "threshold")
    return TaskConstraint(cost_limit, horizon, threshold, (0.0, info.max_cost_return(gamma)))
