"""Any TorchRL actor-critic loss with a cost constraint: :func:`constrained` (TD3, DDPG, ...)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from torchrl_scvar._validation import (
    validation,
)
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.host import ConstraintHost

__all__ = ["ConstrainedLoss", "constrained"]


class ConstrainedLoss(ConstraintHost):
    """Mixin that adds a :class:`CostConstraint` to a TorchRL actor-critic loss with ``actor_network`` and
    ``actor_network_params`` (TD3, DDPG, ...): build the class with :func:`constrained`.

    The output is the base loss's, plus the constraint's terms (:meth:`ConstraintHost.constraint_terms`) and
    ``actor_risk_weight``, and ``loss_actor`` gains the mean of the constraint's penalty, ``coefficient * Risk(s,
    pi(s))`` (:meth:`CostConstraint.actor_penalty`; then divided by ``1 + coefficient``, its batch mean for kappa(s),
    where the constraint's ``normalize_actor`` says so). The actor runs once more on s (with gradient, for the penalty)
    and on s' (without, for the cost critic's bootstrap action) in ``exploration_type``. Every target, the base's and
    the cost critic's, is a direct child, so one ``SoftUpdate(loss)`` updates them all.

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
        with torch.no_grad():
            next_action = self._act(tensordict.get("next"))
        prediction = self.cost_critic_prediction(tensordict)
        with torch.no_grad():
            risk_data = self.constraint.risk(*self.constraint.cost_critic.mixture(prediction.detach()))
        policy_input = tensordict.select(*self.cost_critic_network.in_keys, strict=False).copy()
        policy_input.set(action_key, self._act(tensordict))
        penalty, coefficient, risk_policy = self.constraint.actor_penalty(
            self.cost_distribution(policy_input, detach_params=True), risk_data, self._dual_observation(tensordict)
        )
        # The base loss comes reduced: one divisor, exact for one kappa, the batch mean for kappa(s).
        loss_actor = self.constraint.normalized_actor_loss(out.get("loss_actor") + penalty.mean(), coefficient.mean())
        out.set("loss_actor", loss_actor)
        terms = self.constraint_step(tensordict, next_action, prediction, risk_data, risk_policy)
        return out.update({**terms, "actor_risk_weight": coefficient.mean()})


@functools.cache
def constrained(loss_class: type[LossModule]) -> type[LossModule]:
    """The subclass of a TorchRL loss class that takes a ``constraint=`` (see :class:`ConstrainedLoss`); a
    ``SoftUpdate(loss, tau=...)`` then updates the reward critics' and the cost critic's targets.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> from torchrl.modules import MLP, TanhModule
        >>> from torchrl.objectives import TD3Loss
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_qvalue
        >>> from torchrl_scvar.objectives import ConstraintOptions, constrained, make_constraint, task_constraint
        >>> env = make_env("RiskToy", num_envs=4, seed=0)
        >>> observation_dim, action_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
        >>> actor = TensorDictSequential(
        ...     TensorDictModule(MLP(out_features=action_dim, num_cells=[32]), ["observation"], ["param"]),
        ...     TanhModule(["param"], ["action"], spec=env.action_spec_unbatched),
        ... )
        >>> task = task_constraint("RiskToy", gamma=0.99)
        >>> constraint = make_constraint(
        ...     "sac_lag", observation_dim + action_dim, task.threshold, options=ConstraintOptions(hidden=(32,))
        ... )
        >>> loss = constrained(TD3Loss)(
        ...     actor,
        ...     make_qvalue(observation_dim, action_dim, (32,)),
        ...     action_spec=env.action_spec_unbatched,
        ...     constraint=constraint,
        ... )
        >>> with torch.no_grad():
        ...     data = env.rollout(8, actor, break_when_any_done=False).reshape(-1)
        >>> sorted(key for key in loss(data).keys() if key.startswith("loss_"))
        ['loss_actor', 'loss_cost_critic', 'loss_lagrange', 'loss_qvalue']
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
