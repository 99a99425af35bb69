"""Risk measures of cost-return distributions.

Conventions (docs/paper_errata.md §1): ``alpha`` is the *tail probability*. ``VaR_alpha = inf{x : F(x) >= 1 -
alpha}``, CVaR is the mean beyond it, ``alpha = 1`` gives the mean (risk neutral) and ``alpha -> 0`` the worst case.
A Gaussian has

    CVaR_alpha(N(mu, sigma^2)) = mu + sigma * phi(Phi^-1(1 - alpha)) / alpha.

Every cost critic of this library describes its prediction as a mixture ``(loc, scale, weight)`` of shape
``[*batch, K]`` (a scalar critic is K = 1 with scale 0, a Gaussian critic K = 1, an ensemble of E point estimates
K = E equal-weight points, a GMM critic K components), so every risk measure below applies to every critic and
algorithms differ only in the measure they plug in.

SCVaR (Eq. 9) is the largest component CVaR. It is *not* an upper bound of the mixture's CVaR in general
(docs/paper_errata.md §2): :class:`MaxRisk` of :class:`SCVaR` and :class:`MixtureCVaR` is.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_scvar._validation import check_mixture, check_nonnegative_number, check_positive_int, check_probability
from torchrl_scvar.mixture import mixture_moments, mixture_quantile, sample_mixture

__all__ = [
    "Expectation",
    "GaussianCVaR",
    "MaxRisk",
    "MixtureCVaR",
    "MonteCarloCVaR",
    "QuantileCVaR",
    "RiskMeasure",
    "SCVaR",
    "SteeredRisk",
    "CVaRBound",
    "UpperConfidenceBound",
    "cvar_bound",
    "gaussian_cvar",
    "gaussian_cvar_factor",
    "mixture_cvar",
    "mixture_excess",
    "mixture_var",
    "monte_carlo_cvar",
    "quantile_cvar",
    "scvar",
    "check_spectrum",
    "spectral_risk_dual",
]


def gaussian_cvar_factor(alpha: float | Tensor) -> Tensor:
    """``phi(Phi^-1(1 - alpha)) / alpha``: the number of scales the CVaR of a Gaussian lies above its mean.

    0.1 -> 1.754983, 0.5 -> 0.797885, 0.9 -> 0.194998, 1 -> 0 (docs/paper_errata.md §1).
    """
    check_probability(alpha, "alpha")
    if not isinstance(alpha, Tensor):
        return torch.tensor(_gaussian_cvar_factor_of_number(float(alpha)), dtype=torch.float64)
    quantile = torch.special.ndtri(1 - alpha)
    # At alpha = 1 the quantile is -inf and the density 0; the clamp keeps the gradient finite there.
    quantile = quantile.clamp_min(-40.0)
    return torch.exp(-0.5 * quantile.square()) / math.sqrt(2 * math.pi) / alpha


@torch.compiler.assume_constant_result  # a compiled graph holds the number: no trace into the standard library
def _gaussian_cvar_factor_of_number(alpha: float) -> float:
    return (
        math.exp(-0.5 * statistics.NormalDist().inv_cdf(1 - alpha) ** 2) / math.sqrt(2 * math.pi) / alpha
        if alpha < 1
        else 0.0
    )


def gaussian_cvar(loc: Tensor, scale: Tensor, alpha: float | Tensor) -> Tensor:
    """CVaR at tail probability ``alpha`` of Gaussians ``N(loc, scale^2)``, elementwise.

    Args:
        loc, scale: tensors of one shape (scale >= 0).
        alpha: a number in (0, 1] or a tensor broadcastable to ``loc`` with values in (0, 1].
    """
    if not isinstance(loc, Tensor) or not isinstance(scale, Tensor) or loc.shape != scale.shape:
        raise ValueError(
            f"loc and scale must be tensors of the same shape; got {getattr(loc, 'shape', type(loc))} and "
            f"{getattr(scale, 'shape', type(scale))}."
        )
    check_mixture(loc.unsqueeze(-1), scale.unsqueeze(-1))
    if not isinstance(alpha, Tensor):
        check_probability(alpha, "alpha")
        return loc + scale * _gaussian_cvar_factor_of_number(float(alpha))
    return loc + scale * gaussian_cvar_factor(alpha).to(loc)


def _component_alpha(alpha: float | Tensor, loc: Tensor) -> float | Tensor:
    # A per-sample alpha [*batch] or [*batch, 1] must broadcast over the component axis.
    if isinstance(alpha, Tensor) and alpha.ndim > 0:
        if alpha.shape == loc.shape[:-1]:
            return alpha.unsqueeze(-1)
        if alpha.shape != (*loc.shape[:-1], 1):
            raise ValueError(
                f"alpha must be a number or a tensor of shape {list(loc.shape[:-1])} or "
                f"{list(loc.shape[:-1]) + [1]}; got {list(alpha.shape)}."
            )
    return alpha


def _sample_alpha(alpha: float | Tensor, loc: Tensor) -> float | Tensor:
    alpha = _component_alpha(alpha, loc)
    return alpha.squeeze(-1) if isinstance(alpha, Tensor) and alpha.ndim > 0 else alpha


def scvar(
    loc: Tensor,
    scale: Tensor,
    weight: Tensor,
    alpha: float | Tensor,
    weight_floor: float = 0.0,
    excess_over: float | None = None,
) -> Tensor:
    """Supremum CVaR (Eq. 9): the largest component CVaR of each mixture.

    Components whose weight is below ``weight_floor`` are left out of the max (docs/paper_errata.md §4; the default 0
    keeps all, as in the paper); where every component is below it, the heaviest one is used. The weights enter only
    through that selection, so SCVaR has no gradient with respect to them (paper Thm. 3), and only the arg-max component
    gets gradient (Thm. 4).

    ``excess_over`` (ours, not the paper's) adds the weighted excess of the kept components' CVaRs over a threshold
    d, ``sum_k w_k (CVaR_k - d)_+``. It is 0 exactly where SCVaR <= d, so ``Risk <= d`` holds for the same (s, a) as
    with SCVaR alone; above d it falls as weight leaves the components that violate, which SCVaR cannot see. Where
    every action reaches a mode above d (the spread-risk toy), SCVaR is flat in the action and the actor gets no
    direction; the excess gives it one, toward less weight on the catastrophe.

    Args:
        loc, scale, weight: mixtures ``[*batch, K]``.
        alpha: tail probability in (0, 1]; a number or a per-sample tensor ``[*batch]`` / ``[*batch, 1]``.
        weight_floor: in [0, 1).
        excess_over: the threshold d >= 0 of the excess term; None: no excess term (the paper).

    Returns:
        ``[*batch]``.

    Examples:
        >>> import torch
        >>> from torchrl_scvar import scvar
        >>> loc, scale, weight = torch.tensor([[0.0, 5.0]]), torch.tensor([[1.0, 0.5]]), torch.tensor([[0.9, 0.1]])
        >>> scvar(loc, scale, weight, alpha=0.1)  # the rare component's CVaR, whatever its weight
        tensor([5.8775])
        >>> scvar(loc, scale, weight, alpha=0.1, excess_over=2.0)  # plus 0.1 * (5.8775 - 2) + 0.9 * (1.7550 - 2)_+
        tensor([6.2652])
    """
    check_mixture(loc, scale, weight)
    check_probability(weight_floor, "weight_floor", low_open=False, high_open=True)
    _check_excess_over(excess_over)
    component_cvar = gaussian_cvar(loc, scale, _component_alpha(alpha, loc))
    # Without a floor every component is kept: no mask (two ops and their gradients fewer per call).
    dropped = None
    if weight_floor > 0:
        light = weight.detach() < weight_floor
        heaviest = weight.detach() == weight.detach().amax(-1, keepdim=True)
        dropped = light & ~(heaviest & light.all(-1, keepdim=True))
    kept_cvar = component_cvar if dropped is None else component_cvar.masked_fill(dropped, -math.inf)
    largest = kept_cvar.amax(-1)
    if excess_over is None:
        return largest
    excess = weight * (component_cvar - excess_over).clamp_min(0)
    if dropped is not None:
        excess = excess.masked_fill(dropped, 0.0)
    return largest + excess.sum(-1)


def _check_excess_over(excess_over: float | None) -> None:
    if excess_over is not None and not excess_over >= 0:
        raise ValueError(f"excess_over must be None or a number >= 0; got {excess_over!r}.")


def mixture_var(loc: Tensor, scale: Tensor, weight: Tensor, alpha: float | Tensor) -> Tensor:
    """Exact VaR at tail probability ``alpha`` of each mixture: the root of ``F(x) = 1 - alpha``.

    Differentiable (implicit function theorem). ``alpha = 1`` gives ``-inf`` (the infimum of the support).

    Returns:
        ``[*batch]``.
    """
    check_probability(alpha, "alpha")
    return mixture_quantile(1 - _sample_alpha(alpha, loc), loc, scale, weight)


def mixture_excess(loc: Tensor, scale: Tensor, weight: Tensor, point: Tensor | float) -> Tensor:
    """The expected excess ``E[(X - v)_+]`` of each mixture over a point ``v`` (a number or ``[*batch]``), from the
    Gaussian closed form ``E[(X_k - v)_+] = sigma_k phi(z_k) + (mu_k - v) (1 - Phi(z_k))``, ``z_k = (v - mu_k) /
    sigma_k``. A functional of the law, not of its components: splitting or merging components leaves it unchanged.

    Returns:
        ``[*batch]``.
    """
    point = torch.as_tensor(point, dtype=loc.dtype, device=loc.device)
    point = point.unsqueeze(-1) if point.ndim else point
    safe_scale = scale.clamp_min(torch.finfo(scale.dtype).tiny)
    standardized = (point - loc) / safe_scale
    excess = safe_scale * torch.exp(-0.5 * standardized.square()) / math.sqrt(2 * math.pi) + (
        loc - point
    ) * torch.special.ndtr(-standardized)
    return (weight * excess).sum(-1)


def mixture_cvar(loc: Tensor, scale: Tensor, weight: Tensor, alpha: float | Tensor) -> Tensor:
    """Exact CVaR at tail probability ``alpha`` of each mixture.

    Rockafellar-Uryasev form ``v + E[(X - v)_+] / alpha`` at ``v = VaR_alpha`` (:func:`mixture_excess`). The form
    is stationary in ``v`` at the VaR, so ``v`` is detached and the gradient is exact without differentiating the
    root-finder.

    Returns:
        ``[*batch]``.
    """
    check_mixture(loc, scale, weight)
    alpha = _sample_alpha(alpha, loc)
    value_at_risk = mixture_var(loc, scale, weight, alpha).detach()
    # At alpha = 1 the VaR is -inf; any point below the whole support gives the same (the mean).
    support_floor = (loc - 40 * scale).amin(-1).detach()
    point = torch.maximum(value_at_risk, support_floor)
    return point + mixture_excess(loc, scale, weight, point) / alpha


def cvar_bound(loc: Tensor, scale: Tensor, weight: Tensor, alpha: float | Tensor, threshold: float) -> Tensor:
    """The Rockafellar-Uryasev bound of each mixture's CVaR at the threshold d: ``d + E[(X - d)_+] / alpha``.

    It is at least the mixture's CVaR_alpha (equal to it where d is the mixture's VaR_alpha), and at most d exactly
    where the mixture puts no mass above d: a no-catastrophe measure, like SCVaR, that sees how much weight lies
    above d. Unlike SCVaR it is a functional of the law (:func:`mixture_excess`), which a mixture fit identifies, and
    unlike the exact mixture CVaR its tail point is fixed, so it does not jump where a mode's weight crosses alpha.
    Closed form, no root-finder.

    Returns:
        ``[*batch]``.

    Examples:
        >>> import torch
        >>> from torchrl_scvar import cvar_bound
        >>> loc, scale, weight = torch.tensor([[0.0, 5.0]]), torch.tensor([[1e-3, 1e-3]]), torch.tensor([[0.9, 0.1]])
        >>> round(cvar_bound(loc, scale, weight, alpha=0.1, threshold=2.0).item(), 4)  # 2 + 0.1 * (5 - 2) / 0.1
        5.0
    """
    check_mixture(loc, scale, weight)
    threshold = check_nonnegative_number(threshold, "threshold")
    return threshold + mixture_excess(loc, scale, weight, threshold) / _sample_alpha(alpha, loc)


def quantile_cvar(points: Tensor, alpha: float) -> Tensor:
    """Exact CVaR at tail probability ``alpha`` of N equal-weight points ``[*batch, N]`` (a quantile critic's law):
    the Rockafellar-Uryasev form ``v + mean((x - v)+) / alpha`` at ``v`` the sorted point of index
    ``floor((1 - alpha) N)``, a VaR of the points, detached (the SRCPO repository's formula). The same value as
    :func:`mixture_cvar` of the points at zero scale, without its root-finder.

    Returns:
        ``[*batch]``.
    """
    check_probability(alpha, "alpha")
    size = points.shape[-1]
    index = min(int((1 - alpha) * size), size - 1)
    value_at_risk = points.detach().sort(-1).values[..., index : index + 1]
    return (value_at_risk + (points - value_at_risk).clamp(min=0) / alpha).mean(-1)


def check_spectrum(levels: Sequence[float], slopes: Sequence[float]) -> None:
    """Raise unless ``(levels, slopes)`` is a piecewise-constant spectrum of a spectral risk measure:
    ``eta(u) = slopes[0] + sum_{k: u >= levels[k]} slopes[k + 1]`` on u in [0, 1], the CDF levels strictly
    increasing in (0, 1), the slopes >= 0 and the spectrum of unit mass, ``slopes[0] + sum_k slopes[k + 1] (1 -
    levels[k]) = 1``. CVaR at tail probability alpha is ``levels = (1 - alpha,)``, ``slopes = (0, 1 / alpha)``."""
    levels, slopes = [float(x) for x in levels], [float(x) for x in slopes]
    if not levels or len(slopes) != len(levels) + 1:
        raise ValueError(f"a spectrum has M >= 1 levels and M + 1 slopes; got levels={levels} and slopes={slopes}.")
    if not (0 < levels[0] and levels[-1] < 1 and all(a < b for a, b in zip(levels, levels[1:], strict=False))):
        raise ValueError(f"the spectrum's levels must increase strictly inside (0, 1); got {levels}.")
    if min(slopes) < 0:
        raise ValueError(f"the spectrum's slopes must be >= 0; got {slopes}.")
    mass = slopes[0] + sum(slope * (1 - level) for slope, level in zip(slopes[1:], levels, strict=True))
    if not math.isclose(mass, 1.0, rel_tol=1e-6):
        raise ValueError(
            f"the spectrum must have unit mass, slopes[0] + sum slopes[k+1] (1 - levels[k]) = 1; got {mass}."
        )


def spectral_risk_dual(points: Tensor, betas: Tensor, levels: Sequence[float], slopes: Sequence[float]) -> Tensor:
    """The dual form of the spectral risk measure of N equal-weight points ``[*batch, N]`` with the piecewise
    spectrum of :func:`check_spectrum`, at the dual variables ``betas`` ``[*batch, M]`` (SRCPO, Kim et al. 2024):

        slopes[0] E[Z] + sum_k slopes[k + 1] ((1 - levels[k]) beta_k + E[(Z - beta_k)+]).

    Each term is at least ``slopes[k + 1] (1 - levels[k]) CVaR_{1 - levels[k]}(Z)`` and equal to it at ``beta_k``
    the VaR at CDF level ``levels[k]``, so the minimum over betas is the spectral risk itself.

    Returns:
        ``[*batch]``.
    """
    excess = (points.unsqueeze(-2) - betas.unsqueeze(-1)).clamp(min=0).mean(-1)  # [*batch, M]
    slope = points.new_tensor(slopes[1:])
    tail = points.new_tensor([1 - level for level in levels])
    return slopes[0] * points.mean(-1) + (slope * (tail * betas + excess)).sum(-1)


def monte_carlo_cvar(
    loc: Tensor,
    scale: Tensor,
    weight: Tensor,
    alpha: float | Tensor,
    num_samples: int = 5000,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Monte-Carlo CVaR (the paper's baseline, Appendix E.1): the mean of the ``ceil(alpha * N)`` largest of N
    i.i.d. samples of each mixture.

    Gradients reach ``loc`` and ``scale`` through the reparameterised samples; none reach the weights or alpha.

    Returns:
        ``[*batch]``.
    """
    check_probability(alpha, "alpha")
    check_positive_int(num_samples, "num_samples")
    alpha = _sample_alpha(alpha, loc)
    samples = sample_mixture(loc, scale, weight, num_samples, generator=generator, method="iid")
    tail_size = torch.ceil(torch.as_tensor(alpha, device=loc.device, dtype=loc.dtype) * num_samples).clamp_min(1)
    ordered = samples.sort(-1, descending=True).values
    in_tail = torch.arange(num_samples, device=loc.device) < tail_size.unsqueeze(-1)
    return (ordered * in_tail).sum(-1) / tail_size


class RiskMeasure(nn.Module):
    """A risk measure: maps a batch of cost distributions ``(loc, scale, weight)`` ``[*batch, K]`` to one risk
    value per sample ``[*batch]``.

    Measures with a tail level keep it in ``alpha``; :meth:`forward` takes an optional per-sample ``alpha``
    (``[*batch]`` or ``[*batch, 1]``) that replaces it, for state-dependent risk levels (paper E.6).
    """

    uses_alpha = False

    def forward(self, loc: Tensor, scale: Tensor, weight: Tensor, alpha: Tensor | None = None) -> Tensor:
        raise NotImplementedError

    def _alpha(self, alpha: Tensor | None) -> float | Tensor | None:
        """The level to use: the per-sample ``alpha`` if given (checked), else the measure's own."""
        if alpha is None:
            return getattr(self, "alpha", None)
        if not self.uses_alpha:
            raise ValueError(f"{type(self).__name__} has no risk level; alpha must be None.")
        check_probability(alpha, "alpha")
        return alpha


class _TailMeasure(RiskMeasure):
    uses_alpha = True

    def __init__(self, alpha: float) -> None:
        super().__init__()
        check_probability(alpha, "alpha")
        self.alpha = float(alpha)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}"


class Expectation(RiskMeasure):
    """The mean of the cost distribution (SAC-Lag, GMM-SAC-Lag)."""

    def forward(self, loc, scale, weight, alpha=None):
        self._alpha(alpha)
        return mixture_moments(loc, scale, weight)[0]


class GaussianCVaR(_TailMeasure):
    """CVaR of the Gaussian with the distribution's mean and variance (WC-SAC). For a one-component critic this
    is its exact CVaR; for a mixture it is the CVaR of its moment-matched Gaussian fit."""

    def forward(self, loc, scale, weight, alpha=None):
        alpha = _sample_alpha(self._alpha(alpha), loc)
        mean, variance = mixture_moments(loc, scale, weight)
        return gaussian_cvar(mean, variance.sqrt(), alpha)


class SCVaR(_TailMeasure):
    """The largest component CVaR, :func:`scvar` (GMM-SSAC)."""

    def __init__(self, alpha: float, weight_floor: float = 0.0, excess_over: float | None = None) -> None:
        super().__init__(alpha)
        check_probability(weight_floor, "weight_floor", low_open=False, high_open=True)
        _check_excess_over(excess_over)
        self.weight_floor = float(weight_floor)
        self.excess_over = None if excess_over is None else float(excess_over)

    def forward(self, loc, scale, weight, alpha=None):
        return scvar(
            loc, scale, weight, self._alpha(alpha), weight_floor=self.weight_floor, excess_over=self.excess_over
        )

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, weight_floor={self.weight_floor}, excess_over={self.excess_over}"


class MixtureCVaR(_TailMeasure):
    """The exact CVaR of the mixture, :func:`mixture_cvar`."""

    def forward(self, loc, scale, weight, alpha=None):
        return mixture_cvar(loc, scale, weight, self._alpha(alpha))


class CVaRBound(_TailMeasure):
    """The Rockafellar-Uryasev bound of the mixture's CVaR at a threshold d, :func:`cvar_bound`."""

    def __init__(self, alpha: float, threshold: float) -> None:
        super().__init__(alpha)
        self.threshold = check_nonnegative_number(threshold, "threshold")

    def forward(self, loc, scale, weight, alpha=None):
        return cvar_bound(loc, scale, weight, self._alpha(alpha), self.threshold)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, threshold={self.threshold}"


class QuantileCVaR(_TailMeasure):
    """The exact CVaR of equal-weight points, :func:`quantile_cvar`: for a quantile critic (its mixture's scales are
    zero and its weights equal, and only the points are read)."""

    def forward(self, loc, scale, weight, alpha=None):
        if alpha is not None:
            raise ValueError("QuantileCVaR reads one tail level, its own alpha; a per-sample alpha is not supported.")
        return quantile_cvar(loc, self.alpha)


class MonteCarloCVaR(_TailMeasure):
    """The Monte-Carlo CVaR of the paper's Appendix E.1, :func:`monte_carlo_cvar`."""

    def __init__(self, alpha: float, num_samples: int = 5000) -> None:
        super().__init__(alpha)
        check_positive_int(num_samples, "num_samples")
        self.num_samples = num_samples

    def forward(self, loc, scale, weight, alpha=None):
        return monte_carlo_cvar(loc, scale, weight, self._alpha(alpha), num_samples=self.num_samples)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, num_samples={self.num_samples}"


class UpperConfidenceBound(RiskMeasure):
    """``mean + k * std`` of the cost distribution (CAL).

    For an ensemble of E point estimates (K = E equal-weight components of scale 0) with ``correction=1`` this is
    CAL's ``mean_E + k * std_E`` with Bessel's correction, as ``torch.std_mean`` in the official code. With
    ``correction=0`` it is the mean plus k standard deviations of the mixture.
    """

    def __init__(self, k: float = 0.5, correction: int = 1) -> None:
        super().__init__()
        if not k >= 0:
            raise ValueError(f"k must be >= 0; got {k}.")
        if correction not in (0, 1):
            raise ValueError(f"correction must be 0 or 1; got {correction!r}.")
        self.k = float(k)
        self.correction = correction

    def forward(self, loc, scale, weight, alpha=None):
        self._alpha(alpha)
        mean, variance = mixture_moments(loc, scale, weight)
        num_components = loc.shape[-1]
        if self.correction and num_components > 1:
            spread = (weight * (loc - mean.unsqueeze(-1)).square()).sum(-1)
            variance = variance + spread / (num_components - 1)
        return mean + self.k * variance.sqrt()

    def extra_repr(self) -> str:
        return f"k={self.k}, correction={self.correction}"


class _TwoMeasures(RiskMeasure):
    """A measure made of two (named by ``_names``): it has a tail level where either has, and passes a per-sample
    level to each measure that has one."""

    _names: tuple[str, str]

    def __init__(self, *measures: RiskMeasure) -> None:
        super().__init__()
        for name, measure in zip(self._names, measures, strict=True):
            if not isinstance(measure, RiskMeasure):
                raise ValueError(f"{name} must be a RiskMeasure; got {type(measure).__name__}.")
            setattr(self, name, measure)
        self.uses_alpha = any(measure.uses_alpha for measure in measures)

    @property
    def alpha(self) -> float | None:
        return next((level for name in self._names if (level := getattr(getattr(self, name), "alpha", None))), None)

    def _read(self, measure: RiskMeasure, loc, scale, weight, alpha) -> Tensor:
        return measure(loc, scale, weight, alpha if measure.uses_alpha else None)


class MaxRisk(_TwoMeasures):
    """The larger of two measures, e.g. ``MaxRisk(SCVaR(0.1), MixtureCVaR(0.1))``, which is at least both the
    SCVaR and the exact mixture CVaR (docs/paper_errata.md §2)."""

    _names = ("first", "second")

    def __init__(self, first: RiskMeasure, second: RiskMeasure) -> None:
        super().__init__(first, second)

    def forward(self, loc, scale, weight, alpha=None):
        return torch.maximum(
            self._read(self.first, loc, scale, weight, alpha), self._read(self.second, loc, scale, weight, alpha)
        )


class SteeredRisk(_TwoMeasures):
    """The value of one measure with the gradient of another: ``direction + (value - direction).detach()``.

    What the constraint and its dual read is ``value`` (e.g. :class:`SCVaR`); where the actor steps is set by
    ``direction`` (e.g. :class:`MixtureCVaR`). SCVaR is a functional of single components, which a mixture fit does
    not identify: EM moves, splits and merges components at almost the same likelihood, so between two close actions
    their shapes differ by fit noise, and SCVaR ignores the weights that carry how likely the catastrophe is (paper
    Thm. 3). Where the catastrophe is reachable from every action and only its probability depends on the action,
    SCVaR's slope in the action is that noise (docs/losses.md, "Why the actor ignored a capped multiplier"). A
    functional of the whole mixture, such as its exact CVaR, is identified and sees the weights.

    Without autograd (the dual's and the diagnostics' reads) only ``value`` is computed.

    Examples:
        >>> import torch
        >>> from torchrl_scvar import MixtureCVaR, SCVaR, SteeredRisk
        >>> loc, scale = torch.tensor([[0.0, 5.0]]), torch.tensor([[1.0, 0.5]])
        >>> weight = torch.tensor([[0.9, 0.1]], requires_grad=True)
        >>> risk = SteeredRisk(SCVaR(0.1), MixtureCVaR(0.1))(loc, scale, weight)
        >>> risk  # SCVaR's value
        tensor([5.8775], grad_fn=<AddBackward0>)
        >>> risk.sum().backward()
        >>> weight.grad[0, 1] > 0  # the mixture CVaR's gradient: a heavier crash component is riskier
        tensor(True)
    """

    _names = ("value", "direction")

    def __init__(self, value: RiskMeasure, direction: RiskMeasure) -> None:
        super().__init__(value, direction)

    def forward(self, loc, scale, weight, alpha=None):
        value = self._read(self.value, loc, scale, weight, alpha)
        if not (torch.is_grad_enabled() and any(t.requires_grad for t in (loc, scale, weight))):
            return value
        direction = self._read(self.direction, loc, scale, weight, alpha)
        return direction + (value - direction).detach()
