"""SRCPO as the SRCPO repository implements it (``algos/srcpo``; Kim, Lee, Oh et al. 2024, "Spectral-risk-constrained
policy optimisation"): SDAC's critics and trust-region step, with the spectral risk measure in its dual form
(:func:`~torchrl_scvar.risk.spectral_risk_dual`) and its dual variables beta chosen by an outer step.

The actor and both critics (Q(s, beta, a) of the reward and the quantile critic of the discounted cost return) take
the dual variables as an input, ``delta_beta`` in ``[0, 1]^M``, ``beta = cumsum(delta_beta) * d / (1 - slopes[0])``
(so that beta's range scales with the threshold d). A learned truncated Normal
(:class:`~torchrl_scvar.modules.TruncatedNormalSampler`) draws one ``delta_beta`` per collected batch, which the
policy acts with (:meth:`SRCPOLoss.acting_policy` writes it beside the observation). Per batch:

- the epochs regress both critics on targets fixed once per batch, as SDAC's (:meth:`SDACLoss.forward`);
- after them, one trust-region step at the batch's beta
  (:func:`~torchrl_scvar.trust_region.multi_target_trust_region_step`): raise ``E_s[Q(s, beta, a_theta)]``
  within ``KL <= max_kl`` while keeping the linearised spectral risk ``R_beta = mean_s R_beta(Z(s, beta,
  a_theta))`` at most d. The risk's gradient is the reference's: the quantiles
  weighted by ``slopes[0] + sum_k slopes[k + 1] 1[C_t + gamma^t Z >= beta_k]``, ``C_t`` the episode's discounted
  cost before step t (the constraint is on the whole episode's return), times ``1 / (1 - gamma)``;
- then beta's law takes an Adam step on ``mean_j (-E[Q(s, beta_j, a)] + penalty (R_beta_j - d)+)`` over
  ``num_beta_samples`` draws ``beta_j``, at the batch's states and actions, and the next ``delta_beta`` is drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_scvar.modules import TruncatedNormalSampler
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.sdac import _flat_grad, _TrustRegionCriticsLoss
from torchrl_scvar.risk import check_spectrum, spectral_risk_dual
from torchrl_scvar.trust_region import TrustRegionStep, multi_target_trust_region_step

__all__ = ["CVAR_NUM_BETAS", "SRCPOLoss", "cvar_spectrum", "srcpo_risk_surrogate"]

CVAR_NUM_BETAS = 1
"""The dual variables of a CVaR spectrum (one level: :func:`cvar_spectrum`), the inputs the presets' networks add."""


def cvar_spectrum(alpha: float) -> tuple[tuple[float], tuple[float, float]]:
    """``(levels, slopes)`` of CVaR at tail probability ``alpha`` (the reference's CarGoal1 and CarButton1 setting,
    ``con_alphas [0.75]``, ``con_delta_etas [0, 4]``, is ``alpha = 0.25``)."""
    if not 0 < alpha < 1:
        raise ValueError(f"SRCPO's CVaR spectrum needs alpha in (0, 1); got {alpha}.")
    return (1 - alpha,), (0.0, 1 / alpha)


def srcpo_risk_surrogate(
    quantiles: Tensor, spent: Tensor, discount: Tensor, betas: Tensor, slopes: Sequence[float]
) -> Tensor:
    """The scalar whose gradient is SRCPO's risk gradient (per unit of ``1 - gamma``): the mean over states and
    quantiles of ``slopes[0] Z + sum_k slopes[k + 1] 1[spent + discount Z >= beta_k] Z``.

    Args:
        quantiles: ``Z`` ``[B, N]``, the cost critic's quantiles at the policy's actions.
        spent: ``[B, 1]``, the episode's discounted cost before each state.
        discount: ``[B, 1]``, ``gamma^t`` at each state.
        betas: ``[M]``.
    """
    shifted = (spent + discount * quantiles).detach().unsqueeze(-1)  # [B, N, 1]
    reached = (shifted >= betas).to(quantiles.dtype)  # [B, N, M]
    weight = slopes[0] + (reached * quantiles.new_tensor(slopes[1:])).sum(-1)
    return (weight * quantiles).mean()


