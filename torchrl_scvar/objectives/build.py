"""The losses of the presets built from their names (:mod:`~torchrl_scvar.objectives.presets`): the risk measure,
the constraint with its cost critic and dual weights, and the SAC- and PPO-family losses around it."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torchrl.objectives.utils import ValueEstimators

from torchrl_scvar._validation import check_choice, check_nonnegative_number, check_probability
from torchrl_scvar.modules import make_cost_critic
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.cost_critics import (
    EnsembleCostCritic,
    GaussianCostCritic,
    GMMCostCritic,
    QuantileCostCritic,
    ScalarCostCritic,
)
from torchrl_scvar.objectives.cppo import CPPOLoss
from torchrl_scvar.objectives.cvar_cpo import CVaRCPOLoss
from torchrl_scvar.objectives.lagrange import (
    RISK_SIGNALS,
    LagrangeMultiplier,
    MeasuredMultiplier,
    StatewiseLagrange,
)
from torchrl_scvar.objectives.options import ConstraintOptions, risk_signal_problem
from torchrl_scvar.objectives.presets import (
    ALGORITHMS,
    PPO_ALGORITHMS,
    RISKS,
    Algorithm,
    check_algorithm,
)
from torchrl_scvar.objectives.safe_ppo import DUAL_SIGNALS, SafePPOLoss
from torchrl_scvar.objectives.safe_sac import SafeSACLoss
from torchrl_scvar.objectives.sdac import SDACLoss
from torchrl_scvar.objectives.sdpo import SDPOLoss
from torchrl_scvar.objectives.srcpo import CVAR_NUM_BETAS, SRCPOLoss
from torchrl_scvar.risk import (
    CVaRBound,
    Expectation,
    GaussianCVaR,
    MaxRisk,
    MixtureCVaR,
    MonteCarloCVaR,
    QuantileCVaR,
    RiskMeasure,
    SCVaR,
    SteeredRisk,
    UpperConfidenceBound,
)

__all__ = ["constraint_threshold", "make_constraint", "make_risk", "make_safe_ppo_loss", "make_safe_sac_loss"]

# The SRCPO repository's quantiles per cost critic (SDPO's).
QUANTILES = 25


def make_risk(
    name: str,
    alpha: float | None = None,
    *,
    ucb_k: float = 0.5,
    ucb_correction: int = 1,
    mc_samples: int = 5000,
    weight_floor: float = 0.0,
    excess_over: float | None = None,
    threshold: float | None = None,
) -> RiskMeasure:
    """A risk measure by name: one of ``expectation``, ``gaussian_cvar``, ``scvar``, ``mixture_cvar``,
    ``mc_cvar``, ``ucb``, ``max_scvar_mixture_cvar``, ``quantile_cvar`` (a quantile critic's), ``cvar_bound``.
    ``weight_floor`` and ``excess_over`` are SCVaR's (:func:`~torchrl_scvar.risk.scvar`); ``threshold``, the
    per-step threshold d, is the CVaR bound's (:func:`~torchrl_scvar.risk.cvar_bound`)."""
    check_choice(name, "risk", RISKS)
    if name == "expectation":
        return Expectation()
    if name == "ucb":
        return UpperConfidenceBound(ucb_k, correction=ucb_correction)
    check_probability(alpha, "alpha")
    if name == "gaussian_cvar":
        return GaussianCVaR(alpha)
    if name == "quantile_cvar":
        return QuantileCVaR(alpha)
    if name == "scvar":
        return SCVaR(alpha, weight_floor=weight_floor, excess_over=excess_over)
    if name == "mixture_cvar":
        return MixtureCVaR(alpha)
    if name == "mc_cvar":
        return MonteCarloCVaR(alpha, num_samples=mc_samples)
    if name == "cvar_bound":
        if threshold is None:
            raise ValueError("risk='cvar_bound' reads the per-step threshold d: pass threshold.")
        return CVaRBound(alpha, threshold)
    return MaxRisk(SCVaR(alpha, weight_floor=weight_floor), MixtureCVaR(alpha))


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
    (needed for ``dual="statewise"``); ``cost_limit``: D, needed by a measured ``dual_signal`` and by
    ``statewise_threshold="cost_limit"``, where D replaces ``threshold`` as the constraint's threshold."""
    spec = check_algorithm(algorithm)
    if not spec.constrained:
        return None
    options = (ConstraintOptions() if options is None else options).for_preset(spec)
    alpha = spec.alpha if options.alpha is None else options.alpha
    threshold = constraint_threshold(options, threshold, cost_limit)
    risk = make_risk(
        spec.risk,
        alpha,
        ucb_k=options.ucb_k,
        ucb_correction=1 if spec.cost_critic == "ensemble" else 0,
        mc_samples=options.mc_samples,
        weight_floor=options.weight_floor,
        excess_over=threshold if options.scvar_excess else None,
        threshold=threshold,
    )
    if options.actor_risk != "constraint":
        _check_reads_distribution("actor_risk", options.actor_risk, algorithm, spec, "'constraint'")
        direction = make_risk(
            options.actor_risk, alpha, ucb_k=options.ucb_k, mc_samples=options.mc_samples, threshold=threshold
        )
        risk = SteeredRisk(risk, direction)
    measured_risk = options.measured_actor_risk
    if measured_risk not in (None, "expectation", spec.risk):
        _check_reads_distribution("measured_actor_risk", measured_risk, algorithm, spec, "'expectation'")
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
        num_components=QUANTILES if spec.cost_critic == "quantile" else options.num_components,
        loc_range=options.loc_range,
        min_scale=options.min_scale,
        nonnegative_loc=options.nonnegative_loc,
        positive_map=options.positive_map,
        in_keys=in_keys,
    )
    clamp = {"nonnegative_target": options.nonnegative_target}
    if spec.cost_critic == "scalar":
        critic = ScalarCostCritic(network, **clamp)
    elif spec.cost_critic == "gaussian":
        critic = GaussianCostCritic(network, **clamp)
    elif spec.cost_critic == "ensemble":
        critic = EnsembleCostCritic(network, num_members=options.ensemble_size, **clamp)
    elif spec.cost_critic == "quantile":
        critic = QuantileCostCritic(network, QUANTILES, **clamp)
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
        measured_risk=None
        if measured_risk is None
        else make_risk(measured_risk, alpha, ucb_k=options.ucb_k, mc_samples=options.mc_samples, threshold=threshold),
    )


