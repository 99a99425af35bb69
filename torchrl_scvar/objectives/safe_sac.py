"""SAC with a risk constraint: GMM-SSAC and its baselines on one code path (paper Alg. 3, Eq. 21-22)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss
from torchrl.objectives.sac import compute_rsample_log_prob

from torchrl_scvar._torchrl_internals import recording_target_actions
from torchrl_scvar._validation import validation
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.host import ConstraintHost

__all__ = ["SafeSACLoss"]


class SafeSACLoss(ConstraintHost, SACLoss):
    """TorchRL's SAC (twin Q, auto-tuned temperature, soft targets) whose actor minimises Eq. 21,

        ``temperature * log pi(a|s) - (min_i Q_i(s, a) - coefficient * Risk(s, a))``,  ``a ~ pi(.|s)``
        reparameterised (divided by ``1 + coefficient`` with the constraint's ``normalize_actor``),

    with the risk and the dual weight of a :class:`CostConstraint` (``coefficient`` is kappa for GMM-SSAC) and a
    cost critic this loss owns, as it owns its Q critics. Without a constraint it is exactly
    :class:`torchrl.objectives.SACLoss`.

    Output (``out_keys``): SAC's ``loss_actor``, ``loss_qvalue``, ``loss_alpha``, ``alpha``, ``entropy``, and with
    a constraint ``loss_cost_critic``, ``loss_lagrange`` and ``actor_risk_weight``; what to log of the constraint
    (risk, kappa, the mixture's weights, ...) comes from :meth:`diagnostics`, on the updates that are logged.
    Every ``loss_*`` term reaches only its own parameters, so their sum can be minimised in one backward pass with
    one optimizer (or one per group, with their own learning rates). One ``SoftUpdate(loss)`` updates the reward
    critics' and the cost critic's targets.

    Args:
        actor_network, qvalue_network: as for :class:`~torchrl.objectives.SACLoss`.
        constraint: the cost critic kind, risk measure and dual weight; ``None`` for plain SAC.
        **kwargs: :class:`~torchrl.objectives.SACLoss` keyword arguments (version 2 only: no value network).

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_qvalue
        >>> from torchrl_scvar.objectives import ConstraintOptions, SafeSACLoss, make_constraint, task_constraint
        >>> env = make_env("RiskToy", num_envs=4, seed=0)
        >>> observation_dim, action_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
        >>> task = task_constraint("RiskToy", gamma=0.99)
        >>> options = ConstraintOptions(hidden=(32,), alpha=0.1)
        >>> constraint = make_constraint("wcsac", observation_dim + action_dim, task.threshold, options=options)
        >>> loss = SafeSACLoss(
        ...     make_actor(observation_dim, env.action_spec_unbatched, (32,)),
        ...     make_qvalue(observation_dim, action_dim, (32,)),
        ...     constraint,
        ... )
        >>> loss.set_keys(cost="cost")  # where the per-step cost is, under "next"
        >>> with torch.no_grad():
        ...     data = env.rollout(8, break_when_any_done=False).reshape(-1)
        >>> sorted(key for key in loss(data).keys() if key.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_cost_critic', 'loss_lagrange', 'loss_qvalue']
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """``SACLoss``'s keys, and ``cost`` (the per-step cost, read under ``"next"``), ``risk_level`` (the
        adaptive-alpha actor's per-sample tail level), and ``observation`` and ``is_init`` (the state-wise and
        initial-state duals)."""

        cost: NestedKey = "cost"
        risk_level: NestedKey = "risk_level"
        observation: NestedKey = "observation"
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule,
        constraint: CostConstraint | None = None,
        **kwargs,
    ) -> None:
        if kwargs.get("value_network") is not None:
            raise ValueError("SafeSACLoss is SAC version 2: pass no value_network.")
        if constraint is not None and kwargs.get("reduction", "mean") not in ("mean", "sum", None):
            raise ValueError("SafeSACLoss with a constraint supports reduction 'mean' or 'sum'.")
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._register_constraint(constraint)
        if constraint is not None:
            actor_keys = getattr(actor_network, "out_keys", [])
            if constraint.adaptive_risk_level and self.tensor_keys.risk_level not in actor_keys:
                raise ValueError(
                    f"an adaptive risk level is read at {self.tensor_keys.risk_level!r}, which the actor "
                    f"does not write (its outputs: {actor_keys}); build it with "
                    "make_actor(..., risk_level_head=True)."
                )

    def _constraint_out_keys(self) -> list[str]:
        return [*self.constraint.out_keys, "actor_risk_weight"]

    def actor_loss(
        self, tensordict: TensorDictBase, prediction: TensorDictBase | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """SAC's actor loss with the risk penalty of Eq. 21. ``prediction``: the cost critic's output at the
        batch's own actions (:meth:`cost_critic_prediction`), if already computed."""
        if self.constraint is None:
            return super().actor_loss(tensordict)
        constraint = self.constraint
        weights = self._maybe_get_priority_weight(tensordict)
        actor_input = tensordict.select(*self.actor_network.in_keys, strict=False).copy()
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            distribution = self.actor_network.get_dist(actor_input)
            action, log_prob = compute_rsample_log_prob(distribution)
        risk_level = actor_input.get(self.tensor_keys.risk_level) if constraint.adaptive_risk_level else None

        with torch.no_grad():
            if prediction is None:
                prediction = self.cost_critic_prediction(tensordict)
            mixture_data = constraint.cost_critic.mixture(prediction.detach())
            risk_data = constraint.risk(*mixture_data, alpha=None if risk_level is None else risk_level.detach())
        critic_input = tensordict.select(*self.qvalue_network.in_keys, *self.cost_critic_network.in_keys, strict=False)
        critic_input.set(self.tensor_keys.action, action)
        qvalue = self._vmap_qnetworkN0(
            critic_input.select(*self.qvalue_network.in_keys, strict=False), self._cached_detached_qvalue_params
        )
        min_qvalue = qvalue.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)
        penalty, coefficient, risk_policy = constraint.actor_penalty(
            self.cost_distribution(critic_input, detach_params=True),
            risk_data,
            self._dual_observation(tensordict),
            risk_level,
        )
        loss_actor = constraint.normalized_actor_loss(self._alpha * log_prob - (min_qvalue - penalty), coefficient)
        loss_actor = self._reduce_loss(loss_actor, tensordict=tensordict, weights=weights)
        return loss_actor, {
            "log_prob": log_prob.detach(),
            "risk_data": risk_data,
            "risk_policy": risk_policy.detach(),
            "coefficient": coefficient,
        }

    def _risk_level(self, tensordict: TensorDictBase) -> Tensor | None:
        if not self.constraint.adaptive_risk_level:
            return None
        actor_input = tensordict.select(*self.actor_network.in_keys, strict=False).copy()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            return self.actor_network(actor_input).get(self.tensor_keys.risk_level)

    def qvalue_v2_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """SACLoss's Q loss; with a constraint its metadata also holds ``next_action``, the a' ~ pi(s') that SAC's
        target drew, which the cost critic's bootstrap reuses (one actor pass on s' less). SACLoss evaluates its
        target critics on a copy of ``("next")`` holding that action; it is read there as it goes by."""
        if self.constraint is None:
            return super().qvalue_v2_loss(tensordict)
        with recording_target_actions(self, self.tensor_keys.action) as seen:
            loss, metadata = super().qvalue_v2_loss(tensordict)
        return loss, {**metadata, **seen}

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.constraint is None:
            return super().forward(tensordict)
        self._check_input_sizes(tensordict)
        # SAC's own terms first, in SACLoss's order (and random draws): with kappa = 0 they equal SACLoss's.
        loss_qvalue, value_metadata = self.qvalue_v2_loss(tensordict)
        # One critic pass at the batch's actions serves its regression, the dual and the diagnostics.
        prediction = self.cost_critic_prediction(tensordict)
        loss_actor, actor_metadata = self.actor_loss(tensordict, prediction)
        weights = self._maybe_get_priority_weight(tensordict)
        loss_alpha = self._reduce_loss(
            self._alpha_loss(log_prob=actor_metadata["log_prob"]), tensordict=tensordict, weights=weights
        )
        tensordict.set(self.tensor_keys.priority, value_metadata["td_error"])

        terms = self.constraint_step(
            tensordict,
            value_metadata["next_action"],
            prediction,
            actor_metadata["risk_data"],
            actor_metadata["risk_policy"],
            weights=weights,
        )
        out = {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_qvalue,
            "loss_alpha": loss_alpha,
            "alpha": self._alpha,
            "entropy": -actor_metadata["log_prob"].mean(),
            "actor_risk_weight": actor_metadata["coefficient"].mean(),
            **terms,
        }
        return TensorDict(out, batch_size=[])
