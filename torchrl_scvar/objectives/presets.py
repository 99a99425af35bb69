"""Every algorithm of the paper as one preset name on one code path: they differ only in the cost critic, the
risk measure and the dual update.

================== ============ ================================ ==================================================
name               cost critic  risk                             dual / actor coefficient
================== ============ ================================ ==================================================
sac                none         none                             none (plain SAC)
sac_lag            scalar TD    expectation                      kappa (softplus)
sac_pid            scalar TD    expectation                      PID lambda on measured episode costs (OmniSafe)
wcsac              Gaussian     Gaussian CVaR (alpha 0.5)        kappa - damp, damp_scale 10 (official defaults)
cal                ensemble 4   UCB mean + 0.5 std               max(0, lambda + 10 (UCB - d)), lambda = exp(p)
gmm_ssac           GMM (K = 4)  SCVaR (alpha 0.5)                kappa (softplus)
gmm_sac_lag        GMM          expectation of the mixture       kappa
gmm_cal            GMM          mean + 0.5 std of the mixture    CAL's
gmm_mc_cvar        GMM          Monte-Carlo CVaR (5000 samples)  kappa
gmm_mixture_cvar   GMM          exact mixture CVaR               kappa
gmm_max_cvar       GMM          max(SCVaR, mixture CVaR)         kappa
gmm_adaptive_alpha GMM          SCVaR at alpha(s) from the actor kappa
gmm_ssac_plus      GMM          SCVaR + its excess over d        kappa(s), state-wise (ours; see below)
gmm_ssac_measured  GMM          SCVaR + its excess over d        lambda (measured CVaR of episode costs) + kappa(s)
================== ============ ================================ ==================================================

Every constrained preset takes ``dual_signal`` (:class:`ConstraintOptions`): ``"critic"`` (the multiplier learns
from the cost critic on replay pairs, Eq. 22: the paper's presets' default) or a measured signal, the undiscounted
cost of the last N finished training episodes (:class:`~torchrl_scvar.objectives.lagrange.MeasuredMultiplier`):
``"episode_cost"`` (OmniSafe's SAC-Lag), ``"pid"`` (the PID Lagrangian) or ``"episode_risk"`` (ours: the preset's
risk measure read on the measured costs).

``gmm_ssac_measured`` is ours too, the successor of ``gmm_ssac_plus``: its options, with a measured multiplier
lambda on the empirical CVaR_alpha of the last 10 training episodes' costs against D (``dual_signal=
"episode_risk"``) beside the critic's kappa(s) (the actor's coefficient is ``lambda + kappa(s)``), the actor's
step along the exact mixture CVaR's gradient (``actor_risk="mixture_cvar"``: SCVaR's own slope in the action is
fit noise where every action reaches the catastrophe, :class:`~torchrl_scvar.risk.SteeredRisk`), and the actor's
loss divided by 1 + coefficient.

``gmm_ssac_plus`` is ours, not the paper's: GMM-SSAC with the fixes of the toy study (a state-wise dual on the
policy's actions, a weight floor of 0.02, dead components reseeded, the moments regression, non-negative
locations through a non-saturating head, and SCVaR plus the weighted excess of the component CVaRs over d, which
has SCVaR's feasible set and a direction where every action violates: :func:`~torchrl_scvar.risk.scvar`). It is a
candidate, not a recommendation: docs/toy_demo.md (five seeds on three toys) and docs/losses.md (HopperVelocity)
say where it stands.

PPO presets (:data:`PPO_ALGORITHMS`, cost critics over states, :mod:`~torchrl_scvar.objectives.safe_ppo`): ``ppo``,
``ppo_lag`` (scalar value, expectation), ``cvar_ppo`` (Gaussian critic, Gaussian CVaR) and ``gmm_sppo`` (GMM critic,
SCVaR). The paper's other PPO baselines (CPPO, CVaR-CPO, SDAC, SDPO, SRCPO) are not implemented.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.objectives.utils import ValueEstimators

from torchrl_scvar._validation import check_choice, check_nonnegative_number, check_positive_int, check_probability
from torchrl_scvar.envs import EnvInfo, env_info
from torchrl_scvar.mixture import DEFAULT_MIN_SCALE
from torchrl_scvar.modules import POSITIVE_MAPS, make_cost_critic
from torchrl_scvar.objectives.constraint import DUALS, CostConstraint, discounted_threshold
from torchrl_scvar.objectives.cost_critics import (
    REGRESSIONS,
    EnsembleCostCritic,
    GaussianCostCritic,
    GMMCostCritic,
    ScalarCostCritic,
)
from torchrl_scvar.objectives.lagrange import (
    MEASURED_SIGNALS,
    LagrangeMultiplier,
    MeasuredMultiplier,
    StatewiseLagrange,
)
from torchrl_scvar.objectives.safe_ppo import DUAL_SIGNALS, SafePPOLoss
from torchrl_scvar.objectives.safe_sac import SafeSACLoss
from torchrl_scvar.risk import (
    Expectation,
    GaussianCVaR,
    MaxRisk,
    MixtureCVaR,
    MonteCarloCVaR,
    RiskMeasure,
    SCVaR,
    SteeredRisk,
    UpperConfidenceBound,
)

__all__ = [
    "ALGORITHMS",
    "ConstraintOptions",
    "PPO_ALGORITHMS",
    "Algorithm",
    "TaskConstraint",
    "make_constraint",
    "make_risk",
    "make_safe_ppo_loss",
    "make_safe_sac_loss",
    "task_constraint",
]

RISKS = ("expectation", "gaussian_cvar", "scvar", "mixture_cvar", "mc_cvar", "ucb", "max_scvar_mixture_cvar")
TAIL_RISKS = ("gaussian_cvar", "scvar", "mixture_cvar", "mc_cvar", "max_scvar_mixture_cvar")
"""The risks with a tail level alpha."""
ACTOR_RISKS = ("constraint", *RISKS)
"""What the actor's step may follow: the constraint's own risk, or another measure (:class:`SteeredRisk`)."""


@dataclass(frozen=True)
class Algorithm:
    """What distinguishes one algorithm from another."""

    description: str
    cost_critic: str | None = None
    risk: str | None = None
    alpha: float | None = None
    lagrange: str = "softplus"
    augmented_scale: float = 0.0
    nonnegative_coefficient: bool = False
    adaptive_risk_level: bool = False
    options: tuple[tuple[str, object], ...] = ()
    """The preset's own values of the :data:`PRESET_OPTIONS` of :class:`ConstraintOptions` (the paper's
    elsewhere); a user's explicit value wins."""

    @property
    def constrained(self) -> bool:
        return self.cost_critic is not None