def _check_reads_distribution(name: str, value: str, algorithm: str, spec: Algorithm, instead: str) -> None:
    if spec.cost_critic not in ("gmm", "gaussian"):
        raise ValueError(
            f"{name}={value!r} reads a distribution; {algorithm!r}'s cost critic ({spec.cost_critic}) gives none: "
            f"use {name}={instead}."
        )


def constraint_threshold(options: ConstraintOptions, threshold: float, cost_limit: float | None) -> float:
    """The threshold the constraint holds its risk to: ``threshold`` (d), or ``cost_limit`` (D) for
    ``statewise_threshold="cost_limit"``. ``options``: resolved for the preset (:meth:`ConstraintOptions.for_preset`).
    """
    if options.statewise_threshold == "per_step":
        return threshold
    if options.dual != "statewise":
        raise ValueError(
            f"statewise_threshold={options.statewise_threshold!r} is the threshold of a state-wise kappa(s); "
            f"dual={options.dual!r} holds the batch's mean risk to d: use dual='statewise' or 'per_step'."
        )
    if cost_limit is None:
        raise ValueError(
            "statewise_threshold='cost_limit' holds every state's risk to the episodic limit D: pass cost_limit "
            "(task_constraint(env, gamma).cost_limit for a known env)."
        )
    return check_nonnegative_number(cost_limit, "cost_limit")


