"""SDAC as the SRCPO repository implements it (``algos/sdac``; Kim, Lee and Oh 2023): a Q critic of the reward and a
quantile critic of the discounted cost return, both over (s, a), and a trust-region policy step that maximises
``E_s[Q(s, a_theta(s))]`` within a KL ball under the linearised constraint ``CVaR_alpha <= d``, where the CVaR is
Gaussian, ``mean + std phi(Phi^-1(alpha)) / alpha`` of the critic's quantiles at the policy's actions pooled over
the batch's states (:func:`sdac_constraint`); where no step in the ball meets it, a recovery step only reduces it
(:func:`~torchrl_scvar.trust_region.constrained_trust_region_step`).

In the PPO recipe's loop: :meth:`SDACLoss.compute_advantages` fixes both critics' targets once per batch, the epochs
regress the critics on them minibatch by minibatch (``loss_critic``, ``loss_cost_critic``; the actor gets no
gradient there), and :meth:`SDACLoss.after_epochs` takes the policy's trust-region step on the whole batch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from torchrl_scvar._validation import validation
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.cost_critics import QuantileCostCritic
from torchrl_scvar.objectives.host import ConstraintHost
from torchrl_scvar.risk import gaussian_cvar
from torchrl_scvar.trust_region import TrustRegionStep, constrained_trust_region_step, fisher_vector_product

__all__ = ["SDACLoss", "sdac_constraint"]


def sdac_constraint(quantiles: Tensor, alpha: float) -> Tensor:
    """SDAC's constraint value, a scalar: the Gaussian CVaR ``mean + std phi(Phi^-1(alpha)) / alpha`` of the cost
    quantiles ``[*batch, N]`` pooled over the batch (one mean and one standard deviation of every entry)."""
    return gaussian_cvar(quantiles.mean(), quantiles.std(), alpha)


class _TrustRegionCriticsLoss(ConstraintHost, LossModule):
    """A Q critic of the reward and a quantile critic of the cost, both over (s, a) and regressed on targets fixed
    once per batch, and a policy step after the epochs whose constraint and step a subclass gives
    (:meth:`_constrained_step`): SDAC's and SRCPO's common part."""

    @dataclass
    class _AcceptedKeys:
        """The batch's ``observation``, ``action``, ``reward``, ``cost``, ``done`` and ``terminated`` (the last four
        under ``"next"``); ``reward_target`` and ``cost_target``, written by :meth:`compute_advantages`; the
        actor's ``loc`` and ``scale``; ``is_init`` and ``risk_level`` (unused)."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        cost: NestedKey = "cost"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        value: NestedKey = "state_action_value"
        reward_target: NestedKey = "reward_target"
        cost_target: NestedKey = "cost_target"
        loc: NestedKey = "loc"
        scale: NestedKey = "scale"
        is_init: NestedKey = "is_init"
        risk_level: NestedKey = "risk_level"

    default_keys = _AcceptedKeys
    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    critic_network: TensorDictModule
    critic_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule,
        constraint: CostConstraint,
        *,
        gamma: float = 0.99,
        max_kl: float = 0.001,
        damping: float = 0.01,
        cg_iterations: int = 10,
    ) -> None:
        if not isinstance(constraint, CostConstraint) or not isinstance(constraint.cost_critic, QuantileCostCritic):
            raise ValueError(f"{type(self).__name__} needs a CostConstraint with a QuantileCostCritic.")
        if not max_kl > 0:
            raise ValueError(f"max_kl must be > 0; got {max_kl}.")
        super().__init__()
        self.reduction = "mean"
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(qvalue_network, "critic_network", create_target_params=True)
        self._register_constraint(constraint)
        keys = self.tensor_keys
        if set(self.cost_critic_network.in_keys) != {keys.observation, keys.action}:
            raise ValueError(
                f"{type(self).__name__}'s cost critic is over (s, a); it reads {self.cost_critic_network.in_keys}."
            )
        self.gamma, self.max_kl, self.damping, self.cg_iterations = gamma, max_kl, damping, cg_iterations
        self._last = {key: torch.zeros(()) for key in ("risk", "objective", "recovery", "kl")}

    @property
    def out_keys(self) -> list[str]:
        return ["loss_critic", "loss_cost_critic"]

    @property
    def alpha(self) -> float:
        return self.constraint.risk.alpha

    def _distribution(self, tensordict: TensorDictBase, params: TensorDictBase):
        """The actor's distribution with ``params`` at the tensordict's states, and those states with its ``loc``
        and ``scale`` (which ``get_dist`` writes)."""
        states = tensordict.select(self.tensor_keys.observation).copy()
        with params.to_module(self.actor_network):
            return self.actor_network.get_dist(states), states

    def _q(self, tensordict: TensorDictBase, params: TensorDictBase) -> Tensor:
        with params.to_module(self.critic_network):
            return self.critic_network(tensordict.select(*self.critic_network.in_keys).copy()).get(
                self.tensor_keys.value
            )

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``reward_target`` (``r + gamma (1 - terminated) Q'(s', a')``) and ``cost_target`` (the quantile
        critic's, from its target copy at (s', a')), ``a' ~ pi(s')`` drawn once, into ``tensordict``; returns it."""
        keys = self.tensor_keys
        next_tensordict = tensordict.get("next")
        distribution, _ = self._distribution(next_tensordict, self.actor_network_params.detach())
        next_tensordict.set(keys.action, distribution.sample())
        reward, terminated = next_tensordict.get(keys.reward), next_tensordict.get(keys.terminated)
        bootstrap = self._q(next_tensordict, self.target_critic_network_params)
        tensordict.set(keys.reward_target, reward + self.gamma * (~terminated).to(reward.dtype) * bootstrap)
        self._check_input_sizes(tensordict)
        with validation(False):
            target = self.cost_critic_target(tensordict, self.cost_critic_prediction(tensordict))
        self.store_cost_target(tensordict, target)
        return tensordict

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The critics' regressions on the stored targets (minibatches of the epochs)."""
        keys = self.tensor_keys
        target = self.stored_cost_target(tensordict)  # first: a KeyError where compute_advantages did not run
        value = self._q(tensordict, self.critic_network_params)
        loss_critic = 0.5 * (value - tensordict.get(keys.reward_target)).square().mean()
        prediction = self.cost_critic_prediction(tensordict)
        loss_cost_critic = self._reduce_loss(self.cost_critic_loss(tensordict, prediction, target))
        return TensorDict({"loss_critic": loss_critic, "loss_cost_critic": loss_cost_critic}, [])

    def after_epochs(self, tensordict: TensorDictBase) -> None:
        """The policy's trust-region step on the batch's states, from the actor as it stands (the old policy)."""
        self._policy_step(tensordict.reshape(-1))

    def _policy_step(self, batch: TensorDictBase) -> None:
        params = self.actor_network_params
        leaves = list(params.values(True, True))
        distribution, current = self._distribution(batch, params)
        old = current.detach()
        states = batch.select(self.tensor_keys.observation).copy()
        states.set(self.tensor_keys.action, distribution.rsample())
        objective = self._q(states, self.critic_network_params.detach()).mean()
        kl = _normal_kl(old, current, self.tensor_keys).mean()
        risk, step = self._constrained_step(
            batch, states, leaves, _flat_grad(objective, leaves), fisher_vector_product(kl, leaves, self.damping)
        )
        self._take_step(batch, leaves, step, old, risk, objective)

    def _constrained_step(
        self,
        batch: TensorDictBase,
        states: TensorDictBase,
        leaves: list[Tensor],
        gradient: Tensor,
        fisher_product: Callable[[Tensor], Tensor],
    ) -> tuple[Tensor, TrustRegionStep]:
        """The constraint's value at ``states`` (the batch's, with actions of the policy) and the step that raises
        the objective (its gradient ``[P]`` in ``leaves``) within the KL ball (``fisher_product``) under it."""
        raise NotImplementedError

    def _cost_quantiles(self, tensordict: TensorDictBase) -> Tensor:
        """The cost critic's quantiles ``[*batch, N]`` at the tensordict's inputs, its parameters detached."""
        out = self._cost_critic_output(tensordict, self.cost_critic_network_params.detach())
        return out.get(self.constraint.cost_critic.out_keys[0])

    @torch.no_grad()
    def _take_step(
        self,
        batch: TensorDictBase,
        leaves: list[Tensor],
        step: TrustRegionStep,
        old: TensorDictBase,
        risk: Tensor,
        objective: Tensor,
    ) -> None:
        """Move the actor's parameters ``leaves`` by the step and record it: the risk and objective before it, whether
        it recovered, and the KL it moved the policy by from ``old`` (its ``loc`` and ``scale`` at the batch)."""
        offset = 0
        for leaf in leaves:
            leaf.add_(step.step[offset : offset + leaf.numel()].view_as(leaf))
            offset += leaf.numel()
        _, moved = self._distribution(batch, self.actor_network_params.detach())
        self._last.update(
            risk=risk.detach(),
            objective=objective.detach(),
            recovery=torch.tensor(float(step.recovery)),
            kl=_normal_kl(old, moved, self.tensor_keys).mean(),
        )

    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The last trust-region step's constraint value (``risk``), objective, whether it was a recovery step and
        the KL it moved the policy by."""
        return TensorDict(dict(self._last), [])


class SDACLoss(_TrustRegionCriticsLoss):
    """SDAC's critics and trust-region step (see the module docstring).

    Args:
        actor_network: the tanh-Gaussian actor (writes ``loc`` and ``scale``, its base Normal's, in which the KL is
            taken as the reference's).
        qvalue_network: Q(s, a) of the reward, writing ``state_action_value``.
        constraint: a :class:`~torchrl_scvar.objectives.QuantileCostCritic` over ``["observation", "action"]``, alpha
            (its risk's tail level) and d; its dual weight is not used.

    Keyword Args:
        gamma: the reward's discount (the cost's is the constraint's).
        max_kl: the trust region's radius (the reference's 0.001).
        damping: added to the Fisher matrix (0.01).
        cg_iterations: conjugate-gradient steps per solve (10).
        recovery_margin: added to the violation of a recovery step (the reference's d).

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_qvalue
        >>> from torchrl_scvar.objectives import ConstraintOptions, make_safe_ppo_loss
        >>> env = make_env("RiskToy", num_envs=4, seed=0)
        >>> observation_dim = env.observation_spec["observation"].shape[-1]
        >>> actor = make_actor(observation_dim, env.action_spec_unbatched, (32,), return_log_prob=True)
        >>> loss = make_safe_ppo_loss(
        ...     "sdac",
        ...     actor,
        ...     make_qvalue(observation_dim, 1, (32,)),
        ...     observation_dim=observation_dim,
        ...     threshold=0.5,
        ...     options=ConstraintOptions(hidden=(32,)),
        ... )
        >>> with torch.no_grad():  # once per collected batch: the critics' targets
        ...     batch = loss.compute_advantages(env.rollout(8, actor, break_when_any_done=False))
        >>> sorted(loss(batch.reshape(-1)).keys())  # the epochs' minibatch losses
        ['loss_cost_critic', 'loss_critic']
        >>> loss.after_epochs(batch)  # then the policy's trust-region step
        >>> bool(loss.diagnostics(batch)["kl"] <= 1.5 * loss.max_kl)
        True
    """

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule,
        constraint: CostConstraint,
        *,
        gamma: float = 0.99,
        max_kl: float = 0.001,
        damping: float = 0.01,
        cg_iterations: int = 10,
        recovery_margin: float | None = None,
    ) -> None:
        super().__init__(
            actor_network,
            qvalue_network,
            constraint,
            gamma=gamma,
            max_kl=max_kl,
            damping=damping,
            cg_iterations=cg_iterations,
        )
        self.recovery_margin = constraint.threshold if recovery_margin is None else recovery_margin

    def _constrained_step(
        self,
        batch: TensorDictBase,
        states: TensorDictBase,
        leaves: list[Tensor],
        gradient: Tensor,
        fisher_product: Callable[[Tensor], Tensor],
    ) -> tuple[Tensor, TrustRegionStep]:
        """SDAC's pooled Gaussian CVaR (:func:`sdac_constraint`) and its step, with the recovery margin."""
        risk = sdac_constraint(self._cost_quantiles(states), self.alpha)
        step = constrained_trust_region_step(
            gradient,
            [_flat_grad(risk, leaves)],
            [risk.item() - self.constraint.threshold],
            fisher_product,
            self.max_kl,
            cg_iterations=self.cg_iterations,
            recovery_margin=self.recovery_margin,
        )
        return risk, step


def _flat_grad(value: Tensor, leaves: list[Tensor]) -> Tensor:
    """The gradient ``[P]`` of the scalar ``value`` in ``leaves``, flattened; the graph is kept."""
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(value, leaves, retain_graph=True)])


def _normal_kl(old: TensorDictBase, new: TensorDictBase, keys) -> Tensor:
    """KL(old || new) of the actors' base Normals, summed over the action's dimensions: ``[*batch]``."""
    old_distribution = torch.distributions.Normal(old.get(keys.loc), old.get(keys.scale))
    new_distribution = torch.distributions.Normal(new.get(keys.loc), new.get(keys.scale))
    return torch.distributions.kl_divergence(old_distribution, new_distribution).sum(-1)
