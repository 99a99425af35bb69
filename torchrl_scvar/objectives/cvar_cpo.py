"""CVaR-CPO as the SRCPO repository implements it for Safety-Gymnasium (``algos/cvarcpo/single``): the constraint
``CVaR_alpha(Z) <= d`` on the discounted cost return Z, in its Rockafellar-Uryasev form ``VaR + E[(Z - VaR)+] /
alpha``, enters the policy's step through the shortfall over a remaining budget. An episode starts with the budget
``b_0 = VaR`` and spends it, ``b_{t+1} = (b_t - c_t) / gamma``; the cost value of a state is the expected shortfall
``V_c(s, b) = E[(Z(s) - b)+]``, read on a quantile critic of Z(s) (:func:`shortfall_value`), and its advantage is a
GAE with no per-step cost (the cost lives in the budget). PPO's clipped surrogate then takes ``A_r - lambda A_c``,
normalised over the batch. Once per batch, after the epochs, lambda and VaR step as CPPO's
(:func:`~torchrl_scvar.objectives.cppo.cppo_dual_step`), on the critic's quantiles at the batch's states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import generalized_advantage_estimate

from torchrl_scvar._validation import validation
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.cost_critics import QuantileCostCritic
from torchrl_scvar.objectives.cppo import CVaRMultiplier, batch_normalized
from torchrl_scvar.objectives.host import ConstraintHost

__all__ = ["CVaRCPOLoss", "remaining_budget", "shortfall_value"]


def remaining_budget(var: Tensor, spent: Tensor, steps: Tensor, gamma: float) -> Tensor:
    """The budget left at step t of an episode that started with ``b_0 = var``: ``b_t = (var - spent) / gamma^t``,
    ``spent`` the discounted cost before step t (``discounted_episode_cost``) and ``steps`` t (``episode_steps``);
    the closed form of ``b_{t+1} = (b_t - c_t) / gamma``. Any shape."""
    return (var - spent) / gamma**steps


def shortfall_value(quantiles: Tensor, budget: Tensor) -> Tensor:
    """``E[(Z - b)+]`` of the law of N equal-weight quantiles ``[*batch, N]`` over the budget ``[*batch, 1]``:
    ``[*batch, 1]``."""
    return (quantiles - budget).clamp(min=0).mean(-1, keepdim=True)


class CVaRCPOLoss(ConstraintHost, ClipPPOLoss):
    """CVaR-CPO's policy step around TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` (see the module docstring).

    Call :meth:`compute_advantages` on each collected batch ``[*batch, time]`` before the epochs and
    :meth:`after_epochs` once they are done. The environment must write ``discounted_episode_cost`` and
    ``episode_steps`` (:func:`~torchrl_scvar.envs.make_env` with ``cost_discount=gamma``), from which the budgets
    follow with the current VaR (the reference fixes each episode's ``b_0`` at its reset; VaR moves by at most
    ``var_lr`` a batch).

    Args:
        actor_network, critic_network: as for ``ClipPPOLoss`` (the actor's collector must record log-probabilities).
        constraint: a :class:`~torchrl_scvar.objectives.QuantileCostCritic` over ``["observation"]``, alpha (its
            risk's tail level) and d; its dual weight is not used.

    Keyword Args:
        gae_lambda: lambda of the cost GAE.
        var_lr, lagrange_lr, lagrange_max: the reference's 0.01, 0.01 and 1000.
        **kwargs: ``ClipPPOLoss`` keyword arguments.

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_value
        >>> from torchrl_scvar.objectives import ConstraintOptions, make_safe_ppo_loss
        >>> env = make_env("RiskToy", num_envs=4, seed=0, cost_discount=0.99)
        >>> observation_dim = env.observation_spec["observation"].shape[-1]
        >>> actor = make_actor(observation_dim, env.action_spec_unbatched, (32,), return_log_prob=True)
        >>> loss = make_safe_ppo_loss(
        ...     "cvar_cpo",
        ...     actor,
        ...     make_value(observation_dim, (32,)),
        ...     observation_dim=observation_dim,
        ...     threshold=0.5,
        ...     options=ConstraintOptions(hidden=(32,)),
        ... )
        >>> with torch.no_grad():  # once per collected batch, before the epochs
        ...     batch = loss.compute_advantages(env.rollout(8, actor, break_when_any_done=False))
        >>> out = loss(batch.reshape(-1))  # one minibatch step of the epochs
        >>> loss.after_epochs(batch)  # then VaR and lambda, once per batch
        >>> sorted(loss.diagnostics(batch).keys())
        ['lambda', 'risk', 'var']
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """``ClipPPOLoss``'s keys, ``cost`` (read under ``"next"``), ``discounted_episode_cost`` and ``episode_steps``
        (read at the step and under ``"next"``), ``cost_advantage`` and ``cost_target`` (written by
        :meth:`compute_advantages`), ``observation``, ``is_init`` and ``risk_level`` (unused)."""

        cost: NestedKey = "cost"
        discounted_episode_cost: NestedKey = "discounted_episode_cost"
        episode_steps: NestedKey = "episode_steps"
        cost_advantage: NestedKey = "cost_advantage"
        cost_target: NestedKey = "cost_target"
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
        gae_lambda: float = 0.95,
        var_lr: float = 0.01,
        lagrange_lr: float = 0.01,
        lagrange_max: float = 1000.0,
        **kwargs,
    ) -> None:
        if not isinstance(constraint, CostConstraint) or not isinstance(constraint.cost_critic, QuantileCostCritic):
            raise ValueError("CVaRCPOLoss needs a CostConstraint with a QuantileCostCritic.")
        if not constraint.gamma < 1:
            raise ValueError(f"CVaR-CPO's budget grows by 1 / gamma a step: gamma must be < 1; got {constraint.gamma}.")
        super().__init__(actor_network, critic_network, **kwargs)
        self.gae_lambda = gae_lambda
        self._register_constraint(constraint)
        if list(self.cost_critic_network.in_keys) != [self.tensor_keys.observation]:
            raise ValueError(f"CVaR-CPO's cost critic is over states; it reads {self.cost_critic_network.in_keys}.")
        self.multiplier = CVaRMultiplier(
            constraint.risk.alpha,
            constraint.threshold,
            var_lr=var_lr,
            lagrange_lr=lagrange_lr,
            lagrange_max=lagrange_max,
            var_max=1 / (1 - constraint.gamma),
        )

    def _constraint_out_keys(self) -> list[str]:
        return ["loss_cost_critic"]

    def _shortfall(self, tensordict: TensorDictBase, params: TensorDictBase) -> Tensor:
        """``V_c(s, b)`` ``[*batch, 1]`` at the tensordict's states and budgets."""
        keys = self.tensor_keys
        budget = remaining_budget(
            self.multiplier.var,
            tensordict.get(keys.discounted_episode_cost),
            tensordict.get(keys.episode_steps),
            self.constraint.gamma,
        )
        quantiles = self._cost_critic_output(tensordict, params).get(self.constraint.cost_critic.out_keys[0])
        return shortfall_value(quantiles, budget)

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``advantage`` (``A_r - lambda A_c``, normalised over the batch), ``value_target``,
        ``cost_advantage`` and ``cost_target`` into ``tensordict`` ``[*batch, time]``; returns it."""
        self.value_estimator(
            tensordict,
            params=self._cached_critic_network_params_detached,
            target_params=self.target_critic_network_params,
        )
        keys = self.tensor_keys
        if keys.episode_steps not in tensordict.keys():
            raise KeyError(
                "no episode_steps in the batch: CVaR-CPO's budget reads each episode's discounted cost so far; make "
                "the environment with torchrl_scvar.envs.make_env(..., cost_discount=gamma)."
            )
        self._check_input_sizes(tensordict)
        params = self.cost_critic_network_params.detach()
        next_tensordict = tensordict.get("next")
        terminated = tensordict.get(("next", keys.terminated))
        cost_advantage, _ = generalized_advantage_estimate(
            self.constraint.gamma,
            self.gae_lambda,
            self._shortfall(tensordict, params),
            self._shortfall(next_tensordict, params),
            torch.zeros_like(next_tensordict.get(keys.cost)),  # the cost is spent from the budget
            tensordict.get(("next", "done")),
            terminated,
            time_dim=tensordict.ndim - 1,
        )
        advantage = tensordict.get(keys.advantage) - self.multiplier.lagrange * cost_advantage
        tensordict.set(keys.advantage, batch_normalized(advantage))
        tensordict.set(keys.cost_advantage, cost_advantage)
        # The reference's cost at a terminal state: as if it were paid at every step after.
        cost = next_tensordict.get(keys.cost)
        critic_batch = tensordict.copy()
        critic_batch.set(("next", keys.cost), torch.where(terminated, cost / (1 - self.constraint.gamma), cost))
        with validation(False):
            target = self.cost_critic_target(critic_batch, self.cost_critic_prediction(tensordict))
        self.store_cost_target(tensordict, target)
        return tensordict

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target = self.stored_cost_target(tensordict)  # first: a KeyError where compute_advantages did not run
        out = super().forward(tensordict)
        prediction = self.cost_critic_prediction(tensordict)
        out.set("loss_cost_critic", self._reduce_loss(self.cost_critic_loss(tensordict, prediction, target)))
        return out

    @torch.no_grad()
    def after_epochs(self, tensordict: TensorDictBase) -> None:
        """The VaR and lambda step of :func:`~torchrl_scvar.objectives.cppo.cppo_dual_step` on the critic's quantiles
        at the batch's states (every quantile of every state one sample), once the batch's epochs are done."""
        output = self._cost_critic_output(tensordict.reshape(-1), self.cost_critic_network_params.detach())
        self.multiplier.step(output.get(self.constraint.cost_critic.out_keys[0]).reshape(-1))

    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """lambda, VaR and the last CVaR estimate (``risk``) of the critic's quantiles."""
        return self.multiplier.diagnostics()