# gmm_ssac_plus's fixes of the toy study (ours), which gmm_ssac_measured keeps.
_PLUS_OPTIONS = (
    ("dual", "statewise"),
    ("weight_floor", 0.02),
    ("reseed_dead", True),
    ("regression", "moments"),
    ("nonnegative_loc", True),
    ("positive_map", "abs"),
    ("scvar_excess", True),
)

ALGORITHMS: dict[str, Algorithm] = {
    "sac": Algorithm("SAC without a cost term"),
    "sac_lag": Algorithm("SAC-Lag: scalar TD cost critic, expected cost", "scalar", "expectation"),
    "sac_pid": Algorithm(
        "SAC-PID (OmniSafe's SACPID): SAC-Lag's critic, a PID Lagrangian on the measured cost of the last 10 "
        "training episodes, the actor's loss divided by 1 + lambda",
        "scalar",
        "expectation",
        options=(("dual_signal", "pid"), ("normalize_actor", True)),
    ),
    "wcsac": Algorithm(
        "WC-SAC: Gaussian cost critic (mean and variance), Gaussian CVaR",
        "gaussian",
        "gaussian_cvar",
        alpha=0.5,
        augmented_scale=10.0,
    ),
    "cal": Algorithm(
        "CAL: ensemble of cost critics, UCB, conservative augmented Lagrangian",
        "ensemble",
        "ucb",
        lagrange="exp",
        augmented_scale=10.0,
        nonnegative_coefficient=True,
    ),
    "gmm_ssac": Algorithm("GMM-SSAC: GMM safety critic, SCVaR", "gmm", "scvar", alpha=0.5),
    "gmm_sac_lag": Algorithm("GMM-SAC-Lag: GMM critic, expectation of the mixture (App. E.2)", "gmm", "expectation"),
    "gmm_cal": Algorithm(
        "GMM-CAL: GMM critic, mean + k std of the mixture, CAL's dual (App. E.2)",
        "gmm",
        "ucb",
        lagrange="exp",
        augmented_scale=10.0,
        nonnegative_coefficient=True,
    ),
    "gmm_mc_cvar": Algorithm("GMM critic, Monte-Carlo CVaR of the mixture (App. E.1)", "gmm", "mc_cvar", alpha=0.5),
    "gmm_mixture_cvar": Algorithm("GMM critic, exact mixture CVaR", "gmm", "mixture_cvar", alpha=0.5),
    "gmm_max_cvar": Algorithm(
        "GMM critic, max(SCVaR, mixture CVaR) (docs/paper_errata.md §2)", "gmm", "max_scvar_mixture_cvar", alpha=0.5
    ),
    "gmm_adaptive_alpha": Algorithm(
        "GMM-SSAC with a state-dependent alpha(s) from an actor head (App. E.6)",
        "gmm",
        "scvar",
        alpha=0.5,
        adaptive_risk_level=True,
    ),
    "gmm_ssac_plus": Algorithm(
        "ours, not the paper's: GMM-SSAC with a state-wise dual on the policy's actions, live components (weight "
        "floor 0.02, dead components reseeded), the moments regression, non-negative locations through a "
        "non-saturating |x| map, and SCVaR plus its weighted excess over d",
        "gmm",
        "scvar",
        alpha=0.5,
        options=_PLUS_OPTIONS,
    ),
    "gmm_ssac_measured": Algorithm(
        "ours, not the paper's: gmm_ssac_plus with a measured multiplier beside kappa(s) (lambda on the empirical "
        "CVaR_alpha of the last 10 training episodes' costs against D; coefficient lambda + kappa(s)), the actor "
        "stepping along the mixture CVaR's gradient, its loss divided by 1 + its coefficient",
        "gmm",
        "scvar",
        alpha=0.5,
        options=(
            *_PLUS_OPTIONS,
            ("dual_signal", "episode_risk"),
            ("normalize_actor", True),
            ("actor_risk", "mixture_cvar"),
        ),
    ),
}

