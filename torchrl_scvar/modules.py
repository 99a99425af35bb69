"""Networks: the GMM safety-critic head and the factories of actors and critics of every algorithm.

All networks are TensorDict modules whose keys can be renamed. Critics over (s, a) read
``["observation", "action"]``; the PPO value critics read ``["observation"]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_scvar._validation import check_choice, check_positive_int
from torchrl_scvar.mixture import DEFAULT_MIN_SCALE

__all__ = [
    "COST_CRITIC_KINDS",
    "GMMHead",
    "StackedCritic",
    "TruncatedNormalSampler",
    "make_actor",
    "make_cost_critic",
    "make_qvalue",
    "make_value",
]

COST_CRITIC_KINDS = ("scalar", "gaussian", "ensemble", "gmm", "quantile")

POSITIVE_MAPS = ("softplus", "abs")

GMM_KEYS = ("cost_loc", "cost_scale", "cost_weight")


class GMMHead(nn.Module):
    """Maps features ``[*batch, F]`` to a K-component mixture ``(loc, scale, weight)``, each ``[*batch, K]``.

    ``scale = softplus(.) + min_scale`` and ``weight = softmax(.)``. At initialisation the locations are spread
    evenly over ``loc_range`` and every scale is half its width, so the components overlap broadly: EM keeps
    identical components identical forever, and a component that starts far from every cost return gets no
    responsibility and dies where it stands (where SCVaR, blind to weights, still sees it; docs/paper_errata.md §4).
    The range should cover the plausible returns, e.g. ``(0, max_cost / (1 - gamma))``.

    With ``nonnegative_loc`` the locations go through the same positive map as the scales: a cost return is never
    negative where costs are not, and an unbounded head can put a component's CVaR below 0 (measured on
    HopperVelocity: SCVaR -5.2 at the replay actions), which the actor then exploits.

    ``positive_map`` is that map. ``"softplus"`` (the default) saturates: far below zero its slope vanishes, so a
    component pushed to loc 0 and scale ``min_scale`` by returns of exactly 0 stays there when costs appear (measured
    on HopperVelocity: SCVaR 0.000798 at every replay action from 8k frames on, gradient 0; docs/losses.md).
    ``"abs"`` (``|x|``) has slope +-1 everywhere, so a pinned component moves again as soon as its target does.
    """

    def __init__(
        self,
        in_features: int,
        num_components: int = 4,
        *,
        loc_range: tuple[float, float] = (0.0, 1.0),
        min_scale: float = DEFAULT_MIN_SCALE,
        nonnegative_loc: bool = False,
        positive_map: str = "softplus",
    ) -> None:
        super().__init__()
        check_positive_int(num_components, "num_components")
        check_choice(positive_map, "positive_map", POSITIVE_MAPS)
        low, high = (float(v) for v in loc_range)
        if not high >= low:
            raise ValueError(f"loc_range must be (low, high) with high >= low; got {loc_range}.")
        if not min_scale > 0:
            raise ValueError(f"min_scale must be > 0; got {min_scale}.")
        self.num_components, self.min_scale, self.nonnegative_loc = num_components, min_scale, nonnegative_loc
        self.positive_map = positive_map
        if nonnegative_loc and low < 0:
            raise ValueError(f"nonnegative_loc needs loc_range with low >= 0; got {loc_range}.")
        # One layer for the three parameter groups: [loc | raw scale | logit], each K wide.
        self.linear = nn.Linear(in_features, 3 * num_components)
        spacing = (high - low) / num_components
        with torch.no_grad():
            self.linear.weight.mul_(0.01)
            loc_bias, scale_bias, logit_bias = self.linear.bias.view(3, num_components)
            initial_loc = low + spacing * (torch.arange(num_components) + 0.5)
            if nonnegative_loc:
                initial_loc = self._positive_inverse(initial_loc.clamp_min(min_scale))
            loc_bias.copy_(initial_loc)
            initial_scale = max(0.5 * (high - low) - min_scale, 1e-2)
            scale_bias.copy_(self._positive_inverse(torch.full((num_components,), initial_scale)))
            logit_bias.zero_()

    def _positive(self, raw: Tensor) -> Tensor:
        return raw.abs() if self.positive_map == "abs" else nn.functional.softplus(raw)

    def _positive_inverse(self, value: Tensor) -> Tensor:
        return value if self.positive_map == "abs" else value + torch.log(-torch.expm1(-value))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        loc, raw_scale, logit = self.linear(features).chunk(3, dim=-1)
        if self.nonnegative_loc:
            loc = self._positive(loc)
        return loc, self._positive(raw_scale) + self.min_scale, torch.softmax(logit, dim=-1)


class _Trunk(nn.Module):
    """An MLP over the concatenated inputs, then a head."""

    def __init__(self, in_features: int, hidden: Sequence[int], head: nn.Module | int) -> None:
        super().__init__()
        out = hidden[-1] if hidden else in_features
        self.body = (
            MLP(
                in_features=in_features,
                out_features=out,
                num_cells=list(hidden[:-1]),
                activation_class=nn.ReLU,
                activate_last_layer=True,
            )
            if hidden
            else nn.Identity()
        )
        self.head = head if isinstance(head, nn.Module) else nn.Linear(out, head)

    def forward(self, *inputs: Tensor):
        return self.head(self.body(torch.cat(inputs, dim=-1)))


class StackedCritic(nn.Module):
    """Independent critics over the same input, outputs stacked on the last axis: the WC-SAC mean and variance
    critics (two separate networks, as in the official code), the second passed through softplus."""

    def __init__(self, in_features: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.mean = _Trunk(in_features, hidden, 1)
        self.variance = _Trunk(in_features, hidden, 1)

    def forward(self, *inputs: Tensor) -> tuple[Tensor, Tensor]:
        return self.mean(*inputs), nn.functional.softplus(self.variance(*inputs))


class TruncatedNormalSampler(nn.Module):
    """A learned law on the unit cube ``[0, 1]^M``: independent Normals of mean ``sigmoid(pre_mean)`` (the
    parameter, initialised at 0, the mean 0.5) and a fixed standard deviation, truncated to [0, 1]. Its draws are
    reparameterised (the inverse CDF of a uniform), so a loss of a draw has a gradient in the mean: SRCPO's sampler of
    its spectral risk's dual variables. The buffer ``current`` ``[M]`` holds the draw the policy acts with.

    Args:
        size: M, the cube's dimension.
        std: the Normals' standard deviation (the SRCPO repository's 0.05), > 0.
    """

    def __init__(self, size: int, std: float = 0.05) -> None:
        check_positive_int(size, "size")
        if not std > 0:
            raise ValueError(f"std must be > 0; got {std}.")
        super().__init__()
        self.std = float(std)
        self.pre_mean = nn.Parameter(torch.zeros(size))
        self.register_buffer("current", torch.full((size,), 0.5))

    @property
    def mean(self) -> Tensor:
        """The untruncated Normals' means ``[M]``."""
        return torch.sigmoid(self.pre_mean)

    def _standard_bounds(self) -> tuple[Tensor, Tensor]:
        return -self.mean / self.std, (1 - self.mean) / self.std

    def rsample(self, sample_shape: Sequence[int] = ()) -> Tensor:
        """Draws ``[*sample_shape, M]`` with a gradient in ``pre_mean``."""
        low, high = self._standard_bounds()
        uniform = torch.rand(*sample_shape, len(self.pre_mean), device=self.pre_mean.device)
        low_cdf, high_cdf = torch.special.ndtr(low), torch.special.ndtr(high)
        standard = torch.special.ndtri(low_cdf + uniform * (high_cdf - low_cdf))
        return (self.mean + self.std * standard).clamp(0.0, 1.0)

    def log_prob(self, value: Tensor) -> Tensor:
        """The log-density ``[*batch]`` of points ``[*batch, M]`` of the cube."""
        low, high = self._standard_bounds()
        standard = (value - self.mean) / self.std
        log_density = -0.5 * standard.square() - 0.5 * math.log(2 * math.pi) - math.log(self.std)
        return (log_density - torch.log(torch.special.ndtr(high) - torch.special.ndtr(low))).sum(-1)

    @torch.no_grad()
    def resample(self) -> None:
        """A new ``current``."""
        self.current.copy_(self.rsample())