class SRCPOLoss(_TrustRegionCriticsLoss):
    """SRCPO's critics, trust-region step and outer step on beta (see the module docstring).

    Args:
        actor_network: the tanh-Gaussian actor over ``beta_observation`` (the observation with ``risk_beta``
            appended; writes ``loc`` and ``scale``).
        qvalue_network: Q(s, beta, a) of the reward over ``["beta_observation", "action"]``.
        constraint: a :class:`~torchrl_scvar.objectives.QuantileCostCritic` over the same keys, and d.

    Keyword Args:
        levels, slopes: the spectrum (:func:`~torchrl_scvar.risk.check_spectrum`); CVaR at the constraint's
            alpha by default (:func:`cvar_spectrum`).
        gamma, max_kl, damping, cg_iterations: SDAC's.
        beta_std: the sampler's standard deviation (0.05).
        beta_lr: its Adam's learning rate (3e-4).
        beta_penalty: the weight of the excess of the risk over d in beta's loss (10).
        num_beta_samples: draws of beta per outer step (10, the reference's blocks per update).
        max_grad_norm: the clip of the sampler's gradient (1.0).

    Examples:
        >>> import torch
        >>> from torchrl_scvar.envs import make_env
        >>> from torchrl_scvar.modules import make_actor, make_qvalue
        >>> from torchrl_scvar.objectives import ConstraintOptions, make_safe_ppo_loss
        >>> env = make_env("RiskToy", num_envs=4, seed=0, cost_discount=0.99)
        >>> observation_dim = env.observation_spec["observation"].shape[-1]
        >>> spec = env.action_spec_unbatched
        >>> actor = make_actor(observation_dim + 1, spec, (32,), observation_key="beta_observation")
        >>> loss = make_safe_ppo_loss(
        ...     "srcpo",
        ...     actor,
        ...     make_qvalue(observation_dim + 1, 1, (32,), observation_key="beta_observation"),
        ...     observation_dim=observation_dim,
        ...     threshold=0.5,
        ...     options=ConstraintOptions(hidden=(32,)),
        ... )
        >>> policy = loss.acting_policy(actor)  # writes the current beta beside the observation, then acts
        >>> with torch.no_grad():
        ...     batch = loss.compute_advantages(env.rollout(8, policy, break_when_any_done=False))
        >>> sorted(loss(batch.reshape(-1)).keys())
        ['loss_cost_critic', 'loss_critic']
        >>> loss.after_epochs(batch)  # the trust-region step, beta's step, a new beta
        >>> bool(loss.diagnostics(batch)["kl"] <= 1.5 * loss.max_kl)
        True
    """

    @dataclass
    class _AcceptedKeys(_TrustRegionCriticsLoss._AcceptedKeys):
        """SDAC's keys, with ``observation`` the networks' input (the environment's observation, ``env_observation``,
        with ``risk_beta`` appended), and ``discounted_episode_cost`` and ``episode_steps`` (the episode's
        discounted cost before each step and the step's index)."""

        observation: NestedKey = "beta_observation"
        env_observation: NestedKey = "observation"
        risk_beta: NestedKey = "risk_beta"
        discounted_episode_cost: NestedKey = "discounted_episode_cost"
        episode_steps: NestedKey = "episode_steps"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule,
        constraint: CostConstraint,
        *,
        levels: Sequence[float] | None = None,
        slopes: Sequence[float] | None = None,
        gamma: float = 0.99,
        max_kl: float = 0.001,
        damping: float = 0.01,
        cg_iterations: int = 10,
        beta_std: float = 0.05,
        beta_lr: float = 3e-4,
        beta_penalty: float = 10.0,
        num_beta_samples: int = 10,
        max_grad_norm: float = 1.0,
    ) -> None:
        if (levels is None) != (slopes is None):
            raise ValueError("levels and slopes give the spectrum together: pass both or neither.")
        if levels is None and isinstance(constraint, CostConstraint):
            levels, slopes = cvar_spectrum(constraint.risk.alpha)
        check_spectrum(levels, slopes)
        for name, value in (("beta_lr", beta_lr), ("beta_penalty", beta_penalty), ("max_grad_norm", max_grad_norm)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0; got {value}.")
        if not (isinstance(num_beta_samples, int) and num_beta_samples >= 1):
            raise ValueError(f"num_beta_samples must be an int >= 1; got {num_beta_samples!r}.")
        super().__init__(
            actor_network,
            qvalue_network,
            constraint,
            gamma=gamma,
            max_kl=max_kl,
            damping=damping,
            cg_iterations=cg_iterations,
        )
        self.levels, self.slopes = tuple(float(x) for x in levels), tuple(float(x) for x in slopes)
        self.beta_scale = constraint.threshold / (1 - self.slopes[0])
        self.beta_sampler = TruncatedNormalSampler(len(self.levels), beta_std)
        self.beta_optimizer = torch.optim.Adam(self.beta_sampler.parameters(), lr=beta_lr)
        self.beta_penalty, self.num_beta_samples, self.max_grad_norm = beta_penalty, num_beta_samples, max_grad_norm
        self._last.update(beta_loss=torch.zeros(()))

    def get_extra_state(self) -> dict:
        """The sampler's optimizer state, so that a checkpoint of the loss resumes beta's outer step exactly."""
        return {"beta_optimizer": self.beta_optimizer.state_dict()}

    def set_extra_state(self, state: dict) -> None:
        self.beta_optimizer.load_state_dict(state["beta_optimizer"])

    def betas(self, delta_beta: Tensor) -> Tensor:
        """``beta = cumsum(delta_beta) * scale`` ``[*batch, M]`` of ``delta_beta`` ``[*batch, M]``."""
        return delta_beta.cumsum(-1) * self.beta_scale

    def acting_policy(self, actor: nn.Module) -> TensorDictSequential:
        """The policy that collects data: it writes the sampler's current ``risk_beta`` and ``beta_observation``,
        then runs ``actor`` (this loss's actor, whose parameters it shares)."""
        keys = self.tensor_keys
        writer = TensorDictModule(
            _BetaInput(self.beta_sampler), in_keys=[keys.env_observation], out_keys=[keys.risk_beta, keys.observation]
        )
        return TensorDictSequential(writer, actor)

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """SDAC's targets, at the next states with the batch's beta; returns ``tensordict``."""
        keys = self.tensor_keys
        for key in (keys.risk_beta, keys.discounted_episode_cost, keys.episode_steps):
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(
                    f"no {key!r} in the batch: SRCPO's batch comes from SRCPOLoss.acting_policy (risk_beta) on an "
                    "environment made with torchrl_scvar.envs.make_env(..., cost_discount=gamma)."
                )
        next_tensordict = tensordict.get("next")
        beta = tensordict.get(keys.risk_beta)
        next_tensordict.set(keys.observation, torch.cat([next_tensordict.get(keys.env_observation), beta], -1))
        return super().compute_advantages(tensordict)

    def after_epochs(self, tensordict: TensorDictBase) -> None:
        """The trust-region step at the batch's beta, then beta's outer step and a new draw."""
        batch = tensordict.reshape(-1)
        self._policy_step(batch)
        self._beta_step(batch)
        self.beta_sampler.resample()

    def _constrained_step(
        self,
        batch: TensorDictBase,
        states: TensorDictBase,
        leaves: list[Tensor],
        gradient: Tensor,
        fisher_product: Callable[[Tensor], Tensor],
    ) -> tuple[Tensor, TrustRegionStep]:
        """The spectral risk at the batch's beta and SRCPO's step, with the reference's risk gradient
        (:func:`srcpo_risk_surrogate`); the step has no recovery margin."""
        keys = self.tensor_keys
        betas = self.betas(batch.get(keys.risk_beta)[0])
        quantiles = self._cost_quantiles(states)
        risk = spectral_risk_dual(quantiles.detach(), betas, self.levels, self.slopes).mean()
        spent = batch.get(keys.discounted_episode_cost)
        discount = self.gamma ** batch.get(keys.episode_steps).to(quantiles.dtype)
        surrogate = srcpo_risk_surrogate(quantiles, spent, discount, betas, self.slopes) / (1 - self.gamma)
        step = multi_target_trust_region_step(
            gradient,
            [_flat_grad(surrogate, leaves)],
            [risk.item() - self.constraint.threshold],
            fisher_product,
            self.max_kl,
            cg_iterations=self.cg_iterations,
        )
        return risk, step

    def _beta_step(self, batch: TensorDictBase) -> None:
        """One Adam step of beta's law on ``num_beta_samples`` draws at the batch's states and actions."""
        keys = self.tensor_keys
        delta = self.beta_sampler.rsample((self.num_beta_samples,))  # [J, M]
        observation = batch.get(keys.env_observation)
        samples = batch.select(keys.action).expand(self.num_beta_samples, *batch.shape).clone()  # [J, B]
        samples.set(
            keys.observation,
            torch.cat([observation.expand(self.num_beta_samples, *observation.shape), _per_state(delta, batch)], -1),
        )
        value = self._q(samples, self.critic_network_params.detach()).mean((-2, -1))  # [J]
        quantiles = self._cost_quantiles(samples)  # [J, B, N]
        betas = self.betas(delta).unsqueeze(-2)  # [J, 1, M]
        risk = spectral_risk_dual(quantiles, betas, self.levels, self.slopes).mean(-1)  # [J]
        loss = (-value + self.beta_penalty * (risk - self.constraint.threshold).clamp(min=0)).mean()
        self.beta_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.beta_sampler.parameters(), self.max_grad_norm)
        self.beta_optimizer.step()
        self._last.update(beta_loss=loss.detach())

    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """SDAC's, beta's loss, and each ``beta_k`` at the mean of its law (``beta_mean_<k>``)."""
        out = dict(self._last)
        for index, value in enumerate(self.betas(self.beta_sampler.mean.detach()), start=1):
            out[f"beta_mean_{index}"] = value
        return TensorDict(out, [])


class _BetaInput(nn.Module):
    """Writes the sampler's current ``delta_beta`` ``[*batch, M]`` and the observation with it appended."""

    def __init__(self, sampler: TruncatedNormalSampler) -> None:
        super().__init__()
        self.sampler = sampler

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor]:
        beta = self.sampler.current.expand(*observation.shape[:-1], -1)
        return beta, torch.cat([observation, beta], -1)


def _per_state(delta: Tensor, batch: TensorDictBase) -> Tensor:
    """``delta`` ``[J, M]`` repeated over the batch's states: ``[J, B, M]``."""
    return delta.unsqueeze(-2).expand(delta.shape[0], batch.numel(), delta.shape[-1])
