"""SDPO as the SRCPO repository implements it (``algos/sdpo``): a quantile critic of the discounted cost return of a
state under a policy, read at ``(s, mean(s), scale(s))`` so that the policy's parameters are its inputs, and a
log-barrier on the constraint ``mean_s CVaR_alpha(Z(s, pi)) <= d``. Each minibatch step: where the critic's CVaR,
read at the current policy's parameters, exceeds d, the actor minimises that CVaR alone (its gradient reaches the
policy through the critic's inputs); else PPO's clipped surrogate minus ``log(d - CVaR) / eta``
(:func:`sdpo_actor_loss`). No multiplier is learned.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import ClipPPOLoss

from torchrl_scvar._validation import validation
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.cost_critics import QuantileCostCritic
from torchrl_scvar.objectives.cppo import batch_normalized
from torchrl_scvar.objectives.host import ConstraintHost

__all__ = ["SDPOLoss", "sdpo_actor_loss"]

# The reference's epsilon inside its log-barrier.
_EPS = 1e-8


def sdpo_actor_loss(surrogate: Tensor, risk: Tensor, threshold: float, barrier_scale: float) -> tuple[Tensor, Tensor]:
    """SDPO's switch, scalars: ``(risk, True)`` where ``risk > threshold`` (the policy steps down the constraint
    alone), else ``(surrogate - log(threshold - risk + eps) / barrier_scale, False)``; ``surrogate`` is PPO's loss
    (to minimise) and ``risk`` the constraint's value, both with gradients. Returns ``(loss, violated)``."""
    violated = risk.detach() > threshold
    # The log's argument is clamped so the branch not taken keeps finite gradients.
    barrier = -torch.log((threshold - risk).clamp_min(0.0) + _EPS) / barrier_scale
    return torch.where(violated, risk, surrogate + barrier), violated


