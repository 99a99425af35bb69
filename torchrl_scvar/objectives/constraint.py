"""The risk constraint ``Risk(s, a) <= d`` and the machinery a TorchRL loss uses to host it.

- :func:`discounted_threshold`: the per-step budget d of a cost limit D over a horizon T (Eq. 19).
- :class:`CostConstraint`: the math of the constraint, a plain ``nn.Module`` with no networks: the cost-critic kind
  (how to read and train a cost distribution), the risk measure, the dual weight, d and the cost discount.
- :class:`ConstraintHost`: what a loss that hosts a constraint gets: it registers the cost critic network with
  ``convert_to_functional(..., create_target_params=True)`` as TorchRL's losses register their critics, so that one
  ``SoftUpdate(loss)`` updates its target, and :meth:`ConstraintHost.constraint_terms` computes the constraint's
  terms, the one place they are computed. :class:`~torchrl_scvar.objectives.SafeSACLoss`,
  :class:`~torchrl_scvar.objectives.SafePPOLoss` and :func:`constrained` (any TorchRL actor-critic loss) use it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from torchrl_scvar._torchrl_internals import vmapped
from torchrl_scvar._validation import (
    check_batch_entry,
    check_choice,
    check_nonnegative_number,
    check_positive_int,
    check_probability,
    validation,
)
from torchrl_scvar.mixture import DEAD_WEIGHT
from torchrl_scvar.objectives.cost_critics import CostCritic, GMMCostCritic
from torchrl_scvar.objectives.lagrange import LagrangeMultiplier, MeasuredMultiplier, StatewiseLagrange
from torchrl_scvar.risk import RiskMeasure, gaussian_cvar

__all__ = [
    "DUALS",
    "ConstrainedLoss",
    "ConstraintHost",
    "CostConstraint",
    "constrained",
    "discounted_threshold",
]

DUALS = ("batch", "statewise", "initial")


def discounted_threshold(cost_limit: float, gamma: float, horizon: int) -> float:
    """Per-step threshold of Eq. 19: ``d = D (1 - gamma^T) / ((1 - gamma) T)`` (``D / T`` when gamma = 1).

    With gamma 0.99: D = 10, T = 1000 gives 1.0; D = 25, T = 1000 gives 2.5; D = 25, T = 500 gives 4.967.
    """
    cost_limit = check_nonnegative_number(cost_limit, "cost_limit")
    check_probability(gamma, "gamma")
    check_positive_int(horizon, "horizon")
    if gamma == 1:
        return cost_limit / horizon
    return cost_limit * (1 - gamma**horizon) / ((1 - gamma) * horizon)


class CostConstraint(nn.Module):
    """The constraint ``Risk(s, a) <= d``: a cost-critic kind, a risk measure, a dual weight, d and gamma.

    It holds no network: the loss that hosts it (:class:`ConstraintHost`) owns the cost critic's parameters and
    their target copy. The actor's penalty is ``coefficient * Risk(s, pi(s))`` with ``coefficient = kappa +
    augmented_scale * mean(Risk(s, a) - d)``, detached: plain kappa for GMM-SSAC and SAC-Lag, WC-SAC's ``beta -
    damp`` with ``augmented_scale = damp_scale``, and CAL's augmented-Lagrangian coefficient with
    ``nonnegative_coefficient=True`` (``max(0, lambda + c * mean(UCB - d))``). The dual weight learns from
    ``kappa * mean(d - Risk(s, a))`` on the batch's own actions (Eq. 22).

    Args:
        cost_critic: a cost-critic kind wrapping its network (the host converts the network to functional form).
        risk: the risk measure, e.g. :class:`~torchrl_scvar.SCVaR`.
        threshold: the per-step threshold d >= 0 (Eq. 19, :func:`discounted_threshold`).

    Keyword Args:
        lagrange: the dual weight (default :class:`LagrangeMultiplier` with its defaults; a
            :class:`StatewiseLagrange` for ``dual="statewise"``).
        dual: what the dual weight learns from: ``"batch"`` (Eq. 22, the paper: one kappa on the mean risk of the
            batch's own actions), ``"statewise"`` (a kappa(s) per state on Risk(s, pi(s)), the current policy's
            action; Eq. 18's "for all t") or ``"initial"`` (one kappa on Risk(s0, pi(s0)) at the batch's initial
            states, ``is_init``: the standard CMDP constraint). The augmented term applies to ``"batch"`` only.
        gamma: the cost discount in (0, 1].
        augmented_scale: >= 0, see above.
        nonnegative_coefficient: clamp the actor's coefficient at 0.
        adaptive_risk_level: read a per-sample tail level alpha(s) from ``risk_level`` (written by the actor).
        measured: a :class:`~torchrl_scvar.objectives.lagrange.MeasuredMultiplier`: the multiplier is driven by the
            measured cost of recent training episodes (fed by :meth:`ConstraintHost.observe_episodes`), not by the
            critic. With one kappa it replaces the critic-driven one. With ``dual="statewise"`` the two are the
            multipliers of two constraints, the measured episode risk under D and the critic's Risk(s, a) <= d state
            by state: the actor's coefficient at s is ``lambda + kappa(s)``. lambda sets the level every state
            carries; kappa(s), learning from the critic as before, adds where the critic sees no feasible action.
        normalize_actor: divide the actor's loss by ``1 + coefficient`` (OmniSafe, FSRL and SafePO do, so that a
            large multiplier does not blow up the actor's step).
    """

    def __init__(
        self,
        cost_critic: CostCritic,
        risk: RiskMeasure,
        threshold: float,
        *,
        lagrange: LagrangeMultiplier | StatewiseLagrange | None = None,
        dual: str = "batch",
        gamma: float = 0.99,
        augmented_scale: float = 0.0,
        nonnegative_coefficient: bool = False,
        adaptive_risk_level: bool = False,
        measured: MeasuredMultiplier | None = None,
        normalize_actor: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(cost_critic, CostCritic):
            raise ValueError(f"cost_critic must be a CostCritic; got {type(cost_critic).__name__}.")
        if not isinstance(risk, RiskMeasure):
            raise ValueError(f"risk must be a RiskMeasure; got {type(risk).__name__}.")
        threshold = check_nonnegative_number(threshold, "threshold (the per-step threshold d)")
        check_probability(gamma, "gamma")
        if not augmented_scale >= 0:
            raise ValueError(f"augmented_scale must be >= 0; got {augmented_scale}.")
        if adaptive_risk_level and not risk.uses_alpha:
            raise ValueError(
                f"adaptive_risk_level needs a risk measure with a tail level; {type(risk).__name__} has none."
            )
        self.cost_critic = cost_critic
        self.risk = risk
        check_choice(dual, "dual", DUALS)
        self.lagrange = lagrange if lagrange is not None else LagrangeMultiplier()
        if (dual == "statewise") != isinstance(self.lagrange, StatewiseLagrange):
            raise ValueError(
                f"dual={dual!r} needs a {'StatewiseLagrange' if dual == 'statewise' else 'LagrangeMultiplier'}."
            )
        self.dual = dual
        self.threshold, self.gamma = float(threshold), float(gamma)
        self.augmented_scale, self.nonnegative_coefficient = float(augmented_scale), nonnegative_coefficient
        self.adaptive_risk_level = adaptive_risk_level
        if measured is not None and not isinstance(measured, MeasuredMultiplier):
            raise ValueError(f"measured must be a MeasuredMultiplier; got {type(measured).__name__}.")
        self.measured, self.normalize_actor = measured, bool(normalize_actor)

    @property
    def out_keys(self) -> list[str]:
        """The entries :meth:`ConstraintHost.constraint_terms` writes."""
        return ["loss_cost_critic", "loss_lagrange"]

    @property
    def diagnostic_keys(self) -> list[str]:
        """The entries :meth:`diagnostics` writes (:meth:`ConstraintHost.diagnostics`)."""
        keys = ["risk", "kappa"]
        if self.measured is not None:
            keys += ["measured_cost", "measured_risk", "measured_episodes", "lambda"]
        keys += ["kappa_max", "infeasible_states"] if self.dual == "statewise" else []
        if isinstance(self.cost_critic, GMMCostCritic):
            keys += ["cost_weight_mean", "risk_argmax_share", "dead_components", "dead_cvar_max"]
            keys += ["risk_argmax_dead"]
        return keys + (["risk_level"] if self.adaptive_risk_level else [])

    def dual_parameters(self) -> list[nn.Parameter]:
        """The parameters of the dual weight(s) that the loss's optimizer steps."""
        if self.measured is None:
            return list(self.lagrange.parameters())
        # With one kappa the measured multiplier replaces it; kappa(s) still learns where it decides the states.
        statewise = list(self.lagrange.parameters()) if self.dual == "statewise" else []
        return statewise + list(self.measured.parameters())

    def kappa(self, observation: Tensor | None = None) -> Tensor:
        """The dual weight: a scalar (a measured multiplier's lambda where it replaces kappa), or kappa(s)
        ``[*batch]`` at ``observation`` for ``dual="statewise"``."""
        if self.dual == "statewise":
            return self.lagrange(observation)
        return self.lagrange() if self.measured is None else self.measured()

    def actor_risk_weight(self, risk_data: Tensor, observation: Tensor | None = None) -> Tensor:
        """The detached weight of ``Risk(s, pi(s))`` in the actor's loss (see the class docstring): a scalar, or one
        per state ``[*batch]`` for ``dual="statewise"``."""
        with torch.no_grad():
            if self.measured is not None:
                if self.dual != "statewise":
                    return self.measured().detach().clone()
                # Two constraints, two multipliers: lambda on the measured episode risk, kappa(s) on the critic's.
                return self.measured() + self.kappa(observation)
            coefficient = self.kappa(observation)
            if self.dual == "batch":
                coefficient = coefficient + self.augmented_scale * (risk_data.mean() - self.threshold)
            return coefficient.clamp_min(0) if self.nonnegative_coefficient else coefficient

    def dual_loss(self, risk: Tensor, threshold: float, observation: Tensor | None = None) -> Tensor:
        """The dual weight's loss on ``risk`` (possibly empty: then 0, no gradient to the weight); with a measured
        multiplier its own loss (:meth:`MeasuredMultiplier.loss`), plus kappa(s)'s where the dual is state-wise."""
        if self.measured is not None and self.dual != "statewise":
            return self.measured.loss()
        measured = 0.0 if self.measured is None else self.measured.loss()
        if self.dual == "statewise":
            return self.lagrange.loss(risk, threshold, observation) + measured
        return self.lagrange.loss(risk, threshold) if risk.numel() else self.lagrange() * 0.0

    def diagnostics(
        self,
        mixture: tuple[Tensor, Tensor, Tensor],
        risk: Tensor,
        risk_level: Tensor | None = None,
        kappa: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """What to log, from the batch's mixture and risk: mean risk, kappa, and for GMM critics the mean weights,
        the histogram of the component with the largest CVaR (SCVaR's arg-max), the mean number of dead components
        (weight below :data:`DEAD_WEIGHT`) per state-action pair, the largest CVaR among them (0 if none) and the
        fraction of pairs whose SCVaR arg-max is a dead component. ``kappa``: the dual weight used (kappa(s) of the
        batch's states for ``dual="statewise"``: its mean, its largest, and the share of states at the cap, whose
        constraint looks infeasible, are logged)."""
        kappa = self.kappa() if kappa is None else kappa
        out = {"risk": risk.detach().mean(), "kappa": kappa.detach().mean()}
        if self.measured is not None:
            # Beside the critic's risk, what the episodes measured: J_C, the window's risk and how many it holds.
            out["measured_cost"] = self.measured.measured_cost()
            out["measured_risk"] = self.measured.measured_risk()
            out["measured_episodes"] = torch.tensor(float(self.measured.episodes))
            out["lambda"] = self.measured().detach().clone()
        if self.dual == "statewise":
            # A state whose kappa(s) sits at the cap looks infeasible: no action there meets Risk <= d.
            out["kappa_max"] = kappa.detach().max()
            out["infeasible_states"] = (kappa.detach() >= self.lagrange.cap * (1 - 1e-6)).float().mean()
        if isinstance(self.cost_critic, GMMCostCritic):
            with torch.no_grad():
                loc, scale, weight = mixture
                # A per-sample level [*batch] or [*batch, 1] broadcasts over the components [*batch, K].
                level = getattr(self.risk, "alpha", None) or 1.0
                if risk_level is not None:
                    level = risk_level if risk_level.shape == (*loc.shape[:-1], 1) else risk_level.unsqueeze(-1)
                cvar = gaussian_cvar(loc, scale, level)
                worst = cvar.argmax(-1, keepdim=True)
                dead = weight < DEAD_WEIGHT
                out["cost_weight_mean"] = weight.reshape(-1, weight.shape[-1]).mean(0)
                argmax_share = torch.nn.functional.one_hot(worst.flatten(), loc.shape[-1]).float().mean(0)
                out["risk_argmax_share"] = argmax_share
                out["dead_components"] = dead.float().sum(-1).mean()
                dead_cvar = torch.where(dead, cvar, torch.full_like(cvar, -math.inf)).amax()
                out["dead_cvar_max"] = torch.where(dead_cvar.isfinite(), dead_cvar, torch.zeros_like(dead_cvar))
                out["risk_argmax_dead"] = dead.gather(-1, worst).float().mean()
        if risk_level is not None:
            out["risk_level"] = risk_level.detach().mean()
        return out

    def extra_repr(self) -> str:
        return f"cost_critic={type(self.cost_critic).__name__}, threshold={self.threshold:.4g}, gamma={self.gamma}"


class ConstraintHost:
    """Mixin of a TorchRL :class:`~torchrl.objectives.LossModule` that hosts a :class:`CostConstraint`.

    The host calls :meth:`_register_constraint` at the end of its ``__init__``; its ``_AcceptedKeys`` have
    ``action``, ``terminated`` (read under ``"next"``), ``cost`` (read under ``"next"``) and ``risk_level``.
    The cost critic's parameters are ``cost_critic_network_params`` (``[E, ...]`` for an ensemble of E members) and
    their target copy ``target_cost_critic_network_params``; the constraint's dual weight lives in
    ``constraint.lagrange``. Every tensor appears once in ``state_dict()``.
    """

    constraint: CostConstraint | None
    cost_critic_network: TensorDictModule
    cost_critic_network_params: TensorDictParams
    target_cost_critic_network_params: TensorDictParams

    def _register_constraint(self, constraint: CostConstraint | None) -> None:
        if constraint is not None and not isinstance(constraint, CostConstraint):
            raise ValueError(f"constraint must be a CostConstraint; got {type(constraint).__name__}.")
        self.constraint = constraint
        if constraint is None:
            return
        members = constraint.cost_critic.num_members
        self.convert_to_functional(
            constraint.cost_critic.network,
            "cost_critic_network",
            expand_dim=members if members > 1 else None,
            create_target_params=True,
        )
        self._vmap_cost_critic = (
            vmapped(self.cost_critic_network, (None, 0), randomness="different") if members > 1 else None
        )
        first_layer = next((m for m in constraint.cost_critic.network.modules() if isinstance(m, nn.Linear)), None)
        self._cost_critic_in_features = None if first_layer is None else first_layer.in_features

    def observe_episodes(self, data: TensorDictBase, frames: int) -> None:
        """Feed a measured multiplier (``constraint.measured``) the costs of the training episodes that finished in
        a collected batch, ``("next", "episode_cost")`` where ``("next", "done")``, and the run's frame count; nothing
        for a critic-driven dual. Call it once per collected batch, before its updates."""
        if self.constraint is None or self.constraint.measured is None:
            return
        done, cost = data.get(("next", "done"), None), data.get(("next", "episode_cost"), None)
        if done is None or cost is None:  # a batch without new frames
            self.constraint.measured.record(torch.zeros(0), frames)
            return
        self.constraint.measured.record(cost[done.expand_as(cost)], frames)

    def _check_input_sizes(self, tensordict: TensorDictBase) -> None:
        """Raise a ``ValueError`` naming the sizes when the batch's entries do not fit the cost critic's input layer
        (a shape check, no computation), instead of a matrix-product error deep in torch."""
        if self.constraint is None or self._cost_critic_in_features is None:
            return
        keys = list(self.cost_critic_network.in_keys)
        sizes = {key: tensordict.get(key).shape[-1] for key in keys if key in tensordict.keys(include_nested=True)}
        if len(sizes) == len(keys) and sum(sizes.values()) != self._cost_critic_in_features:
            raise ValueError(
                f"the networks were built for inputs of {self._cost_critic_in_features} features in all "
                f"({' + '.join(map(str, keys))}); the batch has {sizes}: is it from another environment?"
            )

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            keys = list(super().out_keys)  # the base loss's, which it caches in _out_keys
            if self.constraint is not None:
                keys += [key for key in self._constraint_out_keys() if key not in keys]
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    def _constraint_out_keys(self) -> list[str]:
        return self.constraint.out_keys

    def _dual_observation(self, tensordict: TensorDictBase) -> Tensor | None:
        """The states kappa(s) is read at (``dual="statewise"``), else None."""
        return tensordict.get(self.tensor_keys.observation) if self.constraint.dual == "statewise" else None

    def _dual_inputs(self, tensordict: TensorDictBase, risk_policy: Tensor) -> dict[str, Tensor | None]:
        """What the dual weight learns from, by ``constraint.dual``: the batch's own actions (``"batch"``, the
        default of :meth:`constraint_terms`), the policy's actions state by state (``"statewise"``) or at the
        initial states only (``"initial"``, ``is_init``)."""
        dual = self.constraint.dual
        if dual == "batch":
            return {}
        if dual == "statewise":
            return {"dual_risk": risk_policy.detach(), "observation": self._dual_observation(tensordict)}
        first = tensordict.get(self.tensor_keys.is_init).reshape(risk_policy.shape)
        return {"dual_risk": risk_policy.detach()[first]}

    # --- the cost critic -----------------------------------------------------------------------------------------

    def _cost_critic_output(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*self.cost_critic_network.in_keys, strict=False)
        missing = [key for key in self.cost_critic_network.in_keys if key not in inputs.keys(include_nested=True)]
        if missing:
            raise KeyError(f"the cost critic reads {missing}, missing from the input tensordict.")
        if self._vmap_cost_critic is not None:
            return self._vmap_cost_critic(inputs, params)
        # Detached or target parameters go in as they are: wrapping them as Parameters would break a compiled graph.
        with params.to_module(self.cost_critic_network, preserve_module_state=False):
            return self.cost_critic_network(inputs)

    def cost_critic_prediction(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The cost critic's raw output at the tensordict's (observation, action), with gradient to its
        parameters."""
        return self._cost_critic_output(tensordict, self.cost_critic_network_params)

    def cost_distribution(
        self, tensordict: TensorDictBase, *, detach_params: bool = False
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The critic's cost-return mixture ``(loc, scale, weight)`` ``[*batch, K]`` at the tensordict's
        (observation, action). With ``detach_params`` gradients reach the inputs (the action) but not the critic."""
        params = self.cost_critic_network_params
        output = self._cost_critic_output(tensordict, params.detach() if detach_params else params)
        return self.constraint.cost_critic.mixture(output)

    def risk_of(
        self, tensordict: TensorDictBase, risk_level: Tensor | None = None, *, detach_params: bool = True
    ) -> Tensor:
        """``Risk(s, a)`` ``[*batch]`` at the tensordict's (observation, action), with a per-sample tail level
        where the constraint is adaptive."""
        return self.constraint.risk(*self.cost_distribution(tensordict, detach_params=detach_params), alpha=risk_level)

    def cost_critic_target(self, tensordict: TensorDictBase, prediction: TensorDictBase) -> tuple[Tensor, ...]:
        """The critic kind's regression target (detached, each ``[*batch, n]``), bootstrapped from the *target*
        critic at the next step; an (s, a) critic needs the next action at ``("next", action)``, drawn from the
        current policy, a state critic (PPO) only the next state. ``prediction``: the output of
        :meth:`cost_critic_prediction` on the same batch."""
        keys = self.tensor_keys
        next_tensordict = tensordict.get("next")
        reads_action = keys.action in self.cost_critic_network.in_keys
        if reads_action and keys.action not in next_tensordict.keys(include_nested=True):
            raise KeyError(
                f"the cost critic needs the next action at ('next', {keys.action!r}), drawn from the current policy "
                "(a' ~ pi(s')), to bootstrap."
            )
        batch_shape = tensordict.batch_size
        cost = _read_cost(tensordict, keys.cost, batch_shape)
        terminated = check_batch_entry(
            tensordict.get(("next", keys.terminated)), f"('next', {keys.terminated!r})", batch_shape
        ).bool()
        with torch.no_grad():
            bootstrap = self._cost_critic_output(next_tensordict, self.target_cost_critic_network_params)
            return self.constraint.cost_critic.regression_target(
                prediction.detach(), bootstrap, cost, terminated, self.constraint.gamma
            )

    def cost_critic_loss(
        self,
        tensordict: TensorDictBase,
        prediction: TensorDictBase | None = None,
        target: tuple[Tensor, ...] | None = None,
    ) -> Tensor:
        """Per-sample loss of the cost critic ``[*batch]``: its ``prediction`` (default
        :meth:`cost_critic_prediction`) against ``target`` (default :meth:`cost_critic_target`)."""
        if prediction is None:
            prediction = self.cost_critic_prediction(tensordict)
        if target is None:
            target = self.cost_critic_target(tensordict, prediction)
        return self.constraint.cost_critic.regression_loss(prediction, target)

    # --- the constraint's terms ----------------------------------------------------------------------------------

    def constraint_terms(
        self,
        tensordict: TensorDictBase,
        prediction: TensorDictBase,
        target: tuple[Tensor, ...],
        risk_data: Tensor,
        *,
        dual_risk: Tensor | None = None,
        dual_threshold: float | None = None,
        observation: Tensor | None = None,
        weights: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """``loss_cost_critic`` (the kind's regression of ``prediction`` on ``target``) and ``loss_lagrange``
        (Eq. 22: ``kappa * mean(d - risk)`` on ``dual_risk``, by default ``risk_data``, the risk at the batch's own
        actions; 0 with no gradient to kappa when ``dual_risk`` is empty; for ``dual="statewise"`` kappa(s) at
        ``observation``, the states of ``dual_risk``)."""
        constraint = self.constraint
        dual_risk = risk_data if dual_risk is None else dual_risk
        threshold = constraint.threshold if dual_threshold is None else dual_threshold
        loss_lagrange = constraint.dual_loss(dual_risk, threshold, observation)
        loss_cost_critic = self._reduce_loss(
            self.cost_critic_loss(tensordict, prediction, target), tensordict=tensordict, weights=weights
        )
        return {"loss_cost_critic": loss_cost_critic, "loss_lagrange": loss_lagrange}

    def _risk_level(self, tensordict: TensorDictBase) -> Tensor | None:
        """The adaptive tail level alpha(s) ``[*batch]`` at the batch's states, where the constraint has one."""
        return None

    @torch.no_grad()
    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """What to log of the constraint at a batch (:meth:`CostConstraint.diagnostics`: mean risk at the batch's
        own actions, kappa, and for GMM critics the weights, dead components and SCVaR's arg-max): empty without a
        constraint. Apart from ``forward`` so that only the updates that are logged pay for it, and so that a
        compiled update holds no logging."""
        if self.constraint is None:
            return TensorDict({}, [])
        mixture = self.cost_distribution(tensordict)
        risk_level = self._risk_level(tensordict)
        risk = self.constraint.risk(*mixture, alpha=risk_level)
        kappa = self.constraint.kappa(self._dual_observation(tensordict))
        return TensorDict(self.constraint.diagnostics(mixture, risk, risk_level, kappa), [])


def _read_cost(tensordict: TensorDictBase, key: NestedKey, batch_shape: torch.Size) -> Tensor:
    nested = ("next", *key) if isinstance(key, tuple) else ("next", key)
    if nested not in tensordict.keys(include_nested=True):
        raise KeyError(
            f"no cost at {nested} in the batch: the environment must write its per-step cost there "
            "(see torchrl_scvar.envs), or rename the key with set_keys(cost=...)."
        )
    cost = check_batch_entry(tensordict.get(nested), str(nested), batch_shape)
    if not cost.is_floating_point():
        raise ValueError(f"the cost at {nested} must be a floating-point tensor; got {cost.dtype}.")
    # One reduction per update; a compiled update leaves it to the recipe's per-batch check (no graph break).
    if not torch.compiler.is_compiling() and not bool(torch.isfinite(cost).all()):
        raise ValueError(f"the cost at {nested} has NaN or infinite values: check the environment's cost.")
    return cost


class ConstrainedLoss(ConstraintHost):
    """Mixin that adds a :class:`CostConstraint` to a TorchRL actor-critic loss with ``actor_network`` and
    ``actor_network_params`` (TD3, DDPG, ...): build the class with :func:`constrained`.

    The output is the base loss's, plus the constraint's terms (:meth:`ConstraintHost.constraint_terms`) and
    ``actor_risk_weight``, and ``loss_actor`` gains ``coefficient * mean Risk(s, pi(s))`` (then divided by ``1 +
    coefficient``, its batch mean for kappa(s), where the constraint's ``normalize_actor`` says so). The actor runs
    once more on s (with gradient, for the penalty) and on s' (without, for the cost critic's bootstrap action) in
    ``exploration_type``. Every target, the base's and the cost critic's, is a direct child, so one
    ``SoftUpdate(loss)`` updates them all.

    Keyword Args:
        constraint: the constraint.
        exploration_type: how the actor acts for the penalty and the bootstrap (default: deterministic, right for
            TD3 and DDPG; use ``ExplorationType.RANDOM`` for stochastic policies).
        *args, **kwargs: the base loss's arguments.
    """

    @dataclass
    class _ConstraintKeys:
        """Keys the constraint reads, on top of the base loss's: ``cost`` (under ``"next"``), ``risk_level``, and
        ``observation`` and ``is_init`` for the state-wise and initial-state duals."""

        cost: NestedKey = "cost"
        risk_level: NestedKey = "risk_level"
        observation: NestedKey = "observation"
        is_init: NestedKey = "is_init"

    def __init__(
        self,
        *args,
        constraint: CostConstraint,
        exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        if constraint is None:
            raise ValueError("constraint must be a CostConstraint; got None.")
        self.exploration_type = exploration_type
        self._register_constraint(constraint)
        self._check_action_key()

    def _check_action_key(self) -> None:
        action_key = self.tensor_keys.action
        if action_key not in self.actor_network.out_keys:
            raise ValueError(
                f"the actor writes {self.actor_network.out_keys} but the constraint reads the action at "
                f"{action_key!r}: rename one with loss.set_keys(action=...)."
            )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        if getattr(self, "constraint", None) is not None:
            self._check_action_key()

    def _constraint_out_keys(self) -> list[str]:
        return [*self.constraint.out_keys, "actor_risk_weight"]

    def _act(self, tensordict: TensorDictBase) -> Tensor:
        actor_input = tensordict.select(*self.actor_network.in_keys, strict=False).copy()
        with set_exploration_type(self.exploration_type), self.actor_network_params.to_module(self.actor_network):
            return self.actor_network(actor_input).get(self.tensor_keys.action)

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_input_sizes(tensordict)
        out = super().forward(tensordict.copy())
        action_key = self.tensor_keys.action
        critic_batch = tensordict.copy()
        with torch.no_grad():
            critic_batch.set(("next", action_key), self._act(tensordict.get("next")))
        prediction = self.cost_critic_prediction(tensordict)
        with torch.no_grad():
            risk_data = self.constraint.risk(*self.constraint.cost_critic.mixture(prediction.detach()))
        policy_input = tensordict.select(*self.cost_critic_network.in_keys, strict=False).copy()
        policy_input.set(action_key, self._act(tensordict))
        coefficient = self.constraint.actor_risk_weight(risk_data, self._dual_observation(tensordict))
        risk_policy = self.risk_of(policy_input)
        loss_actor = out.get("loss_actor") + (coefficient * risk_policy).mean()
        if self.constraint.normalize_actor:
            # The base loss comes reduced: one divisor, exact for one kappa, the batch mean for kappa(s).
            loss_actor = loss_actor / (1 + coefficient.mean())
        out.set("loss_actor", loss_actor)
        terms = self.constraint_terms(
            critic_batch,
            prediction,
            self.cost_critic_target(critic_batch, prediction),
            risk_data,
            **self._dual_inputs(tensordict, risk_policy),
        )
        return out.update({**terms, "actor_risk_weight": coefficient.mean()})


@functools.cache
def constrained(loss_class: type[LossModule]) -> type[LossModule]:
    """The subclass of a TorchRL loss class that takes a ``constraint=`` (see :class:`ConstrainedLoss`), e.g.::

    loss = constrained(TD3Loss)(actor, qvalue, action_spec=spec, constraint=make_constraint("gmm_ssac", ...))
    updater = SoftUpdate(loss, tau=0.005)  # the reward critics' and the cost critic's targets
    """
    if not (isinstance(loss_class, type) and issubclass(loss_class, LossModule)):
        raise ValueError(f"loss_class must be a torchrl LossModule class; got {loss_class!r}.")

    @dataclass
    class _AcceptedKeys(loss_class._AcceptedKeys, ConstrainedLoss._ConstraintKeys):
        pass

    _AcceptedKeys.__doc__ = f"{loss_class.__name__}'s keys and the constraint's (cost, risk_level)."
    return type(
        f"Constrained{loss_class.__name__}",
        (ConstrainedLoss, loss_class),
        {"_AcceptedKeys": _AcceptedKeys, "default_keys": _AcceptedKeys, "__module__": __name__},
    )
