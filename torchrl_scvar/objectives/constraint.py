"""The risk constraint ``Risk(s, a) <= d`` as a TorchRL loss: a cost critic, a risk measure and a dual weight.

:class:`CostConstraint` is the piece to drop into any actor-critic loss: it trains the cost critic
(``loss_cost_critic``), the dual weight (``loss_lagrange``), and gives the actor its penalty
``coefficient * Risk(s, pi(s))``. :class:`SafeSACLoss` builds it into SAC; :class:`ConstrainedLoss` attaches it
to any other TorchRL loss with an actor (TD3, DDPG, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _vmap_func

from torchrl_scvar._validation import check_batch_entry, check_probability, validation
from torchrl_scvar.objectives.cost_critics import CostCritic, GMMCostCritic
from torchrl_scvar.objectives.lagrange import LagrangeMultiplier
from torchrl_scvar.risk import RiskMeasure, gaussian_cvar

__all__ = ["ConstrainedLoss", "CostConstraint", "adopt_targets"]


def adopt_targets(host: LossModule, child: LossModule) -> None:
    """Register ``child``'s parameter sets and target parameters on ``host`` too, so that one
    ``SoftUpdate(host)`` updates every target (TorchRL's updaters look only at a loss's direct children)."""
    for name, module in list(child.named_children()):
        if name.startswith("target_") and name.endswith("_params"):
            source = name[len("target_") :]
            setattr(host, source, getattr(child, source))
            setattr(host, name, module)
            host._has_update_associated.setdefault(source[: -len("_params")], False)
    host._has_update_associated.update(child._has_update_associated)
    child._has_update_associated = host._has_update_associated


class CostConstraint(LossModule):
    """A cost critic, a risk measure and a Lagrange multiplier for the constraint ``Risk(s, a) <= d``.

    Losses (:meth:`forward`):
        - ``loss_cost_critic``: the critic kind's regression (see :mod:`~torchrl_scvar.objectives.cost_critics`),
          bootstrapped from the target critic at ``(s', a')``; the next action ``a'`` must be in the input at
          ``("next", action)``, drawn from the current policy.
        - ``loss_lagrange``: ``kappa * mean(d - Risk(s, a))`` on the batch's own actions (Eq. 22), the risk
          detached.

    The actor's penalty is ``coefficient * Risk(s, pi(s))`` with the critic's parameters detached (the actor gets
    gradient from the risk through the action only) and ``coefficient = kappa + augmented_scale * mean(Risk(s, a)
    - d)``, detached: plain kappa for GMM-SSAC and SAC-Lag, WC-SAC's ``beta - damp`` with ``augmented_scale =
    damp_scale``, and CAL's augmented-Lagrangian coefficient with ``nonnegative_coefficient=True``
    (``max(0, lambda + c * mean(UCB - d))``).

    Args:
        cost_critic: a cost-critic kind wrapping its network (its parameters move into this loss, with a target
            copy that ``SoftUpdate`` updates).
        risk: the risk measure, e.g. :class:`~torchrl_scvar.SCVaR`.
        threshold: the per-step threshold d >= 0 (Eq. 19, :func:`~torchrl_scvar.discounted_threshold`).

    Keyword Args:
        lagrange: the dual weight (default :class:`LagrangeMultiplier` with its defaults).
        gamma: the cost discount in (0, 1].
        augmented_scale: >= 0, see above.
        nonnegative_coefficient: clamp the actor's coefficient at 0.
        adaptive_risk_level: read a per-sample tail level alpha(s) from ``risk_level`` (written by the actor).
        reduction: how :meth:`forward` reduces the critic's per-sample loss, ``"mean"`` or ``"sum"``.

    Keys (``set_keys``): ``action``, ``cost`` and ``terminated`` (read under ``"next"``), ``risk_level``.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of :class:`CostConstraint`.

        Attributes:
            action: the action; the next action is read at ``("next", action)``. Defaults to ``"action"``.
            cost: the per-step cost, read under ``"next"``. Defaults to ``"cost"``.
            terminated: the terminal flag, read under ``"next"``. Defaults to ``"terminated"``.
            risk_level: the per-sample tail level of the adaptive-alpha variant. Defaults to ``"risk_level"``.
        """

        action: NestedKey = "action"
        cost: NestedKey = "cost"
        terminated: NestedKey = "terminated"
        risk_level: NestedKey = "risk_level"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    cost_critic_network: TensorDictModule
    cost_critic_network_params: TensorDictParams
    target_cost_critic_network_params: TensorDictParams

    def __init__(
        self,
        cost_critic: CostCritic,
        risk: RiskMeasure,
        threshold: float,
        *,
        lagrange: LagrangeMultiplier | None = None,
        gamma: float = 0.99,
        augmented_scale: float = 0.0,
        nonnegative_coefficient: bool = False,
        adaptive_risk_level: bool = False,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.reduction = reduction
        if not isinstance(cost_critic, CostCritic):
            raise ValueError(f"cost_critic must be a CostCritic; got {type(cost_critic).__name__}.")
        if not isinstance(risk, RiskMeasure):
            raise ValueError(f"risk must be a RiskMeasure; got {type(risk).__name__}.")
        if not isinstance(threshold, (int, float)) or not threshold >= 0:
            raise ValueError(f"threshold (the cost limit d) must be a number >= 0; got {threshold!r}.")
        check_probability(gamma, "gamma")
        if not augmented_scale >= 0:
            raise ValueError(f"augmented_scale must be >= 0; got {augmented_scale}.")
        if adaptive_risk_level and not risk.uses_alpha:
            raise ValueError(
                f"adaptive_risk_level needs a risk measure with a tail level; {type(risk).__name__} has none."
            )
        self.cost_critic = cost_critic
        self.risk = risk
        self.lagrange = lagrange if lagrange is not None else LagrangeMultiplier()
        self.threshold, self.gamma = float(threshold), float(gamma)
        self.augmented_scale, self.nonnegative_coefficient = float(augmented_scale), nonnegative_coefficient
        self.adaptive_risk_level = adaptive_risk_level
        members = cost_critic.num_members
        self.convert_to_functional(
            cost_critic.network,
            "cost_critic_network",
            expand_dim=members if members > 1 else None,
            create_target_params=True,
        )
        self._vmap_critic = (
            _vmap_func(self.cost_critic_network, (None, 0), randomness="different") if members > 1 else None
        )
        self._tensor_keys = self._AcceptedKeys()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        critic_inputs = list(self.cost_critic_network.in_keys)
        return [
            *critic_inputs,
            *(("next", key) for key in critic_inputs),
            ("next", keys.cost),
            ("next", keys.terminated),
        ]

    # --- the critic ----------------------------------------------------------------------------------------------

    def _critic_output(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*self.cost_critic_network.in_keys, strict=False)
        missing = [key for key in self.cost_critic_network.in_keys if key not in inputs.keys(include_nested=True)]
        if missing:
            raise KeyError(f"the cost critic reads {missing}, missing from the input tensordict.")
        if self._vmap_critic is not None:
            return self._vmap_critic(inputs, params)
        with params.to_module(self.cost_critic_network):
            return self.cost_critic_network(inputs)

    def cost_distribution(
        self, tensordict: TensorDictBase, *, detach_params: bool = False
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The critic's cost-return mixture ``(loc, scale, weight)`` ``[*batch, K]`` at the tensordict's
        (observation, action). With ``detach_params`` gradients reach the inputs (the action) but not the critic."""
        params = self.cost_critic_network_params
        output = self._critic_output(tensordict, params.detach() if detach_params else params)
        return self.cost_critic.mixture(output)

    def risk_of(
        self, tensordict: TensorDictBase, risk_level: Tensor | None = None, *, detach_params: bool = True
    ) -> Tensor:
        """``Risk(s, a)`` ``[*batch]`` at the tensordict's (observation, action), with a per-sample tail level
        where the constraint is adaptive."""
        return self.risk(*self.cost_distribution(tensordict, detach_params=detach_params), alpha=risk_level)

    def predict(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The critic's raw output at the tensordict's (observation, action), with gradient to its parameters."""
        return self._critic_output(tensordict, self.cost_critic_network_params)

    def cost_critic_target(self, tensordict: TensorDictBase, prediction: TensorDictBase) -> tuple[Tensor, ...]:
        """The critic kind's regression target (detached, each ``[*batch, n]``), bootstrapped from the target critic
        at the next step; an (s, a) critic needs the next action at ``("next", action)``, a state critic (PPO) only
        the next state. ``prediction``: the output of :meth:`predict` on the same batch."""
        keys = self.tensor_keys
        next_tensordict = tensordict.get("next")
        reads_action = keys.action in self.cost_critic_network.in_keys
        if reads_action and keys.action not in next_tensordict.keys(include_nested=True):
            raise KeyError(
                f"CostConstraint needs the next action at ('next', {keys.action!r}), drawn from the current policy "
                "(a' ~ pi(s')), to bootstrap the cost critic."
            )
        batch_shape = tensordict.batch_size
        cost = _read_cost(tensordict, keys.cost, batch_shape)
        terminated = check_batch_entry(
            tensordict.get(("next", keys.terminated)), f"('next', {keys.terminated!r})", batch_shape
        ).bool()
        with torch.no_grad():
            bootstrap = self._critic_output(next_tensordict, self.target_cost_critic_network_params)
            return self.cost_critic.regression_target(prediction.detach(), bootstrap, cost, terminated, self.gamma)

    def cost_critic_loss(
        self,
        tensordict: TensorDictBase,
        prediction: TensorDictBase | None = None,
        target: tuple[Tensor, ...] | None = None,
    ) -> Tensor:
        """Per-sample loss of the cost critic ``[*batch]``. ``prediction``: the output of :meth:`predict` on the
        same batch, if already computed; ``target``: its :meth:`cost_critic_target`, if already computed."""
        if prediction is None:
            prediction = self.predict(tensordict)
        if target is None:
            target = self.cost_critic_target(tensordict, prediction)
        return self.cost_critic.regression_loss(prediction, target)

    # --- the dual ------------------------------------------------------------------------------------------------

    def actor_coefficient(self, risk_data: Tensor) -> Tensor:
        """The detached weight of ``Risk(s, pi(s))`` in the actor's loss (see the class docstring)."""
        with torch.no_grad():
            coefficient = self.lagrange() + self.augmented_scale * (risk_data.mean() - self.threshold)
            return coefficient.clamp_min(0) if self.nonnegative_coefficient else coefficient

    def lagrange_loss(self, risk_data: Tensor) -> Tensor:
        """Eq. 22 on the batch's own actions."""
        return self.lagrange.loss(risk_data, self.threshold)

    def diagnostics(
        self, mixture: tuple[Tensor, Tensor, Tensor], risk: Tensor, risk_level: Tensor | None = None
    ) -> dict[str, Tensor]:
        """What to log, from the batch's mixture and risk: mean risk, kappa, and for GMM critics the mean weights
        and the histogram of the component with the largest CVaR (SCVaR's arg-max)."""
        out = {"risk": risk.detach().mean(), "kappa": self.lagrange().detach()}
        if isinstance(self.cost_critic, GMMCostCritic):
            with torch.no_grad():
                loc, scale, weight = mixture
                level = risk_level.unsqueeze(-1) if risk_level is not None else getattr(self.risk, "alpha", None) or 1.0
                worst = gaussian_cvar(loc, scale, level).argmax(-1).flatten()
                out["cost_weight_mean"] = weight.reshape(-1, weight.shape[-1]).mean(0)
                out["risk_component_histogram"] = torch.bincount(worst, minlength=loc.shape[-1]).float() / worst.numel()
        if risk_level is not None:
            out["risk_level"] = risk_level.detach().mean()
        return out

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_cost_critic``, ``loss_lagrange`` and diagnostics (the risk level, if adaptive, read from the
        input). The actor's penalty is not here: it needs the policy's action with gradient (see
        :class:`ConstrainedLoss` and :class:`SafeSACLoss`)."""
        risk_level = tensordict.get(self.tensor_keys.risk_level) if self.adaptive_risk_level else None
        prediction = self.predict(tensordict)
        with torch.no_grad():
            mixture = self.cost_critic.mixture(prediction.detach())
            risk_data = self.risk(*mixture, alpha=risk_level)
        out = {
            "loss_cost_critic": self._reduce_loss(self.cost_critic_loss(tensordict, prediction), tensordict=tensordict),
            "loss_lagrange": self.lagrange_loss(risk_data),
            **self.diagnostics(mixture, risk_data, risk_level),
        }
        return TensorDict(out, batch_size=[])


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
    return cost


class ConstrainedLoss(LossModule):
    """Any TorchRL actor-critic loss with a :class:`CostConstraint` attached.

    The output is the base loss's, plus the constraint's ``loss_cost_critic``, ``loss_lagrange`` and diagnostics,
    and ``loss_actor`` gains ``coefficient * mean Risk(s, pi(s))``. The actor runs once more on s (with gradient,
    for the penalty) and on s' (without, for the cost critic's bootstrap action) in the exploration mode given.
    Every target, the base's and the constraint's, is updated by one ``SoftUpdate(constrained_loss)``.

    Args:
        loss: the base loss, e.g. ``torchrl.objectives.TD3Loss``.
        constraint: the constraint.
        actor_network: the policy (the module whose parameters the base loss trains), writing ``action``.
        exploration_type: how the actor acts for the penalty and the bootstrap (default: deterministic, right for
            TD3 and DDPG; use ``ExplorationType.RANDOM`` for stochastic policies).
    """

    def __init__(
        self,
        loss: LossModule,
        constraint: CostConstraint,
        actor_network: TensorDictModule,
        *,
        exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    ) -> None:
        super().__init__()
        if not isinstance(loss, LossModule) or not isinstance(constraint, CostConstraint):
            raise ValueError("ConstrainedLoss takes a torchrl LossModule and a CostConstraint.")
        action_key = constraint.tensor_keys.action
        if action_key not in actor_network.out_keys:
            raise ValueError(
                f"the actor writes {actor_network.out_keys} but the constraint reads the action at {action_key!r}: "
                "rename one with constraint.set_keys(action=...)."
            )
        self.loss, self.constraint, self.exploration_type = loss, constraint, exploration_type
        self.__dict__["actor_network"] = actor_network
        adopt_targets(self, loss)
        adopt_targets(self, constraint)

    def _act(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(self.exploration_type):
            return self.actor_network(tensordict.select(*self.actor_network.in_keys, strict=False).copy())

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.loss(tensordict.copy())
        action_key = self.constraint.tensor_keys.action
        with torch.no_grad():
            next_action = self._act(tensordict.get("next")).get(action_key)
        constrained = tensordict.copy()
        constrained.set(("next", action_key), next_action)
        constraint_out = self.constraint(constrained)
        acting = self._act(tensordict)
        policy_input = tensordict.select(*self.constraint.cost_critic_network.in_keys, strict=False).copy()
        policy_input.set(action_key, acting.get(action_key))
        coefficient = self.constraint.actor_coefficient(constraint_out.get("risk"))
        penalty = coefficient * self.constraint.risk_of(policy_input).mean()
        out.set("loss_actor", out.get("loss_actor") + penalty)
        return out.update(constraint_out)