def _make_measured(algorithm: str, spec: Algorithm, options: ConstraintOptions, alpha, cost_limit):
    if options.dual_signal == "critic":
        return None
    if cost_limit is None:
        raise ValueError(
            f"dual_signal={options.dual_signal!r} needs cost_limit, the episodic limit D its measured episode costs "
            "are held to (task_constraint(env, gamma).cost_limit for a known env)."
        )
    if reason := risk_signal_problem(options.dual_signal, spec):
        raise ValueError(f"dual_signal={options.dual_signal!r} does not apply to {algorithm!r}: {reason}.")
    return MeasuredMultiplier(
        options.dual_signal,
        check_nonnegative_number(cost_limit, "cost_limit"),
        window=options.dual_window,
        warmup_frames=options.dual_warmup_frames,
        risk_level=alpha if options.dual_signal in RISK_SIGNALS else None,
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
) -> SafePPOLoss | CPPOLoss | CVaRCPOLoss | SDPOLoss | SDACLoss | SRCPOLoss:
    """The loss of a PPO preset, its value estimator GAE(gamma, gae_lambda): :class:`SafePPOLoss` (``ppo``,
    ``ppo_lag``, ``cvar_ppo``, ``gmm_sppo``; the cost critic is over states), :class:`CPPOLoss` (``cppo``) or
    :class:`CVaRCPOLoss` (``cvar_cpo``), whose environment writes ``discounted_episode_cost``, or
    :class:`SDPOLoss` (``sdpo``; the cost critic reads the state and the policy's ``loc`` and ``scale``), or
    :class:`SDACLoss` (``sdac``; ``value_network`` is then a Q(s, a) network and ``ppo_kwargs`` do not apply), or
    :class:`SRCPOLoss` (``srcpo``; as SDAC's, with the actor and Q network over ``"beta_observation"``, the
    observation with the spectral risk's ``M`` dual variables appended: ``observation_dim + M`` inputs).
    ``threshold`` (d) and ``options`` as in :func:`make_safe_sac_loss`; ``dual_signal`` and ``cost_limit`` are
    SafePPOLoss's.

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_value
        >>> from torchrl_scvar.objectives import ConstraintOptions, make_safe_ppo_loss, task_constraint
        >>> env = make_env("RiskToy", num_envs=4, seed=0)
        >>> observation_dim = env.observation_spec["observation"].shape[-1]
        >>> task = task_constraint("RiskToy", gamma=0.99)
        >>> actor = make_actor(observation_dim, env.action_spec_unbatched, (32,), return_log_prob=True)
        >>> loss = make_safe_ppo_loss(
        ...     "gmm_sppo",
        ...     actor,
        ...     make_value(observation_dim, (32,)),
        ...     observation_dim=observation_dim,
        ...     threshold=task.threshold,
        ...     options=ConstraintOptions(hidden=(32,), num_samples=64, loc_range=task.loc_range),
        ... )
        >>> with torch.no_grad():  # once per collected batch, before the epochs
        ...     batch = loss.compute_advantages(env.rollout(8, actor, break_when_any_done=False))
        >>> out = loss(batch.reshape(-1))
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_cost_critic', 'loss_critic', 'loss_entropy', 'loss_lagrange', 'loss_objective']
    """
    _check_family(algorithm, PPO_ALGORITHMS, "make_safe_ppo_loss", ALGORITHMS, "make_safe_sac_loss")
    threshold = _required_threshold(algorithm, threshold)
    if options is not None and options.dual_signal not in (None, "critic"):
        raise ValueError(
            f"options.dual_signal={options.dual_signal!r} is the SAC presets' option; a PPO loss's dual is chosen with "
            f"make_safe_ppo_loss(dual_signal=...), one of {list(DUAL_SIGNALS)}."
        )
    spec = PPO_ALGORITHMS[algorithm]
    options = ConstraintOptions() if options is None else options
    if spec.policy_step == "cppo":
        alpha = spec.alpha if options.alpha is None else options.alpha
        loss = CPPOLoss(actor_network, value_network, threshold=threshold, alpha=alpha, gamma=gamma, **ppo_kwargs or {})
    elif spec.policy_step == "log_barrier":
        # The critic reads the policy's parameters at s: the action's loc and scale.
        action_dim = actor_network.spec["action"].shape[-1]
        constraint = make_constraint(
            algorithm,
            observation_dim + 2 * action_dim,
            threshold,
            gamma=gamma,
            options=options,
            in_keys=("observation", "loc", "scale"),
        )
        loss = SDPOLoss(actor_network, value_network, constraint, **ppo_kwargs or {})
    elif spec.trust_region:
        if ppo_kwargs:
            raise ValueError(
                f"{algorithm!r} takes a trust-region step, not PPO's clipped surrogate: ppo_kwargs "
                f"{sorted(ppo_kwargs)} do not apply."
            )
        action_dim = actor_network.spec["action"].shape[-1]
        if spec.policy_step == "trust_region":
            constraint = make_constraint(
                algorithm, observation_dim + action_dim, threshold, gamma=gamma, options=options
            )
            return SDACLoss(actor_network, value_network, constraint, gamma=gamma)
        constraint = make_constraint(
            algorithm,
            observation_dim + CVAR_NUM_BETAS + action_dim,
            threshold,
            gamma=gamma,
            options=options,
            in_keys=("beta_observation", "action"),
        )
        return SRCPOLoss(actor_network, value_network, constraint, gamma=gamma)
    elif spec.policy_step == "cvar_cpo":
        constraint = make_constraint(
            algorithm, observation_dim, threshold, gamma=gamma, options=options, in_keys=("observation",)
        )
        loss = CVaRCPOLoss(actor_network, value_network, constraint, gae_lambda=gae_lambda, **ppo_kwargs or {})
    else:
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