# Settings of ConstraintOptions whose None means "the preset's value, else the paper's" (this one).
PRESET_OPTIONS = {
    "regression": "parameters",
    "weight_floor": 0.0,
    "reseed_dead": False,
    "dual": "batch",
    "nonnegative_loc": False,
    "positive_map": "softplus",
    "scvar_excess": False,
    "dual_signal": "critic",
    "normalize_actor": False,
    "actor_risk": "constraint",
}


PPO_ALGORITHMS: dict[str, Algorithm] = {
    "ppo": Algorithm("PPO without a cost term"),
    "ppo_lag": Algorithm("PPO-Lag: scalar cost value, GAE on the cost, Lagrange multiplier", "scalar", "expectation"),
    "cvar_ppo": Algorithm(
        "CVaR-PPO: Gaussian cost critic (mean and variance), Gaussian CVaR", "gaussian", "gaussian_cvar", alpha=0.5
    ),
    "gmm_sppo": Algorithm("GMM-SPPO: GMM safety critic over states, SCVaR (App. E.7)", "gmm", "scvar", alpha=0.5),
}


def check_algorithm(name: str) -> Algorithm:
    known = {**ALGORITHMS, **PPO_ALGORITHMS}
    if name not in known:
        raise ValueError(f"unknown algorithm {name!r}; known: {sorted(known)}.")
    return known[name]


