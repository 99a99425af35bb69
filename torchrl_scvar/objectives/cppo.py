"""CPPO as the SRCPO repository implements it (``algos/cppo``; Ying et al. 2022 constrain the CVaR of the return,
this version the CVaR of the cost): PPO's clipped surrogate on ``A_r - lambda (C - VaR)+``, where ``C`` is the
Monte-Carlo discounted cost of the sample's episode and no cost critic is learned. The constraint is
``CVaR_alpha(C) <= d``, read in its Rockafellar-Uryasev form ``VaR + E[(C - VaR)+] / alpha``; once per collected
batch, after the epochs, lambda takes a dual-ascent step on ``CVaR - d`` and VaR a stochastic-gradient step towards
the ``1 - alpha`` quantile of ``C`` (:func:`cppo_dual_step`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import ClipPPOLoss

from torchrl_scvar._validation import check_nonnegative_number, check_probability

__all__ = ["CPPOLoss", "CVaRMultiplier", "batch_normalized", "cppo_dual_step", "value_at_episode_end"]

# The reference's epsilon of its advantage normalisation.
_NORMALIZATION_EPS = 1e-8


def batch_normalized(advantage: Tensor) -> Tensor:
    """``(A - mean(A)) / (std(A) + 1e-8)`` over the whole batch, as the SRCPO repository normalises its advantages
    once per batch (not per minibatch)."""
    return (advantage - advantage.mean()) / (advantage.std() + _NORMALIZATION_EPS)


def value_at_episode_end(value: Tensor, done: Tensor) -> Tensor:
    """Each step's copy of ``value`` ``[*batch, time, 1]`` at the last step of its episode in the batch (the batch's
    last step for an episode still running): with a running episode sum, the sum over each step's whole episode.
    ``done`` ``[*batch, time, 1]``; returns ``[*batch, time, 1]``."""
    time = value.shape[-2]
    ends = done.squeeze(-1).clone()
    ends[..., -1] = True
    index = torch.arange(time, device=value.device).expand(ends.shape)
    # The first episode end at or after each step: a cumulative minimum from the right.
    end = torch.where(ends, index, time).flip(-1).cummin(-1).values.flip(-1)
    return value.gather(-2, end.unsqueeze(-1))


def cppo_dual_step(
    costs: Tensor,
    var: Tensor,
    lagrange: Tensor,
    *,
    alpha: float,
    threshold: float,
    var_lr: float,
    lagrange_lr: float,
    lagrange_max: float,
    var_max: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """One step of CPPO's VaR and lambda on the episode costs ``costs`` ``[N]`` (one per sample):
    ``CVaR = VaR + mean((C - VaR)+) / alpha``; ``lambda <- clip(lambda + lagrange_lr (CVaR - d), 0, lagrange_max)``;
    ``VaR <- clip(VaR - var_lr (alpha - P(C >= VaR)), 0, var_max)``, both from the VaR before the step.
    Returns ``(CVaR, VaR, lambda)``, scalars."""
    cvar = var + (costs - var).clamp(min=0).mean() / alpha
    new_lagrange = (lagrange + lagrange_lr * (cvar - threshold)).clamp(0.0, lagrange_max)
    exceed = (costs >= var).to(costs.dtype).mean()
    new_var = (var - var_lr * (alpha - exceed)).clamp(0.0, var_max)
    return cvar, new_var, new_lagrange


class CVaRMultiplier(nn.Module):
    """The state of CPPO's and CVaR-CPO's constraint: VaR, lambda and the last CVaR estimate (``risk``), buffers of
    the loss that holds it (so checkpointed with it), stepped once per batch by :func:`cppo_dual_step`.

    Args:
        alpha: the CVaR's tail level; threshold: d.
        var_lr, lagrange_lr, lagrange_max, var_max: as :func:`cppo_dual_step`'s.
    """

    def __init__(
        self, alpha: float, threshold: float, *, var_lr: float, lagrange_lr: float, lagrange_max: float, var_max: float
    ) -> None:
        super().__init__()
        check_probability(alpha, "alpha")
        check_nonnegative_number(threshold, "threshold")
        for name, value in (("var_lr", var_lr), ("lagrange_lr", lagrange_lr), ("lagrange_max", lagrange_max)):
            check_nonnegative_number(value, name)
        self.alpha, self.threshold, self.var_max = alpha, threshold, var_max
        self.var_lr, self.lagrange_lr, self.lagrange_max = var_lr, lagrange_lr, lagrange_max
        self.register_buffer("var", torch.zeros(()))
        self.register_buffer("lagrange", torch.zeros(()))
        self.register_buffer("risk", torch.zeros(()))

    @torch.no_grad()
    def step(self, samples: Tensor) -> None:
        """:func:`cppo_dual_step` on ``samples`` ``[N]``, in place."""
        risk, var, lagrange = cppo_dual_step(
            samples,
            self.var,
            self.lagrange,
            alpha=self.alpha,
            threshold=self.threshold,
            var_lr=self.var_lr,
            lagrange_lr=self.lagrange_lr,
            lagrange_max=self.lagrange_max,
            var_max=self.var_max,
        )
        self.risk.copy_(risk)
        self.var.copy_(var)
        self.lagrange.copy_(lagrange)

    def diagnostics(self) -> TensorDictBase:
        """lambda, VaR and the last CVaR estimate (``risk``)."""
        return TensorDict({"lambda": self.lagrange, "var": self.var, "risk": self.risk}, [])


class CPPOLoss(ClipPPOLoss):
    """TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` on CPPO's penalised, normalised advantage (see the module
    docstring). Call :meth:`compute_advantages` on each collected batch ``[*batch, time]`` before the epochs and
    :meth:`after_epochs` once they are done; the environment must write ``discounted_episode_cost``
    (:func:`~torchrl_scvar.envs.make_env` with ``cost_discount=gamma``).

    Args:
        actor_network, critic_network: as for ``ClipPPOLoss`` (the actor's collector must record log-probabilities).

    Keyword Args:
        threshold: d, the bound on the CVaR of the discounted episode cost.
        alpha: the CVaR's tail level (the reference's 0.25).
        gamma: the discount of the episode cost; VaR stays within ``[0, 1 / (1 - gamma)]`` as the reference's.
        var_lr, lagrange_lr, lagrange_max: the reference's 0.05, 0.05 and 1000.
        **kwargs: ``ClipPPOLoss`` keyword arguments.

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_value
        >>> from torchrl_scvar.objectives import CPPOLoss
        >>> env = make_env("RiskToy", num_envs=4, seed=0, cost_discount=0.99)
        >>> observation_dim = env.observation_spec["observation"].shape[-1]
        >>> actor = make_actor(observation_dim, env.action_spec_unbatched, (32,), return_log_prob=True)
        >>> loss = CPPOLoss(actor, make_value(observation_dim, (32,)), threshold=0.5, gamma=0.99)
        >>> loss.make_value_estimator(gamma=0.99, lmbda=0.95)
        >>> with torch.no_grad():
        ...     batch = loss.compute_advantages(env.rollout(8, actor, break_when_any_done=False))
        >>> out = loss(batch.reshape(-1))
        >>> loss.after_epochs(batch)
        >>> sorted(loss.diagnostics(batch).keys())
        ['lambda', 'risk', 'var']
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """``ClipPPOLoss``'s keys and ``discounted_episode_cost`` (read under ``"next"``) and ``cost_return`` (each
        sample's episode cost, written by :meth:`compute_advantages`)."""

        discounted_episode_cost: NestedKey = "discounted_episode_cost"
        cost_return: NestedKey = "cost_return"

    default_keys = _AcceptedKeys
    constraint = None  # no cost critic and no learned dual: VaR and lambda step once per batch

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        *,
        threshold: float,
        alpha: float = 0.25,
        gamma: float = 0.99,
        var_lr: float = 0.05,
        lagrange_lr: float = 0.05,
        lagrange_max: float = 1000.0,
        **kwargs,
    ) -> None:
        check_probability(gamma, "gamma", high_open=True)
        multiplier = CVaRMultiplier(
            alpha, threshold, var_lr=var_lr, lagrange_lr=lagrange_lr, lagrange_max=lagrange_max, var_max=1 / (1 - gamma)
        )
        super().__init__(actor_network, critic_network, **kwargs)
        self.multiplier = multiplier

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``advantage`` (the reward GAE minus ``lambda (C - VaR)+``, normalised over the batch),
        ``value_target`` and ``cost_return`` (C) into ``tensordict`` ``[*batch, time]``; returns it."""
        self.value_estimator(
            tensordict,
            params=self._cached_critic_network_params_detached,
            target_params=self.target_critic_network_params,
        )
        keys = self.tensor_keys
        nested = ("next", keys.discounted_episode_cost)
        if nested not in tensordict.keys(include_nested=True):
            raise KeyError(
                f"no {nested} in the batch: CPPO reads each episode's discounted cost; make the environment with "
                "torchrl_scvar.envs.make_env(..., cost_discount=gamma)."
            )
        cost_return = value_at_episode_end(tensordict.get(nested), tensordict.get(("next", "done")))
        multiplier = self.multiplier
        advantage = tensordict.get(keys.advantage) - multiplier.lagrange * (cost_return - multiplier.var).clamp(min=0)
        tensordict.set(keys.advantage, batch_normalized(advantage))
        tensordict.set(keys.cost_return, cost_return)
        return tensordict

    def after_epochs(self, tensordict: TensorDictBase) -> None:
        """CPPO's VaR and lambda step (:func:`cppo_dual_step`) on the batch's episode costs, once its epochs are
        done (a batch cut short is collected again, and steps them then)."""
        self.multiplier.step(tensordict.get(self.tensor_keys.cost_return).reshape(-1))

    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """lambda, VaR and the last CVaR estimate (``risk``) of the episode costs."""
        return self.multiplier.diagnostics()