class SDPOLoss(ConstraintHost, ClipPPOLoss):
    """SDPO's policy step around TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` (see the module docstring).

    Call :meth:`compute_advantages` on each collected batch ``[*batch, time]`` before the epochs: it writes the reward
    advantage (GAE, normalised over the batch, as the reference), the policy's ``loc`` and ``scale`` at s and s', and
    the cost critic's targets, bootstrapped from its target copy at ``(s', pi(s'))``.

    Args:
        actor_network, critic_network: as for ``ClipPPOLoss`` (the actor writes ``loc`` and ``scale``).
        constraint: a :class:`~torchrl_scvar.objectives.QuantileCostCritic` over ``["observation", "loc",
            "scale"]``, its risk (the CVaR at the tail level alpha) and d; its dual weight is not used.

    Keyword Args:
        barrier_scale: eta of the barrier (the reference's 5).
        **kwargs: ``ClipPPOLoss`` keyword arguments.

    Outputs: ClipPPOLoss's ``loss_objective`` becomes the switch's loss (its entropy term is dropped on a violated
    step, as the reference's), and ``loss_cost_critic``, ``risk`` and ``violated`` are added.

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_value
        >>> from torchrl_scvar.objectives import ConstraintOptions, make_safe_ppo_loss
        >>> env = make_env("RiskToy", num_envs=4, seed=0)
        >>> observation_dim = env.observation_spec["observation"].shape[-1]
        >>> actor = make_actor(observation_dim, env.action_spec_unbatched, (32,), return_log_prob=True)
        >>> loss = make_safe_ppo_loss(
        ...     "sdpo",
        ...     actor,
        ...     make_value(observation_dim, (32,)),
        ...     observation_dim=observation_dim,
        ...     threshold=0.5,
        ...     options=ConstraintOptions(hidden=(32,)),
        ... )
        >>> with torch.no_grad():  # once per collected batch, before the epochs
        ...     batch = loss.compute_advantages(env.rollout(8, actor, break_when_any_done=False))
        >>> out = loss(batch.reshape(-1))
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_cost_critic', 'loss_critic', 'loss_entropy', 'loss_objective']
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """``ClipPPOLoss``'s keys, ``cost`` (read under ``"next"``), ``cost_target`` (written by
        :meth:`compute_advantages`), ``loc`` and ``scale`` (the policy's parameters, the cost critic's inputs),
        ``observation``, ``is_init`` and ``risk_level`` (unused)."""

        cost: NestedKey = "cost"
        cost_target: NestedKey = "cost_target"
        loc: NestedKey = "loc"
        scale: NestedKey = "scale"
        observation: NestedKey = "observation"
        is_init: NestedKey = "is_init"
        risk_level: NestedKey = "risk_level"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        constraint: CostConstraint,
        *,
        barrier_scale: float = 5.0,
        **kwargs,
    ) -> None:
        if not isinstance(constraint, CostConstraint) or not isinstance(constraint.cost_critic, QuantileCostCritic):
            raise ValueError("SDPOLoss needs a CostConstraint with a QuantileCostCritic.")
        if not barrier_scale > 0:
            raise ValueError(f"barrier_scale must be > 0; got {barrier_scale}.")
        super().__init__(actor_network, critic_network, **kwargs)
        self.barrier_scale = float(barrier_scale)
        self._register_constraint(constraint)
        keys = self.tensor_keys
        wanted = {keys.observation, keys.loc, keys.scale}
        if set(self.cost_critic_network.in_keys) != wanted:
            raise ValueError(
                f"SDPO's cost critic reads the state and the policy's parameters {sorted(map(str, wanted))}; "
                f"it reads {self.cost_critic_network.in_keys}."
            )

    def _constraint_out_keys(self) -> list[str]:
        return ["loss_cost_critic", "risk", "violated"]

    def _policy_parameters(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        """``observation``, ``loc`` and ``scale`` of the actor with ``params`` at the tensordict's states."""
        states = tensordict.select(self.tensor_keys.observation).copy()
        with params.to_module(self.actor_network):
            return self.actor_network.get_dist_params(states)

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``advantage`` and ``value_target`` (PPO's GAE, the advantage normalised over the batch), ``loc`` and
        ``scale`` at s and s' and ``cost_target`` into ``tensordict`` ``[*batch, time]``; returns it."""
        self.value_estimator(
            tensordict,
            params=self._cached_critic_network_params_detached,
            target_params=self.target_critic_network_params,
        )
        keys = self.tensor_keys
        advantage = tensordict.get(keys.advantage)
        tensordict.set(keys.advantage, batch_normalized(advantage))
        actor_params = self.actor_network_params.detach()
        for part in (tensordict, tensordict.get("next")):
            part.update(self._policy_parameters(part, actor_params).select(keys.loc, keys.scale))
        self._check_input_sizes(tensordict)
        with validation(False):
            target = self.cost_critic_target(tensordict, self.cost_critic_prediction(tensordict))
        self.store_cost_target(tensordict, target)
        return tensordict

    def policy_risk(self, tensordict: TensorDictBase) -> Tensor:
        """The constraint's value at the current policy: the mean over the batch's states of the CVaR of the cost
        critic's quantiles at ``(s, loc(s), scale(s))``, with gradient to the actor (not to the critic)."""
        inputs = self._policy_parameters(tensordict, self.actor_network_params)
        output = self._cost_critic_output(inputs, self.cost_critic_network_params.detach())
        return self.constraint.risk(*self.constraint.cost_critic.mixture(output)).mean()

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target = self.stored_cost_target(tensordict)  # first: a KeyError where compute_advantages did not run
        out = super().forward(tensordict)
        surrogate = out.get("loss_objective") + out.get("loss_entropy", torch.zeros(()))
        risk = self.policy_risk(tensordict)
        loss, violated = sdpo_actor_loss(surrogate, risk, self.constraint.threshold, self.barrier_scale)
        out.set("loss_objective", loss)
        if "loss_entropy" in out.keys():
            out.set("loss_entropy", out.get("loss_entropy").detach())  # inside loss_objective already
        prediction = self.cost_critic_prediction(tensordict)
        out.set("loss_cost_critic", self._reduce_loss(self.cost_critic_loss(tensordict, prediction, target)))
        out.set("risk", risk.detach())
        out.set("violated", violated.to(risk.dtype))
        return out

    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The constraint's value at the batch's states (``risk``)."""
        with torch.no_grad():
            return TensorDict({"risk": self.policy_risk(tensordict)}, [])
