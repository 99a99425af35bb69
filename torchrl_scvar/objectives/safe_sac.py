"""SAC with a risk constraint: GMM-SSAC and its baselines on one code path (paper Alg. 3, Eq. 21-22)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss
from torchrl.objectives.sac import compute_rsample_log_prob

from torchrl_scvar._validation import validation
from torchrl_scvar.objectives.constraint import CostConstraint, adopt_targets

__all__ = ["SafeSACLoss"]


class SafeSACLoss(SACLoss):
    """TorchRL's SAC (twin Q, auto-tuned temperature, soft targets) whose actor minimises Eq. 21,

        ``lambda * log pi(a|s) - (min_i Q_i(s, a) - coefficient * Risk(s, a))``,  ``a ~ pi(.|s)`` reparameterised,

    with the risk, the cost critic and the dual weight of a :class:`CostConstraint` (``coefficient`` is kappa for
    GMM-SSAC). Without a constraint it is exactly :class:`torchrl.objectives.SACLoss`.

    Output: SAC's ``loss_actor``, ``loss_qvalue``, ``loss_alpha``, ``alpha``, ``entropy``, and with a constraint
    ``loss_cost_critic``, ``loss_lagrange``, ``risk`` (mean over the batch's own actions), ``kappa``,
    ``actor_coefficient`` and, for GMM critics, ``cost_weight_mean`` and ``risk_component_histogram`` ``[K]``.
    Every ``loss_*`` term reaches only its own parameters, so their sum can be minimised in one backward pass with
    one optimizer (or one per group, with their own learning rates). One ``SoftUpdate(loss)`` updates the
    reward critics' and the cost critic's targets.

    Args:
        actor_network, qvalue_network: as for :class:`~torchrl.objectives.SACLoss`.
        constraint: the cost critic, risk measure and dual weight; ``None`` for plain SAC.
        **kwargs: :class:`~torchrl.objectives.SACLoss` keyword arguments (version 2 only: no value network).
    """

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule,
        constraint: CostConstraint | None = None,
        **kwargs,
    ) -> None:
        if kwargs.get("value_network") is not None:
            raise ValueError("SafeSACLoss is SAC version 2: pass no value_network.")
        if constraint is not None:
            if not isinstance(constraint, CostConstraint):
                raise ValueError(f"constraint must be a CostConstraint; got {type(constraint).__name__}.")
            if kwargs.get("reduction", "mean") not in ("mean", "sum", None):
                raise ValueError("SafeSACLoss with a constraint supports reduction 'mean' or 'sum'.")
        super().__init__(actor_network, qvalue_network, **kwargs)
        self.constraint = constraint
        if constraint is not None:
            actor_keys = getattr(actor_network, "out_keys", [])
            if constraint.adaptive_risk_level and constraint.tensor_keys.risk_level not in actor_keys:
                raise ValueError(
                    f"an adaptive risk level is read at {constraint.tensor_keys.risk_level!r}, which the actor "
                    f"does not write (its outputs: {actor_keys}); build it with "
                    "make_actor(..., risk_level_head=True)."
                )
            adopt_targets(self, constraint)

    @property
    def out_keys(self):
        keys = list(super().out_keys)
        if self.constraint is not None:
            keys += ["loss_cost_critic", "loss_lagrange", "risk", "kappa", "actor_coefficient"]
        return keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def actor_loss(
        self, tensordict: TensorDictBase, mixture_data: tuple[Tensor, Tensor, Tensor] | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """SAC's actor loss with the risk penalty of Eq. 21. ``mixture_data``: the cost critic's (detached)
        mixture at the batch's own actions, if already computed."""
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
        risk_level = actor_input.get(constraint.tensor_keys.risk_level) if constraint.adaptive_risk_level else None

        with torch.no_grad():
            if mixture_data is None:
                mixture_data = constraint.cost_distribution(tensordict)
            risk_data = constraint.risk(*mixture_data, alpha=None if risk_level is None else risk_level.detach())
        critic_input = tensordict.select(
            *self.qvalue_network.in_keys, *constraint.cost_critic_network.in_keys, strict=False
        )
        critic_input.set(self.tensor_keys.action, action)
        qvalue = self._vmap_qnetworkN0(
            critic_input.select(*self.qvalue_network.in_keys, strict=False), self._cached_detached_qvalue_params
        )
        min_qvalue = qvalue.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)
        coefficient = constraint.actor_coefficient(risk_data)
        risk_policy = constraint.risk_of(critic_input, risk_level)
        loss_actor = self._alpha * log_prob - (min_qvalue - coefficient * risk_policy)
        loss_actor = self._reduce_loss(loss_actor, tensordict=tensordict, weights=weights)
        return loss_actor, {
            "log_prob": log_prob.detach(),
            "mixture_data": mixture_data,
            "risk_data": risk_data,
            "coefficient": coefficient,
            "risk_level": risk_level,
        }

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.constraint is None:
            return super().forward(tensordict)
        constraint = self.constraint
        # SAC's own terms first, in SACLoss's order (and random draws): with kappa = 0 they equal SACLoss's.
        loss_qvalue, value_metadata = self.qvalue_v2_loss(tensordict)
        # One critic pass at the batch's actions serves its regression, the dual and the diagnostics.
        prediction = constraint.predict(tensordict)
        loss_actor, actor_metadata = self.actor_loss(tensordict, constraint.cost_critic.mixture(prediction.detach()))
        weights = self._maybe_get_priority_weight(tensordict)
        loss_alpha = self._reduce_loss(
            self._alpha_loss(log_prob=actor_metadata["log_prob"]), tensordict=tensordict, weights=weights
        )
        tensordict.set(self.tensor_keys.priority, value_metadata["td_error"])

        critic_batch = tensordict.copy()
        with (
            torch.no_grad(),
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            next_input = tensordict.get("next").select(*self.actor_network.in_keys, strict=False).copy()
            next_action, _ = compute_rsample_log_prob(self.actor_network.get_dist(next_input))
        critic_batch.set(("next", constraint.tensor_keys.action), next_action)
        loss_cost_critic = self._reduce_loss(
            constraint.cost_critic_loss(critic_batch, prediction), tensordict=tensordict, weights=weights
        )

        risk_data, risk_level = actor_metadata["risk_data"], actor_metadata["risk_level"]
        out = {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_qvalue,
            "loss_alpha": loss_alpha,
            "loss_cost_critic": loss_cost_critic,
            "loss_lagrange": constraint.lagrange_loss(risk_data),
            "alpha": self._alpha,
            "entropy": -actor_metadata["log_prob"].mean(),
            "actor_coefficient": actor_metadata["coefficient"],
            **constraint.diagnostics(
                actor_metadata["mixture_data"], risk_data, None if risk_level is None else risk_level.detach()
            ),
        }
        return TensorDict(out, batch_size=[])
