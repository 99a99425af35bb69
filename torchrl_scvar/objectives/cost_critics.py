"""Cost critics: how each kind reads a cost distribution out of its network and how it is trained.

Every kind describes its prediction as a mixture ``(loc, scale, weight)`` ``[*batch, K]`` (see
:mod:`torchrl_scvar.risk`), so any risk measure applies to any critic:

============  ============================================  ===================================================
kind          prediction                                    training
============  ============================================  ===================================================
scalar        E[C] as a point (K = 1, scale 0)              TD(0) regression (SAC-Lag)
gaussian      N(mean, variance) (K = 1)                     WC-SAC's mean and variance critics
ensemble      E point estimates (K = E, weights 1/E)        one TD(0) target per member (CAL)
gmm           K-component mixture                           Bellman-EM targets, then regression (GMM-SSAC)
quantile      N quantiles as equal-weight points (K = N)    quantile Huber regression on c + gamma theta' (QR-DQN)
============  ============================================  ===================================================

A kind never owns the network's parameters: :class:`~torchrl_scvar.objectives.CostConstraint` converts the
network to functional form (with target parameters) and hands its outputs to the kind.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor

from torchrl_scvar._validation import check_choice, check_positive_int, check_probability
from torchrl_scvar.bellman_em import bellman_em_target, blend_sizes, compiled_em_problem
from torchrl_scvar.mixture import DEFAULT_MIN_SCALE, SAMPLING_METHODS, reseed_dead_component

__all__ = [
    "CostCritic",
    "EnsembleCostCritic",
    "GMMCostCritic",
    "GaussianCostCritic",
    "QuantileCostCritic",
    "REGRESSIONS",
    "ScalarCostCritic",
    "quantile_huber_loss",
    "quantile_levels",
]

REGRESSIONS = ("parameters", "moments")

# WC-SAC clips variances to this range (official code).
_VARIANCE_RANGE = (1e-8, 1e8)


class CostCritic:
    """Base of the cost-critic kinds. ``network`` is the TensorDict module whose outputs the kind reads.

    ``nonnegative_target``: the TD kinds (scalar, Gaussian mean, ensemble, quantile) clamp the bootstrapped
    cost-to-go at 0 in their targets, ``c + gamma max(Q_c', 0)``: a return of non-negative costs never is negative,
    and an actor that minimises the critic under a large multiplier otherwise finds where it extrapolates below 0,
    and the bootstrap carries that down the whole function (docs/losses.md, "The cost critic's negative drift").

    Attributes:
        num_members: how many copies of the network the loss keeps (an ensemble's size, else 1).
        num_components: K of the mixture the kind reports.
    """

    num_members = 1
    expected_outputs = 1

    def __init__(self, network: TensorDictModule, *, nonnegative_target: bool = False) -> None:
        if not isinstance(network, TensorDictModule):
            raise ValueError(f"network must be a tensordict.nn.TensorDictModule; got {type(network).__name__}.")
        if len(network.out_keys) != self.expected_outputs:
            raise ValueError(
                f"a {type(self).__name__} network writes {self.expected_outputs} entries; "
                f"got out_keys {network.out_keys}."
            )
        self.network = network
        self.out_keys = list(network.out_keys)
        self.nonnegative_target = nonnegative_target

    def bootstrap_value(self, value: Tensor) -> Tensor:
        """The target network's value at (s', a') as the TD kinds' targets read it (clamped at 0 where
        ``nonnegative_target``)."""
        return value.clamp_min(0) if self.nonnegative_target else value

    @property
    def num_components(self) -> int:
        return self.num_members

    def mixture(self, output: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """The predicted cost-return distribution, ``(loc, scale, weight)`` ``[*batch, K]``."""
        raise NotImplementedError

    def regression_target(
        self, prediction: TensorDictBase, bootstrap: TensorDictBase, cost: Tensor, terminated: Tensor, gamma: float
    ) -> tuple[Tensor, ...]:
        """What the network regresses on: detached tensors, each ``[*batch, n]``.

        Args:
            prediction: the network's output at (s, a) (detached here; some targets start from it).
            bootstrap: the target network's output at (s', a'), a' from the current policy.
            cost, terminated: ``[*batch, 1]``; a time-limit truncation is not terminal.
            gamma: the cost discount.
        """
        raise NotImplementedError

    def regression_loss(self, prediction: TensorDictBase, target: tuple[Tensor, ...]) -> Tensor:
        """Per-sample training loss ``[*batch]`` of the network's output at (s, a), with gradient, against
        :meth:`regression_target`."""
        raise NotImplementedError


def _td_target(cost: Tensor, terminated: Tensor, gamma: float, value: Tensor) -> Tensor:
    return cost + gamma * (~terminated) * value


class ScalarCostCritic(CostCritic):
    """A TD(0) critic of the expected cost return (SAC-Lag): ``0.5 (Q_c - (c + gamma Q_c'))^2``."""

    def mixture(self, output):
        value = output.get(self.out_keys[0])
        return value, value.new_zeros(value.shape), value.new_ones(value.shape)

    def regression_target(self, prediction, bootstrap, cost, terminated, gamma):
        value = self.bootstrap_value(bootstrap.get(self.out_keys[0]))
        return (_td_target(cost, terminated, gamma, value).detach(),)

    def regression_loss(self, prediction, target):
        return 0.5 * (prediction.get(self.out_keys[0]) - target[0]).square().squeeze(-1)


class GaussianCostCritic(CostCritic):
    """WC-SAC's Gaussian cost critic: a mean critic and a separate variance critic (official ``wcsac.py``).

    Mean target ``c + gamma Q_c'``; variance target
    ``c^2 + 2 gamma c Q_c' + gamma^2 V' + gamma^2 Q_c'^2 - Q_c^2`` (the second moment of the return minus the
    squared current mean), both clipped to [1e-8, 1e8]; variance loss ``0.5 (V + V_t - 2 sqrt(V V_t))``, half the
    squared difference of standard deviations. Unlike the official code, the bootstrap terms of the variance
    target are masked at terminal transitions as the mean's are (the official code leaves them unmasked, which
    only matters on tasks with terminal states).
    """

    expected_outputs = 2

    def mixture(self, output):
        mean = output.get(self.out_keys[0])
        variance = output.get(self.out_keys[1]).clamp(*_VARIANCE_RANGE)
        return mean, variance.sqrt(), mean.new_ones(mean.shape)

    def regression_target(self, prediction, bootstrap, cost, terminated, gamma):
        next_mean, next_variance = (bootstrap.get(key).detach() for key in self.out_keys)
        next_mean = self.bootstrap_value(next_mean)
        live = (~terminated).to(cost.dtype)
        mean_target = cost + gamma * live * next_mean
        variance_target = (
            cost.square()
            + 2 * gamma * live * cost * next_mean
            + gamma**2 * live * (next_variance.clamp(*_VARIANCE_RANGE) + next_mean.square())
            - prediction.get(self.out_keys[0]).detach().square()
        ).clamp(*_VARIANCE_RANGE)
        return mean_target, variance_target

    def regression_loss(self, prediction, target):
        mean, variance = (prediction.get(key) for key in self.out_keys)
        mean_target, variance_target = target
        variance = variance.clamp(*_VARIANCE_RANGE)
        mean_loss = 0.5 * (mean - mean_target).square()
        variance_loss = 0.5 * (variance + variance_target - 2 * (variance * variance_target).sqrt())
        return (mean_loss + variance_loss).squeeze(-1)


class EnsembleCostCritic(CostCritic):
    """CAL's ensemble of ``num_members`` independent TD(0) cost critics, each regressed on its own target
    ``c + gamma Q_c,i'`` (official ``cal.py`` with its default ``intrgt_max=False``). The loss keeps the members
    as copies of one scalar network with separately initialised parameters."""

    def __init__(self, network: TensorDictModule, num_members: int = 4, *, nonnegative_target: bool = False) -> None:
        super().__init__(network, nonnegative_target=nonnegative_target)
        check_positive_int(num_members, "num_members")
        self.num_members = num_members

    def mixture(self, output):
        # [E, *batch, 1] from the vmapped members -> E equal-weight points [*batch, E].
        members = output.get(self.out_keys[0]).squeeze(-1).movedim(0, -1)
        return members, members.new_zeros(members.shape), members.new_full(members.shape, 1 / self.num_members)

    def regression_target(self, prediction, bootstrap, cost, terminated, gamma):
        members = bootstrap.get(self.out_keys[0]).squeeze(-1).movedim(0, -1)  # [E, *batch, 1] -> [*batch, E]
        return (_td_target(cost, terminated, gamma, self.bootstrap_value(members)).detach(),)

    def regression_loss(self, prediction, target):
        members = prediction.get(self.out_keys[0]).squeeze(-1).movedim(0, -1)
        return 0.5 * (members - target[0]).square().mean(-1)


class GMMCostCritic(CostCritic):
    """The GMM safety critic of GMM-SSAC (Section 3.2, Alg. 2).

    Its target is the Bellman-EM mixture (:func:`~torchrl_scvar.bellman_em_target`) started from the current
    prediction at (s, a), with the target critic's mixture at (s', a'). Two regressions (docs/paper_errata.md §6):

    - ``"parameters"`` (the paper, Alg. 2 step 11): ``sum_k (mu_k - mu*_k)^2 + (sigma_k - sigma*_k)^2 +
      (w_k - w*_k)^2``. The network then learns E[mu_k], E[sigma_k], E[w_k] over transitions separately, which
      loses their covariance: it underestimates the cost where a rare transition pulls a component up and heavier.
    - ``"moments"`` (ours): the network converges to the pooled EM solution, the per-component sufficient
      statistics ``(w, w mu, w (sigma^2 + mu^2))`` averaged over transitions (which is EM on the pooled samples,
      so the mixture keeps the mean). The loss writes those statistics per parameter, each weighted by the
      target's weight ``w*``::

          w* log(w* / w) + w* ((mu - mu*) / s)^2 + w* ((sigma^2 - (sigma*^2 + (mu* - mu)^2)) / s^2)^2

      (``mu`` in the last term detached; ``s`` the batch's root-mean-square target return, detached). The weights'
      term is the cross-entropy of the softmax: its gradient in the logits is ``w - w*``, so a dead component
      whose target revives it (``reseed_dead``) gets a gradient of order ``w*``. Under a squared error ``(w -
      w*)^2`` that gradient is of order ``w``: a component of weight 1e-15 never comes back (measured on
      HopperVelocity, docs/losses.md). Its minimiser over transitions is ``w = E[w*]``, ``mu = E[w* mu*] /
      E[w*]`` and ``sigma^2 = E[w* (sigma*^2 + (mu* - mu)^2)] / E[w*]``: the pooled statistics. Squared errors on
      the raw statistics have the same minimiser but couple each weight to its component's location (``d(w mu)/d
      mu = w``): under gradient steps light components then hand their mass to their neighbours and the mixture
      collapses (measured on the crash chain of docs/paper_errata.md §6: one component of weight 0.97).

    Args:
        network: writes ``loc``, ``scale``, ``weight`` ``[*batch, K]`` (in that order).
        num_components: K (checked against the network's output at first use).
        blend, num_samples, em_iters, method, min_scale: see :func:`~torchrl_scvar.bellman_em_target`
            (Table 1: beta 0.6, M 500, one EM iteration).
        regression: ``"parameters"`` (default) or ``"moments"``.
        reseed_dead: where a target's lightest component is dead, split its heaviest one in its place
            (:func:`~torchrl_scvar.mixture.reseed_dead_component`; ours, off by default: the paper lets them be).
        compiled_em: Bellman-EM through ``torch.compile`` (the same targets up to float rounding, faster, with
            an eager fallback; see :func:`~torchrl_scvar.bellman_em_target`); None (default): on where a CPU
            kernel can be built (:func:`~torchrl_scvar.bellman_em.compiled_em_problem`) or on a GPU.
    """

    expected_outputs = 3

    def __init__(
        self,
        network: TensorDictModule,
        num_components: int = 4,
        *,
        blend: float = 0.6,
        num_samples: int = 500,
        em_iters: int = 1,
        method: str = "allocate",
        regression: str = "parameters",
        min_scale: float = DEFAULT_MIN_SCALE,
        reseed_dead: bool = False,
        compiled_em: bool | None = None,
    ) -> None:
        super().__init__(network)
        check_positive_int(num_components, "num_components")
        check_probability(blend, "blend", low_open=False)
        blend_sizes(num_samples, blend)
        check_positive_int(em_iters, "em_iters")
        check_choice(method, "method", SAMPLING_METHODS)
        check_choice(regression, "regression", REGRESSIONS)
        self._num_components = num_components
        self.blend, self.num_samples, self.em_iters = blend, num_samples, em_iters
        self.method, self.regression, self.min_scale = method, regression, min_scale
        if reseed_dead and num_components < 2:
            raise ValueError("reseed_dead needs num_components >= 2.")
        self.reseed_dead = reseed_dead
        self.compiled_em = compiled_em

    @property
    def num_components(self) -> int:
        return self._num_components

    def mixture(self, output):
        loc, scale, weight = (output.get(key) for key in self.out_keys)
        if loc.shape[-1] != self._num_components:
            raise ValueError(
                f"the GMM critic network outputs {loc.shape[-1]} components; num_components is {self._num_components}."
            )
        return loc, scale, weight

    def regression_target(self, prediction, bootstrap, cost, terminated, gamma):
        loc, scale, weight = self.mixture(prediction)
        target = bellman_em_target(
            loc.detach(),
            scale.detach(),
            weight.detach(),
            *self.mixture(bootstrap),
            cost,
            terminated,
            gamma=gamma,
            blend=self.blend,
            num_samples=self.num_samples,
            em_iters=self.em_iters,
            method=self.method,
            min_scale=self.min_scale,
            compiled_em=self._compiled_em_on(loc.device.type),
        )
        return reseed_dead_component(*target) if self.reseed_dead else target

    def _compiled_em_on(self, device_type: str) -> bool:
        if self.compiled_em is None:
            return compiled_em_problem(device_type) is None
        return self.compiled_em

    def regression_loss(self, prediction, target):
        loc, scale, weight = self.mixture(prediction)
        if self.regression == "parameters":
            # One [*batch, 3K] difference: fewer ops and gradient nodes than three [*batch, K] ones.
            return (torch.cat([loc, scale, weight], -1) - torch.cat(target, -1)).square().sum(-1)
        goal_loc, goal_scale, goal_weight = target
        rms = (goal_weight * (goal_scale.square() + goal_loc.square())).sum(-1).mean().sqrt().clamp_min(self.min_scale)
        # Second moment about the predicted location: at the fixed point that location is the pooled mean, and the
        # term's minimiser the pooled variance of the component.
        spread = goal_scale.square() + (goal_loc - loc.detach()).square()
        tiny = torch.finfo(weight.dtype).tiny
        return (
            goal_weight * (goal_weight.clamp_min(tiny).log() - weight.clamp_min(tiny).log())
            + goal_weight * ((loc - goal_loc) / rms).square()
            + goal_weight * ((scale.square() - spread) / rms.square()).square()
        ).sum(-1)


def quantile_levels(num_quantiles: int, *, dtype=torch.float32, device=None) -> Tensor:
    """The levels ``tau_i = (2 i - 1) / (2 N)``, i = 1..N, whose quantiles minimise the 1-Wasserstein distance to a
    law among N equal-weight points (Dabney et al. 2018, Lemma 2): ``[N]``."""
    check_positive_int(num_quantiles, "num_quantiles")
    return (torch.arange(num_quantiles, dtype=dtype, device=device) + 0.5) / num_quantiles


def quantile_huber_loss(prediction: Tensor, target: Tensor, kappa: float = 1.0) -> Tensor:
    """QR-DQN's quantile Huber loss of predicted quantiles ``[*batch, N]`` (at :func:`quantile_levels`) against
    target samples ``[*batch, M]``: ``sum_i mean_j |tau_i - 1{u_ij < 0}| H_kappa(u_ij) / kappa``, ``u_ij =
    target_j - prediction_i``, ``H_kappa`` the Huber loss (``0.5 u^2`` within kappa, ``kappa (|u| - kappa / 2)``
    beyond). Its minimiser over the prediction tends to the target law's quantiles as kappa -> 0. ``[*batch]``."""
    if not kappa > 0:
        raise ValueError(f"kappa must be > 0; got {kappa}.")
    levels = quantile_levels(prediction.shape[-1], dtype=prediction.dtype, device=prediction.device)
    error = target.unsqueeze(-2) - prediction.unsqueeze(-1)  # [*batch, N, M]
    huber = torch.nn.functional.huber_loss(error, torch.zeros_like(error), reduction="none", delta=kappa)
    weight = (levels.unsqueeze(-1) - (error.detach() < 0).to(error.dtype)).abs()
    return (weight * huber / kappa).mean(-1).sum(-1)


class QuantileCostCritic(CostCritic):
    """A quantile critic of the cost return (QR-DQN, Dabney et al. 2018), as the SRCPO repository's distributional
    baselines (SDAC, SDPO, CVaR-CPO, SRCPO) use: the network writes N values ``"cost_quantiles"`` ``[*batch, N]``,
    the quantiles at :func:`quantile_levels`. As a mixture they are N equal-weight points, so ``quantile_cvar`` (and,
    slower, ``mixture_cvar``) reads their CVaR (the mean of the upper alpha share of the points) and
    ``gaussian_cvar`` SDAC's ``mean + std phi(Phi^-1(alpha)) / alpha`` of them.

    Target: ``c + gamma (1 - terminated) theta'_j``, the target network's N quantiles at (s', a') mapped through the
    Bellman operator; loss: :func:`quantile_huber_loss` (``kappa`` 1, QR-DQN's).

    Args:
        network: writes ``[*batch, num_quantiles]`` (:func:`~torchrl_scvar.modules.make_cost_critic` ``"quantile"``).
        num_quantiles: N (the SRCPO repository: 25 per critic).
        kappa: the Huber threshold.
    """

    def __init__(
        self,
        network: TensorDictModule,
        num_quantiles: int = 25,
        *,
        kappa: float = 1.0,
        nonnegative_target: bool = False,
    ) -> None:
        super().__init__(network, nonnegative_target=nonnegative_target)
        check_positive_int(num_quantiles, "num_quantiles")
        if not kappa > 0:
            raise ValueError(f"kappa must be > 0; got {kappa}.")
        self._num_quantiles, self.kappa = num_quantiles, kappa

    @property
    def num_components(self) -> int:
        return self._num_quantiles

    def mixture(self, output):
        quantiles = output.get(self.out_keys[0])
        if quantiles.shape[-1] != self._num_quantiles:
            raise ValueError(
                f"the quantile critic network outputs {quantiles.shape[-1]} values; num_quantiles is "
                f"{self._num_quantiles}."
            )
        return (
            quantiles,
            quantiles.new_zeros(quantiles.shape),
            quantiles.new_full(quantiles.shape, 1 / quantiles.shape[-1]),
        )

    def regression_target(self, prediction, bootstrap, cost, terminated, gamma):
        value = self.bootstrap_value(bootstrap.get(self.out_keys[0]))
        return (_td_target(cost, terminated, gamma, value).detach(),)

    def regression_loss(self, prediction, target):
        return quantile_huber_loss(prediction.get(self.out_keys[0]), target[0], self.kappa)