def make_actor(
    observation_dim: int,
    action_spec: TensorSpec,
    hidden: Sequence[int] = (256, 256),
    *,
    risk_level_head: bool = False,
    return_log_prob: bool = False,
    observation_key: NestedKey = "observation",
) -> ProbabilisticActor:
    """The tanh-Gaussian actor of SAC and PPO (PPO's collector records the log-probability: ``return_log_prob``).
    With ``risk_level_head`` the network also outputs ``"risk_level"``, a state-dependent tail level alpha(s) in
    (0, 1) (sigmoid), for the adaptive-alpha variant (paper E.6)."""
    action_dim = action_spec.shape[-1]
    out_features = 2 * action_dim + int(risk_level_head)
    trunk = _Trunk(observation_dim, hidden, out_features)
    keys = ["loc", "scale"] + (["risk_level"] if risk_level_head else [])
    module = TensorDictModule(_ActorHead(trunk, action_dim, risk_level_head), in_keys=[observation_key], out_keys=keys)
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=return_log_prob,
    )


class _ActorHead(nn.Module):
    def __init__(self, trunk: nn.Module, action_dim: int, risk_level_head: bool) -> None:
        super().__init__()
        self.trunk, self.action_dim, self.risk_level_head = trunk, action_dim, risk_level_head
        self.split = NormalParamExtractor()

    def forward(self, observation: Tensor):
        out = self.trunk(observation)
        loc, scale = self.split(out[..., : 2 * self.action_dim])
        if not self.risk_level_head:
            return loc, scale
        # Kept inside (0, 1): alpha = 0 is the worst case, where the CVaR factor diverges.
        return loc, scale, torch.sigmoid(out[..., -1:]).clamp(1e-3, 1 - 1e-3)