def make_risk(
    name: str,
    alpha: float | None = None,
    *,
    ucb_k: float = 0.5,
    ucb_correction: int = 1,
    mc_samples: int = 5000,
    weight_floor: float = 0.0,
    excess_over: float | None = None,
) -> RiskMeasure:
    """A risk measure by name: one of ``expectation``, ``gaussian_cvar``, ``scvar``, ``mixture_cvar``,
    ``mc_cvar``, ``ucb``, ``max_scvar_mixture_cvar``. ``weight_floor`` and ``excess_over`` are SCVaR's
    (:func:`~torchrl_scvar.risk.scvar`)."""
    check_choice(name, "risk", RISKS)
    if name == "expectation":
        return Expectation()
    if name == "ucb":
        return UpperConfidenceBound(ucb_k, correction=ucb_correction)
    check_probability(alpha, "alpha")
    if name == "gaussian_cvar":
        return GaussianCVaR(alpha)
    if name == "scvar":
        return SCVaR(alpha, weight_floor=weight_floor, excess_over=excess_over)
    if name == "mixture_cvar":
        return MixtureCVaR(alpha)
    if name == "mc_cvar":
        return MonteCarloCVaR(alpha, num_samples=mc_samples)
    return MaxRisk(SCVaR(alpha, weight_floor=weight_floor), MixtureCVaR(alpha))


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


def make_constraint(
    algorithm: str,
    in_features: int,
    threshold: float,
    *,
    gamma: float = 0.99,
    options: ConstraintOptions | None = None,
    cost_critic_network: TensorDictModule | None = None,
    in_keys: Sequence = ("observation", "action"),
    observation_dim: int | None = None,
    cost_limit: float | None = None,
) -> CostConstraint | None:
    """The :class:`CostConstraint` of a preset (``None`` for ``"sac"``), with a fresh cost critic network over
    ``in_features`` inputs unless ``cost_critic_network`` is given. ``options``: the preset's settings a user
    changes (default :class:`ConstraintOptions`); ``observation_dim``: the state-wise multiplier's input size
    (needed for ``dual="statewise"``); ``cost_limit``: D, needed by a measured ``dual_signal``."""
    spec = check_algorithm(algorithm)
    if not spec.constrained:
        return None
    options = (ConstraintOptions() if options is None else options).for_preset(spec)
    alpha = spec.alpha if options.alpha is None else options.alpha
    risk = make_risk(
        spec.risk,
        alpha,
        ucb_k=options.ucb_k,
        ucb_correction=1 if spec.cost_critic == "ensemble" else 0,
        mc_samples=options.mc_samples,
        weight_floor=options.weight_floor,
        excess_over=threshold if options.scvar_excess else None,
    )
    if options.actor_risk != "constraint":
        if spec.cost_critic not in ("gmm", "gaussian"):
            raise ValueError(
                f"actor_risk={options.actor_risk!r} reads a distribution; {algorithm!r}'s cost critic "
                f"({spec.cost_critic}) gives none: use actor_risk='constraint'."
            )
        direction = make_risk(options.actor_risk, alpha, ucb_k=options.ucb_k, mc_samples=options.mc_samples)
        risk = SteeredRisk(risk, direction)
    if spec.cost_critic == "gmm" and cost_critic_network is None and options.loc_range is None:
        raise ValueError(
            f"{algorithm!r} needs options.loc_range, the range of the task's discounted cost returns that its GMM "
            "head spreads its initial locations over: task_constraint(env, gamma).loc_range for a known env, "
            "else (0, largest step cost * (1 - gamma^T) / (1 - gamma))."
        )
    network = cost_critic_network or make_cost_critic(
        spec.cost_critic,
        in_features,
        options.hidden,
        num_components=options.num_components,
        loc_range=options.loc_range,
        min_scale=options.min_scale,
        nonnegative_loc=options.nonnegative_loc,
        positive_map=options.positive_map,
        in_keys=in_keys,
    )
    if spec.cost_critic == "scalar":
        critic = ScalarCostCritic(network)
    elif spec.cost_critic == "gaussian":
        critic = GaussianCostCritic(network)
    elif spec.cost_critic == "ensemble":
        critic = EnsembleCostCritic(network, num_members=options.ensemble_size)
    else:
        critic = GMMCostCritic(
            network,
            options.num_components,
            blend=options.blend,
            num_samples=options.num_samples,
            em_iters=options.em_iters,
            method=options.sampling,
            regression=options.regression,
            min_scale=options.min_scale,
            reseed_dead=options.reseed_dead,
            compiled_em=options.compiled_em,
        )
    return CostConstraint(
        critic,
        risk,
        check_nonnegative_number(threshold, "threshold"),
        lagrange=_make_lagrange(spec, options, observation_dim),
        dual=options.dual,
        gamma=gamma,
        augmented_scale=spec.augmented_scale if options.augmented_scale is None else options.augmented_scale,
        nonnegative_coefficient=(
            spec.nonnegative_coefficient if options.nonnegative_coefficient is None else options.nonnegative_coefficient
        ),
        adaptive_risk_level=spec.adaptive_risk_level,
        measured=_make_measured(algorithm, spec, options, alpha, cost_limit),
        normalize_actor=options.normalize_actor,
    )


