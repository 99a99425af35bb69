"""The settings of a preset's constraint that a user may change (:class:`ConstraintOptions`), and those that must
come from the task (:class:`TaskConstraint`, :func:`task_constraint`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from torchrl_scvar._validation import (
    Choice,
    Interval,
    Number,
    Switch,
    check_accepted,
    check_nonnegative_number,
    check_positive_int,
    check_probability,
)
from torchrl_scvar.envs import EnvInfo, env_info
from torchrl_scvar.mixture import DEFAULT_MIN_SCALE, SAMPLING_METHODS
from torchrl_scvar.modules import POSITIVE_MAPS
from torchrl_scvar.objectives.constraint import DUALS, STATEWISE_THRESHOLDS, discounted_threshold
from torchrl_scvar.objectives.cost_critics import REGRESSIONS
from torchrl_scvar.objectives.lagrange import MEASURED_SIGNALS, RISK_SIGNALS
from torchrl_scvar.objectives.presets import ACTOR_RISKS, PRESET_OPTIONS, RISKS, TAIL_RISKS, Algorithm

__all__ = [
    "OPTION_SCOPES",
    "ConstraintOptions",
    "TaskConstraint",
    "ignored_by_preset",
    "option_keys",
    "risk_signal_problem",
    "task_constraint",
]


def _option(default, accepted: Number | Choice | Switch | Interval, scope: str = "constraint", *, key: str = ""):
    """A field of :class:`ConstraintOptions` declared once: its default, the values it accepts (checked here and in
    the recipes' configuration), which presets it acts on (a name of :data:`OPTION_SCOPES`) and its configuration
    key (``loss.<name>`` unless given)."""
    return field(default=default, metadata={"accepted": accepted, "scope": scope, "key": key})


OPTION_SCOPES: dict[str, Callable[[Algorithm, str, str], str | None]] = {
    "constraint": lambda algorithm, dual, signal: None,
    "tail": lambda algorithm, dual, signal: (
        None if algorithm.alpha is not None else f"its risk, {algorithm.risk}, has no tail level"
    ),
    "gmm": lambda algorithm, dual, signal: (
        None if algorithm.cost_critic == "gmm" else f"its cost critic is {algorithm.cost_critic}, not a GMM"
    ),
    "distribution": lambda algorithm, dual, signal: (
        None
        if algorithm.cost_critic in ("gmm", "gaussian")
        else f"it reads a distribution, and its cost critic, {algorithm.cost_critic}, gives none"
    ),
    "scvar_components": lambda algorithm, dual, signal: (
        None if algorithm.risk in ("scvar", "max_scvar_mixture_cvar") else "it is a weight floor of SCVaR's components"
    ),
    "scvar": lambda algorithm, dual, signal: (
        None if algorithm.risk == "scvar" else "it is an excess of SCVaR's components"
    ),
    "batch_dual": lambda algorithm, dual, signal: (
        None if dual == "batch" else f"the augmented term applies to loss.dual=batch, not {dual}"
    ),
    "statewise": lambda algorithm, dual, signal: (
        None if dual == "statewise" else f"it is the state-wise multiplier's, and loss.dual is {dual}"
    ),
    "td_critic": lambda algorithm, dual, signal: (
        None
        if algorithm.cost_critic in ("scalar", "gaussian", "ensemble", "quantile")
        else f"its cost critic, {algorithm.cost_critic}, has no TD target to clamp (a GMM's: loss.nonnegative_loc)"
    ),
    "measured": lambda algorithm, dual, signal: (
        None if signal != "critic" else "it is a measured multiplier's, and loss.dual_signal is critic"
    ),
    "measured_statewise": lambda algorithm, dual, signal: (
        None
        if signal != "critic" and dual == "statewise"
        else "it steers a measured lambda's share beside kappa(s), and loss.dual_signal is "
        f"{signal}, loss.dual {dual} (with one multiplier: loss.actor_risk)"
    ),
}
"""Which presets an option of :class:`ConstraintOptions` acts on: each scope's test takes the preset and its
resolved ``dual`` and ``dual_signal``, and says why the option has no effect there (None: it has)."""


def option_keys() -> dict[str, dataclasses.Field]:
    """The configuration key of every :class:`ConstraintOptions` field a recipe may set, with its field."""
    return {
        option.metadata["key"] or f"loss.{option.name}": option
        for option in dataclasses.fields(ConstraintOptions)
        if "accepted" in option.metadata
    }


def ignored_by_preset(option: str, algorithm: Algorithm, dual: str, signal: str) -> str | None:
    """Why the :class:`ConstraintOptions` field ``option`` has no effect for ``algorithm`` with its resolved
    ``dual`` and ``dual_signal``, or None."""
    if not algorithm.constrained:
        return "it has no cost constraint"
    if algorithm.policy_step != "penalty" and option != "alpha":
        return f"its policy step, {algorithm.policy_step}, reads only the tail level alpha"
    scope = {field.name: field for field in dataclasses.fields(ConstraintOptions)}[option].metadata["scope"]
    return OPTION_SCOPES[scope](algorithm, dual, signal)


def risk_signal_problem(signal: str, algorithm: Algorithm) -> str | None:
    """Why the measured multiplier's ``signal`` cannot drive ``algorithm``'s dual, or None: a risk signal takes the
    preset's CVaR level on the window's episode costs, which a risk without a tail level lacks."""
    if signal in RISK_SIGNALS and algorithm.risk not in TAIL_RISKS:
        return (
            f"{signal} reads the preset's risk level on the episode costs, and its risk, {algorithm.risk}, has none: "
            "use 'episode_cost' or 'pid'"
        )
    return None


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
            ``"episode_cost"``, ``"pid"``, ``"episode_risk"`` or ``"pid_risk"``
            (:class:`~torchrl_scvar.objectives.lagrange.MeasuredMultiplier`, which needs the episodic cost limit D);
            None: the preset's.
        dual_window: the measured signal's N finished training episodes; None: the preset's, else 10 (OmniSafe).
        dual_warmup_frames: the frames before a measured lambda moves.
        normalize_actor: divide the actor's loss by 1 + its coefficient; None: the preset's.
        nonnegative_target: clamp the bootstrapped cost-to-go at 0 in a TD cost critic's target (scalar, Gaussian
            mean, ensemble, quantile; :class:`~torchrl_scvar.objectives.CostCritic`); None: the preset's, else on
            exactly where the multiplier is measured (ours: a measured lambda keeps rising while the episodes
            violate, and the actor it weights drives an unclamped critic's value below 0 without end; the
            critic-driven duals of the paper's presets stay unclamped, as the official code).
        actor_risk: the risk measure whose gradient the actor's step follows while the constraint and its dual read
            the preset's risk (:class:`~torchrl_scvar.risk.SteeredRisk`): ``"constraint"`` (the preset's own risk,
            the paper) or a name of :data:`RISKS`, for a distributional cost critic (GMM or Gaussian); None: the
            preset's (``gmm_ssac_measured``: ``"cvar_bound"``, the CVaR bound at its threshold D).
        measured_actor_risk: where a measured lambda sits beside kappa(s) (a measured ``dual_signal`` with
            ``dual="statewise"``), the risk measure whose gradient lambda's share of the actor's penalty follows
            (a name of :data:`RISKS`; on a critic without a distribution, scalar or ensemble, only
            ``"expectation"`` or the preset's own risk), kappa(s)'s share following ``actor_risk``; None: the preset's
            (``gmm_ssac_measured``: ``"expectation"``), else ``actor_risk``'s (:class:`CostConstraint`).
        statewise_threshold: what kappa(s) holds the critic's Risk(s, a) to, state by state (``dual="statewise"``):
            ``"per_step"``, the per-step threshold d of Eq. 19 (the paper's d, every state's average share of D), or
            ``"cost_limit"``, D itself: no state's tail cost-to-go may exceed the whole episode's limit, which a
            policy within D never needs (docs/losses.md, "The state-wise threshold"); None: the preset's
            (``gmm_ssac_measured``: ``"cost_limit"``), else ``"per_step"``. The same threshold sets SCVaR's excess
            and the CVaR bound of ``actor_risk``.
    """

    alpha: float | None = _option(None, Number(0, 1, open_low=True, allow_none=True), "tail")
    hidden: tuple[int, ...] = (256, 256)
    num_components: int = _option(4, Number(1, integer=True), "gmm")
    regression: str | None = _option(None, Choice(REGRESSIONS, allow_none=True), "gmm")
    blend: float = _option(0.6, Number(0, 1), "gmm")
    num_samples: int = _option(500, Number(1, integer=True), "gmm")
    em_iters: int = _option(1, Number(1, integer=True), "gmm")
    sampling: str = _option("allocate", Choice(SAMPLING_METHODS), "gmm")
    min_scale: float = _option(DEFAULT_MIN_SCALE, Number(0, open_low=True), "gmm")
    loc_range: tuple[float, float] | None = _option(None, Interval(), "gmm")
    compiled_em: bool | None = _option(None, Switch(allow_none=True), "gmm", key="compile.bellman_em")
    reseed_dead: bool | None = _option(None, Switch(allow_none=True), "gmm")
    nonnegative_loc: bool | None = _option(None, Switch(allow_none=True), "gmm")
    positive_map: str | None = _option(None, Choice(POSITIVE_MAPS, allow_none=True), "gmm")
    ensemble_size: int = _option(4, Number(1, integer=True))
    ucb_k: float = _option(0.5, Number(0))
    weight_floor: float | None = _option(None, Number(0, 1, open_high=True, allow_none=True), "scvar_components")
    scvar_excess: bool | None = _option(None, Switch(allow_none=True), "scvar")
    mc_samples: int = _option(5000, Number(1, integer=True))
    augmented_scale: float | None = _option(None, Number(0, allow_none=True), "batch_dual")
    nonnegative_coefficient: bool | None = _option(None, Switch(allow_none=True))
    lagrange_init: float = _option(math.log(2.0), Number())
    fixed_lagrange: bool = _option(False, Switch())
    dual: str | None = _option(None, Choice(DUALS, allow_none=True))
    dual_cap: float = _option(100.0, Number(0, open_low=True), "statewise")
    dual_warmup: int = _option(128, Number(0, integer=True), "statewise")
    dual_hidden: tuple[int, ...] = (64, 64)
    dual_signal: str | None = _option(None, Choice(("critic", *MEASURED_SIGNALS), allow_none=True))
    dual_window: int | None = _option(None, Number(1, integer=True, allow_none=True), "measured")
    dual_warmup_frames: int = _option(0, Number(0, integer=True), "measured")
    normalize_actor: bool | None = _option(None, Switch(allow_none=True))
    nonnegative_target: bool | None = _option(None, Switch(allow_none=True), "td_critic")
    actor_risk: str | None = _option(None, Choice(ACTOR_RISKS, allow_none=True), "distribution")
    measured_actor_risk: str | None = _option(None, Choice(RISKS, allow_none=True), "measured_statewise")
    statewise_threshold: str | None = _option(None, Choice(STATEWISE_THRESHOLDS, allow_none=True), "statewise")

    def __post_init__(self) -> None:
        for option in dataclasses.fields(self):
            if "accepted" in option.metadata:
                check_accepted(option.metadata["accepted"], option.name, getattr(self, option.name))
        if self.dual == "statewise" and self.fixed_lagrange:
            raise ValueError("fixed_lagrange is for one kappa; dual='statewise' learns kappa(s).")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if self.loc_range is not None:
            object.__setattr__(self, "loc_range", tuple(float(value) for value in self.loc_range))

    def for_preset(self, algorithm: Algorithm) -> ConstraintOptions:
        """These options with every None of :data:`PRESET_OPTIONS` replaced by the preset's value, else the
        paper's (``nonnegative_target``: on exactly with a measured ``dual_signal``)."""
        preset = dict(algorithm.options)
        values = {
            name: preset.get(name, paper) if getattr(self, name) is None else getattr(self, name)
            for name, paper in PRESET_OPTIONS.items()
        }
        if values["nonnegative_target"] is None:
            values["nonnegative_target"] = values["dual_signal"] != "critic"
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