def make_qvalue(
    observation_dim: int,
    action_dim: int,
    hidden: Sequence[int] = (256, 256),
    *,
    observation_key: NestedKey = "observation",
) -> ValueOperator:
    """SAC's Q(s, a) network, writing ``"state_action_value"``."""
    return ValueOperator(_Trunk(observation_dim + action_dim, hidden, 1), in_keys=[observation_key, "action"])


def make_value(observation_dim: int, hidden: Sequence[int] = (256, 256)) -> ValueOperator:
    """PPO's V(s) network, writing ``"state_value"``."""
    return ValueOperator(_Trunk(observation_dim, hidden, 1), in_keys=["observation"])


def make_cost_critic(
    kind: str,
    in_features: int,
    hidden: Sequence[int] = (256, 256),
    *,
    num_components: int = 4,
    loc_range: tuple[float, float] | None = None,
    min_scale: float = DEFAULT_MIN_SCALE,
    nonnegative_loc: bool = False,
    positive_map: str = "softplus",
    in_keys: Sequence[NestedKey] = ("observation", "action"),
) -> TensorDictModule:
    """A cost critic network of one kind (see :mod:`torchrl_scvar.objectives.cost_critics`).

    - ``"scalar"``: writes ``"cost_value"`` ``[*batch, 1]`` (SAC-Lag; one member of a CAL ensemble).
    - ``"gaussian"``: writes ``"cost_value"`` and ``"cost_variance"`` (WC-SAC).
    - ``"gmm"``: writes ``"cost_loc"``, ``"cost_scale"``, ``"cost_weight"`` ``[*batch, K]``.
    - ``"quantile"``: writes ``"cost_quantiles"`` ``[*batch, N]``, N = ``num_components`` (QR-DQN's quantiles).

    ``in_features`` is the size of the concatenated inputs (observation + action for (s, a) critics, the
    observation for PPO's state critics). An ensemble (CAL) is one ``"scalar"`` network replicated by the loss.
    ``loc_range`` (``"gmm"`` only, required there): the range of the task's discounted cost returns, over which the
    head spreads its initial locations (:func:`~torchrl_scvar.objectives.task_constraint`).
    ``nonnegative_loc``: the GMM head's locations >= 0; ``positive_map``: how its scales (and those locations) are
    kept positive (:class:`GMMHead`).
    """
    check_choice(kind, "kind", COST_CRITIC_KINDS)
    in_keys = list(in_keys)
    if kind in ("scalar", "ensemble"):
        return TensorDictModule(_Trunk(in_features, hidden, 1), in_keys=in_keys, out_keys=["cost_value"])
    if kind == "gaussian":
        return TensorDictModule(
            StackedCritic(in_features, hidden), in_keys=in_keys, out_keys=["cost_value", "cost_variance"]
        )
    if kind == "quantile":
        return TensorDictModule(
            _Trunk(in_features, hidden, num_components), in_keys=in_keys, out_keys=["cost_quantiles"]
        )
    if loc_range is None:
        raise ValueError(
            "a 'gmm' cost critic needs loc_range, the range of the task's discounted cost returns "
            "(torchrl_scvar.objectives.task_constraint(env, gamma).loc_range for a known env)."
        )
    head = GMMHead(
        hidden[-1] if hidden else in_features,
        num_components,
        loc_range=loc_range,
        min_scale=min_scale,
        nonnegative_loc=nonnegative_loc,
        positive_map=positive_map,
    )
    return TensorDictModule(_Trunk(in_features, hidden, head), in_keys=in_keys, out_keys=list(GMM_KEYS))