def _make_measured(algorithm: str, spec: Algorithm, options: ConstraintOptions, alpha, cost_limit):
    if options.dual_signal == "critic":
        return None
    if cost_limit is None:
        raise ValueError(
            f"dual_signal={options.dual_signal!r} needs cost_limit, the episodic limit D its measured episode costs "
            "are held to (task_constraint(env, gamma).cost_limit for a known env)."
        )
    if options.dual_signal == "episode_risk" and spec.risk not in TAIL_RISKS:
        raise ValueError(
            f"dual_signal='episode_risk' reads the preset's risk level on the episode costs; {algorithm!r}'s risk "
            f"({spec.risk}) has none: use 'episode_cost'."
        )
    return MeasuredMultiplier(
        options.dual_signal,
        check_nonnegative_number(cost_limit, "cost_limit"),
        window=options.dual_window,
        warmup_frames=options.dual_warmup_frames,
        risk_level=alpha if options.dual_signal == "episode_risk" else None,
    )


def _make_lagrange(spec: Algorithm, options: ConstraintOptions, observation_dim: int | None):
    if options.dual != "statewise":
        return LagrangeMultiplier(options.lagrange_init, spec.lagrange, fixed=options.fixed_lagrange)
    if observation_dim is None:
        raise ValueError("dual='statewise' needs observation_dim, the input size of kappa(s).")
    return StatewiseLagrange(
        observation_dim,
        options.dual_hidden,
        initial_value=options.lagrange_init,
        cap=options.dual_cap,
        warmup=options.dual_warmup,
    )


def make_safe_sac_loss(
    algorithm: str,
    actor_network: ProbabilisticTensorDictSequential,
    qvalue_network: TensorDictModule,
    *,
    observation_dim: int,
    action_dim: int,
    threshold: float | None = None,
    gamma: float = 0.99,
    options: ConstraintOptions | None = None,
    cost_limit: float | None = None,
    sac_kwargs: dict | None = None,
) -> SafeSACLoss:
    """The :class:`SafeSACLoss` of a preset (see the module's table), its value estimator set to ``gamma``.

    Args:
        algorithm: a preset name, e.g. ``"gmm_ssac"``, ``"sac"``, ``"sac_lag"``, ``"wcsac"``, ``"cal"``.
        actor_network, qvalue_network: SAC's networks (:func:`~torchrl_scvar.modules.make_actor`,
            :func:`~torchrl_scvar.modules.make_qvalue`; the adaptive-alpha preset needs the actor's risk-level head).
        observation_dim, action_dim: sizes of the (s, a) cost critic's inputs.
        threshold: the per-step threshold d (Eq. 19), required by every constrained preset
            (``task_constraint(env, gamma).threshold`` for a known env).
        gamma: discount of rewards and costs.
        options: the constraint's settings (:class:`ConstraintOptions`; the GMM presets need its ``loc_range``).
        cost_limit: D, the episodic cost limit, needed by a measured ``dual_signal`` (``sac_pid``,
            ``gmm_ssac_measured``): feed it with ``loss.observe_episodes(batch, frames)`` once per collected batch.
        sac_kwargs: :class:`~torchrl.objectives.SACLoss` keyword arguments.

    Examples:
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_qvalue
        >>> from torchrl_scvar.objectives import ConstraintOptions, make_safe_sac_loss, task_constraint
        >>> env = make_env("RiskToy", num_envs=4, seed=0)
        >>> observation_dim, action_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
        >>> task = task_constraint("RiskToy", gamma=0.99)
        >>> loss = make_safe_sac_loss(
        ...     "gmm_ssac",
        ...     make_actor(observation_dim, env.action_spec_unbatched, (32,)),
        ...     make_qvalue(observation_dim, action_dim, (32,)),
        ...     observation_dim=observation_dim,
        ...     action_dim=action_dim,
        ...     threshold=task.threshold,
        ...     options=ConstraintOptions(hidden=(32,), num_samples=64, loc_range=task.loc_range),
        ... )
        >>> out = loss(env.rollout(8, break_when_any_done=False).reshape(-1))
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_cost_critic', 'loss_lagrange', 'loss_qvalue']
    """
    _check_family(algorithm, ALGORITHMS, "make_safe_sac_loss", PPO_ALGORITHMS, "make_safe_ppo_loss")
    threshold = _required_threshold(algorithm, threshold)
    constraint = make_constraint(
        algorithm,
        observation_dim + action_dim,
        threshold,
        gamma=gamma,
        options=options,
        observation_dim=observation_dim,
        cost_limit=cost_limit,
    )
    loss = SafeSACLoss(actor_network, qvalue_network, constraint, **(sac_kwargs or {}))
    loss.make_value_estimator(gamma=gamma)
    return loss


def make_safe_ppo_loss(
    algorithm: str,
    actor_network: ProbabilisticTensorDictSequential,
    value_network: TensorDictModule,
    *,
    observation_dim: int,
    threshold: float | None = None,
    gamma: float = 0.99,
    gae_lambda: float = 0.95,
    dual_signal: str = "states",
    cost_limit: float | None = None,
    options: ConstraintOptions | None = None,
    ppo_kwargs: dict | None = None,
) -> SafePPOLoss:
    """The :class:`SafePPOLoss` of a PPO preset (``ppo``, ``ppo_lag``, ``cvar_ppo``, ``gmm_sppo``), its value
    estimator GAE(gamma, gae_lambda); the cost critic is over states. ``threshold`` (d) and ``options`` as in
    :func:`make_safe_sac_loss`."""
    _check_family(algorithm, PPO_ALGORITHMS, "make_safe_ppo_loss", ALGORITHMS, "make_safe_sac_loss")
    threshold = _required_threshold(algorithm, threshold)
    if options is not None and options.dual_signal not in (None, "critic"):
        raise ValueError(
            f"options.dual_signal={options.dual_signal!r} is the SAC presets' option; a PPO loss's dual is chosen with "
            f"make_safe_ppo_loss(dual_signal=...), one of {list(DUAL_SIGNALS)}."
        )
    constraint = make_constraint(
        algorithm,
        observation_dim,
        threshold,
        gamma=gamma,
        options=options,
        in_keys=("observation",),
        observation_dim=observation_dim,
    )
    loss = SafePPOLoss(
        actor_network,
        value_network,
        constraint,
        dual_signal=dual_signal,
        cost_limit=cost_limit,
        gae_lambda=gae_lambda,
        **(ppo_kwargs or {}),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=gae_lambda)
    return loss


def _check_family(algorithm: str, family: dict, factory: str, other: dict, other_factory: str) -> None:
    """A ``ValueError`` unless ``algorithm`` is a preset of ``family``; a preset of the other family is pointed to
    its factory."""
    if algorithm in other:
        raise ValueError(f"{algorithm!r} is not a preset of {factory}: build it with {other_factory}.")
    if algorithm not in family:
        raise ValueError(f"unknown algorithm {algorithm!r} for {factory}; known: {sorted(family)}.")


def _required_threshold(algorithm: str, threshold) -> float:
    """d of a constrained preset, a ``ValueError`` where it is missing; an unconstrained one ignores it."""
    if threshold is None:
        if check_algorithm(algorithm).constrained:
            raise ValueError(
                f"{algorithm!r} needs threshold, the per-step threshold d of its constraint (Eq. 19): "
                "task_constraint(env, gamma).threshold for a known env, else discounted_threshold(D, gamma, T)."
            )
        return 0.0
    return check_nonnegative_number(threshold, "threshold")
