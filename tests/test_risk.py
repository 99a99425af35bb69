import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, optimize, stats

from torchrl_scvar import (
    CVaRBound,
    Expectation,
    GaussianCVaR,
    MaxRisk,
    MixtureCVaR,
    MonteCarloCVaR,
    SCVaR,
    SteeredRisk,
    UpperConfidenceBound,
    cvar_bound,
    discounted_threshold,
    gaussian_cvar,
    gaussian_cvar_factor,
    mixture_cvar,
    mixture_excess,
    mixture_var,
    monte_carlo_cvar,
    scvar,
)

f64 = torch.float64


def mixture(loc, scale, weight, dtype=f64):
    return tuple(torch.tensor(v, dtype=dtype) for v in (loc, scale, weight))


# --- independent references: scipy root-finding for the VaR, numerical integration for the tail ---------------


def reference_var(loc, scale, weight, alpha):
    loc, scale, weight = map(np.asarray, (loc, scale, weight))

    def excess(x):
        return float(np.sum(weight * stats.norm.cdf(x, loc, scale))) - (1 - alpha)

    low, high = float(np.min(loc - 60 * scale)), float(np.max(loc + 60 * scale))
    return optimize.brentq(excess, low, high, xtol=1e-14, rtol=1e-15, maxiter=500)


def reference_excess(loc, scale, weight, point):
    """``E[(X - point)_+]`` of a Gaussian mixture by numerical integration, each component in its own units."""
    total = 0.0
    for mu, sigma, w in zip(loc, scale, weight, strict=True):
        z = max((point - mu) / sigma, -40.0)
        if z >= 40:
            continue
        part, _ = integrate.quad(
            lambda u, mu=mu, sigma=sigma: (mu + sigma * u - point) * stats.norm.pdf(u),
            z,
            40.0,
            points=[0.0] if z < 0 else None,
            epsabs=1e-13,
            epsrel=1e-12,
            limit=200,
        )
        total += w * part
    return total


def reference_cvar(loc, scale, weight, alpha):
    """The Rockafellar-Uryasev form at scipy's VaR: ``VaR + E[(X - VaR)_+] / alpha``."""
    if alpha == 1:
        return float(np.sum(np.asarray(weight) * np.asarray(loc)))
    value_at_risk = reference_var(loc, scale, weight, alpha)
    return value_at_risk + reference_excess(loc, scale, weight, value_at_risk) / alpha


# --- Gaussian CVaR -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha, factor", [(0.1, 1.754983), (0.5, 0.797885), (0.9, 0.194998), (1.0, 0.0)])
def test_gaussian_cvar_factor_matches_errata_table(alpha, factor):
    assert gaussian_cvar_factor(alpha).item() == pytest.approx(factor, abs=1e-6)


@pytest.mark.parametrize("alpha", [0.01, 0.1, 0.5, 0.9, 1.0])
def test_gaussian_cvar_matches_numerical_tail_mean(alpha):
    loc, scale = torch.tensor([-3.0, 0.5, 12.0], dtype=f64), torch.tensor([0.2, 1.0, 7.5], dtype=f64)
    expected = [reference_cvar([m], [s], [1.0], alpha) for m, s in zip(loc.tolist(), scale.tolist(), strict=True)]
    torch.testing.assert_close(
        gaussian_cvar(loc, scale, alpha), torch.tensor(expected, dtype=f64), rtol=1e-9, atol=1e-9
    )


def test_gaussian_cvar_takes_a_per_sample_alpha_with_gradient():
    alpha = torch.tensor([0.1, 0.5], dtype=f64, requires_grad=True)
    value = gaussian_cvar(torch.zeros(2, dtype=f64), torch.ones(2, dtype=f64), alpha)
    value.sum().backward()
    torch.testing.assert_close(value.detach(), torch.tensor([1.754983, 0.797885], dtype=f64), atol=1e-6, rtol=0)
    # A deeper tail is riskier: CVaR falls as alpha grows.
    assert (alpha.grad < 0).all()


# --- SCVaR ---------------------------------------------------------------------------------------------------


def test_scvar_errata_counterexample_is_below_the_mixture_cvar():
    loc, scale, weight = mixture([-10.0, 6.0], [9.0, 0.2], [0.9, 0.1])
    torch.testing.assert_close(
        gaussian_cvar(loc, scale, 0.1), torch.tensor([5.7948, 6.3510], dtype=f64), atol=1e-4, rtol=0
    )
    assert scvar(loc, scale, weight, 0.1).item() == pytest.approx(6.3510, abs=1e-4)
    assert mixture_cvar(loc, scale, weight, 0.1).item() == pytest.approx(7.2961, abs=1e-4)


def test_scvar_gives_no_gradient_to_weights_and_only_the_argmax_gets_gradient():
    loc, scale, weight = (
        t.clone().requires_grad_() for t in mixture([0.0, 3.0, 1.0], [1.0, 0.5, 2.0], [0.2, 0.3, 0.5])
    )
    scvar(loc, scale, weight, 0.1).backward()
    assert weight.grad is None or torch.all(weight.grad == 0)
    factor = gaussian_cvar_factor(0.1).item()
    # Component CVaRs: 1.755, 3.877, 4.510 -> the third wins.
    torch.testing.assert_close(loc.grad, torch.tensor([0.0, 0.0, 1.0], dtype=f64))
    torch.testing.assert_close(scale.grad, torch.tensor([0.0, 0.0, factor], dtype=f64))


def test_scvar_weight_floor_leaves_light_components_out_and_falls_back_to_the_heaviest():
    loc, scale, weight = mixture([[0.0, 50.0], [0.0, 50.0]], [[1.0, 1.0], [1.0, 1.0]], [[0.99, 0.01], [0.4, 0.6]])
    assert scvar(loc, scale, weight, 0.5).tolist() == pytest.approx([50.797885, 50.797885], abs=1e-5)
    assert scvar(loc, scale, weight, 0.5, weight_floor=0.05).tolist() == pytest.approx([0.797885, 50.797885], abs=1e-5)
    # Every weight below the floor: the heaviest component decides.
    assert scvar(loc, scale, weight, 0.5, weight_floor=0.999).tolist() == pytest.approx([0.797885, 50.797885], abs=1e-5)


def test_scvar_excess_adds_the_weighted_excess_of_the_kept_components_and_keeps_the_feasible_set():
    # Component CVaRs at alpha 0.1: 1.755, 3.877, 4.510 (weights 0.2, 0.3, 0.5).
    loc, scale, weight = (
        t.clone().requires_grad_() for t in mixture([0.0, 3.0, 1.0], [1.0, 0.5, 2.0], [0.2, 0.3, 0.5])
    )
    cvar = gaussian_cvar(loc, scale, 0.1).detach()
    risk = scvar(loc, scale, weight, 0.1, excess_over=3.0)
    expected = cvar.max() + 0.3 * (cvar[1] - 3.0) + 0.5 * (cvar[2] - 3.0)
    assert risk.item() == pytest.approx(expected.item(), rel=1e-12)
    risk.backward()
    # The weights get the excess of their own component; a component below d gets nothing.
    torch.testing.assert_close(weight.grad, torch.stack([cvar[0] * 0, cvar[1] - 3.0, cvar[2] - 3.0]))
    # Above every component CVaR the term is 0: SCVaR itself, so Risk <= d holds for the same mixtures.
    assert scvar(loc, scale, weight, 0.1, excess_over=5.0).item() == scvar(loc, scale, weight, 0.1).item()
    # A component left out by the floor adds no excess either.
    light = mixture([0.0, 50.0], [1.0, 1.0], [0.99, 0.01])
    assert scvar(*light, 0.5, weight_floor=0.05, excess_over=0.0).item() == pytest.approx(0.797885 * 1.99, abs=1e-5)
    with pytest.raises(ValueError, match="excess_over"):
        scvar(*light, 0.5, excess_over=-1.0)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(0, 5), min_size=3, max_size=3),
    st.lists(st.floats(0.01, 2), min_size=3, max_size=3),
    st.lists(st.floats(0.01, 1), min_size=3, max_size=3),
    st.floats(0, 8),
)
def test_scvar_with_excess_exceeds_d_exactly_where_scvar_does(locs, scales, raw_weights, threshold):
    weights = [w / sum(raw_weights) for w in raw_weights]
    loc, scale, weight = mixture(locs, scales, weights)
    plain = scvar(loc, scale, weight, 0.2).item()
    graded = scvar(loc, scale, weight, 0.2, excess_over=threshold).item()
    assert graded >= plain
    assert (graded <= threshold) == (plain <= threshold)


# --- exact mixture VaR / CVaR -------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha, mixture_value, stock_value", [(0.05, 46.795, 51.254), (0.95, 9.831, 12.171)])
def test_portfolio_example_values_of_errata_3(alpha, mixture_value, stock_value):
    loc, scale, weight = mixture([10.0, 5.0], [20.0, 5.0], [0.6, 0.4])
    assert mixture_cvar(loc, scale, weight, alpha).item() == pytest.approx(mixture_value, abs=1e-3)
    assert gaussian_cvar(loc, scale, alpha)[0].item() == pytest.approx(stock_value, abs=1e-3)


mixtures = st.integers(1, 5).flatmap(
    lambda k: st.tuples(
        st.lists(st.floats(-100, 100), min_size=k, max_size=k),
        # From nearly degenerate (1e-5) to heavy, wide components (1e3) in one mixture.
        st.lists(st.floats(-5, 3).map(lambda e: 10.0**e), min_size=k, max_size=k),
        st.lists(st.floats(-6, 0).map(lambda e: 10.0**e), min_size=k, max_size=k),
    )
)


@settings(max_examples=150, deadline=None)
@given(parameters=mixtures, alpha=st.one_of(st.floats(0.001, 1.0), st.sampled_from([0.1, 0.5, 0.9, 1.0])))
def test_mixture_var_and_cvar_match_scipy_references(parameters, alpha):
    loc, scale, raw_weight = parameters
    weight = list(np.asarray(raw_weight) / np.sum(raw_weight))
    tensors = mixture(loc, scale, weight)
    spread = max(max(np.abs(loc)), max(scale))
    expected_cvar = reference_cvar(loc, scale, weight, alpha)
    assert mixture_cvar(*tensors, alpha).item() == pytest.approx(expected_cvar, rel=1e-4, abs=1e-4 * spread)
    if alpha < 1:
        expected_var = reference_var(loc, scale, weight, alpha)
        assert mixture_var(*tensors, alpha).item() == pytest.approx(expected_var, rel=1e-4, abs=1e-4 * spread)


def test_mixture_cvar_in_float32_keeps_1e_4_relative_accuracy():
    generator = torch.Generator().manual_seed(1)
    loc = torch.randn(200, 4, generator=generator) * 20
    scale = torch.rand(200, 4, generator=generator) * 5 + 1e-3
    weight = torch.softmax(torch.randn(200, 4, generator=generator) * 2, -1)
    for alpha in (0.05, 0.5):
        value32 = mixture_cvar(loc, scale, weight, alpha)
        value64 = mixture_cvar(loc.double(), scale.double(), weight.double(), alpha)
        torch.testing.assert_close(value32.double(), value64, rtol=1e-4, atol=1e-4)


def test_mixture_var_at_alpha_one_is_minus_infinity_and_cvar_the_mean():
    loc, scale, weight = mixture([1.0, 3.0], [1.0, 2.0], [0.25, 0.75])
    assert mixture_var(loc, scale, weight, 1.0).item() == -math.inf
    assert mixture_cvar(loc, scale, weight, 1.0).item() == pytest.approx(2.5, abs=1e-12)


def test_mixture_cvar_agrees_with_a_large_monte_carlo_estimate():
    loc, scale, weight = mixture([0.0, 4.0, 20.0], [1.0, 0.3, 5.0], [0.85, 0.1, 0.05])
    generator = torch.Generator().manual_seed(3)
    for alpha in (0.02, 0.1, 0.5):
        estimate = monte_carlo_cvar(loc, scale, weight, alpha, num_samples=2_000_000, generator=generator)
        exact = mixture_cvar(loc, scale, weight, alpha)
        # About five standard errors of the 2M-sample estimate (0.022 at alpha = 0.1, measured over 20 seeds).
        assert estimate.item() == pytest.approx(exact.item(), rel=1e-2)


def test_mixture_var_and_cvar_gradients_match_finite_differences():
    loc, scale, weight = (
        t.clone().requires_grad_() for t in mixture([[0.0, 3.0, -2.0]], [[1.0, 0.4, 2.5]], [[0.5, 0.3, 0.2]])
    )
    alpha = torch.tensor([0.15], dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda *p: mixture_cvar(*p), (loc, scale, weight, alpha))
    assert torch.autograd.gradcheck(lambda *p: mixture_var(*p), (loc, scale, weight, alpha))


def test_mixture_cvar_gradient_of_the_tail_component():
    # Far-apart components: the 10% tail is the upper component's whole mass, so the CVaR is its mean.
    loc, scale, weight = (t.clone().requires_grad_() for t in mixture([0.0, 100.0], [1.0, 1.0], [0.9, 0.1]))
    value = mixture_cvar(loc, scale, weight, 0.1)
    value.backward()
    assert value.item() == pytest.approx(100.0, abs=1e-6)
    torch.testing.assert_close(loc.grad, torch.tensor([0.0, 1.0], dtype=f64), atol=1e-6, rtol=0)


# --- Monte-Carlo CVaR ----------------------------------------------------------------------------------------


def test_monte_carlo_cvar_is_the_mean_of_the_top_alpha_fraction():
    loc, scale, weight = mixture([[0.0, 6.0]], [[1.0, 0.5]], [[0.7, 0.3]])
    estimate = monte_carlo_cvar(loc, scale, weight, 0.1, num_samples=5000, generator=torch.Generator().manual_seed(0))
    assert estimate.shape == (1,)
    assert estimate.item() == pytest.approx(mixture_cvar(loc, scale, weight, 0.1).item(), rel=0.02)
    loc.requires_grad_()
    monte_carlo_cvar(loc, scale, weight, 0.1, num_samples=5000).sum().backward()
    # All of the top 10% come from the upper component.
    torch.testing.assert_close(loc.grad, torch.tensor([[0.0, 1.0]], dtype=f64))


# --- discounted threshold ------------------------------------------------------------------------------------


@pytest.mark.parametrize("cost_limit, horizon, expected", [(10, 1000, 1.0), (25, 1000, 2.5), (25, 500, 4.967)])
def test_discounted_threshold_values_of_errata_5(cost_limit, horizon, expected):
    assert discounted_threshold(cost_limit, 0.99, horizon) == pytest.approx(expected, abs=1e-3)


def test_discounted_threshold_without_discount_is_the_per_step_limit():
    assert discounted_threshold(25, 1.0, 500) == 0.05


# --- risk-measure modules ------------------------------------------------------------------------------------


def batch_of_mixtures(batch=6, components=3):
    generator = torch.Generator().manual_seed(5)
    loc = torch.randn(batch, components, generator=generator, dtype=f64) * 3
    scale = torch.rand(batch, components, generator=generator, dtype=f64) + 0.1
    weight = torch.softmax(torch.randn(batch, components, generator=generator, dtype=f64), -1)
    return loc, scale, weight


def test_expectation_is_the_mixture_mean():
    loc, scale, weight = batch_of_mixtures()
    torch.testing.assert_close(Expectation()(loc, scale, weight), (loc * weight).sum(-1))


def test_gaussian_cvar_module_uses_the_moment_matched_gaussian():
    loc, scale, weight = batch_of_mixtures()
    mean = (weight * loc).sum(-1)
    std = ((weight * (scale**2 + loc**2)).sum(-1) - mean**2).sqrt()
    torch.testing.assert_close(GaussianCVaR(0.1)(loc, scale, weight), mean + 1.754983 * std, atol=1e-5, rtol=0)
    single = GaussianCVaR(0.3)(loc[:, :1], scale[:, :1], torch.ones_like(weight[:, :1]))
    torch.testing.assert_close(single, gaussian_cvar(loc[:, 0], scale[:, 0], 0.3))


def test_tail_modules_match_their_functions_and_take_a_per_sample_alpha():
    loc, scale, weight = batch_of_mixtures()
    alpha = torch.linspace(0.05, 0.95, 6, dtype=f64)
    torch.testing.assert_close(SCVaR(0.2)(loc, scale, weight), scvar(loc, scale, weight, 0.2))
    torch.testing.assert_close(MixtureCVaR(0.2)(loc, scale, weight), mixture_cvar(loc, scale, weight, 0.2))
    per_sample = SCVaR(0.2)(loc, scale, weight, alpha=alpha)
    expected = torch.stack([scvar(loc[i], scale[i], weight[i], alpha[i].item()) for i in range(6)])
    torch.testing.assert_close(per_sample, expected)
    torch.testing.assert_close(
        MixtureCVaR(0.2)(loc, scale, weight, alpha=alpha.unsqueeze(-1)),
        torch.stack([mixture_cvar(loc[i], scale[i], weight[i], alpha[i].item()) for i in range(6)]),
    )
    with pytest.raises(ValueError, match="alpha"):
        Expectation()(loc, scale, weight, alpha=alpha)


def test_monte_carlo_module_is_close_to_the_exact_cvar():
    loc, scale, weight = batch_of_mixtures()
    estimate = MonteCarloCVaR(0.25, num_samples=200_000)(loc, scale, weight)
    torch.testing.assert_close(estimate, mixture_cvar(loc, scale, weight, 0.25), rtol=0.01, atol=0.01)


def test_upper_confidence_bound_of_an_ensemble_is_cal_mean_plus_k_std():
    members = torch.randn(8, 4, dtype=f64)
    points = (members, torch.zeros_like(members), torch.full_like(members, 0.25))
    std, mean = torch.std_mean(members, dim=-1)
    torch.testing.assert_close(UpperConfidenceBound(k=0.5)(*points), mean + 0.5 * std)
    loc, scale, weight = batch_of_mixtures()
    mean = (weight * loc).sum(-1)
    variance = (weight * (scale**2 + loc**2)).sum(-1) - mean**2
    torch.testing.assert_close(
        UpperConfidenceBound(k=2.0, correction=0)(loc, scale, weight), mean + 2 * variance.sqrt()
    )


def test_max_risk_is_at_least_scvar_and_the_mixture_cvar():
    loc, scale, weight = mixture([[-10.0, 6.0], [0.0, 1.0]], [[9.0, 0.2], [1.0, 3.0]], [[0.9, 0.1], [0.5, 0.5]])
    measure = MaxRisk(SCVaR(0.1), MixtureCVaR(0.1))
    value = measure(loc, scale, weight)
    torch.testing.assert_close(
        value, torch.maximum(scvar(loc, scale, weight, 0.1), mixture_cvar(loc, scale, weight, 0.1))
    )
    assert value[0].item() == pytest.approx(7.2961, abs=1e-4)  # the counterexample: the mixture CVaR wins
    assert measure.uses_alpha and measure.alpha == 0.1


@settings(max_examples=100, deadline=None)
@given(parameters=mixtures, alpha=st.floats(0.01, 1.0), threshold=st.floats(0.0, 10.0))
def test_cvar_bound_is_the_rockafellar_uryasev_function_at_d_and_bounds_the_mixture_cvar(parameters, alpha, threshold):
    loc, scale, raw_weight = parameters
    weight = list(np.asarray(raw_weight) / np.sum(raw_weight))
    tensors = mixture(loc, scale, weight)
    spread = max(max(np.abs(loc)), max(scale), threshold)
    expected = threshold + reference_excess(loc, scale, weight, threshold) / alpha
    assert cvar_bound(*tensors, alpha, threshold).item() == pytest.approx(expected, rel=1e-6, abs=1e-9 * spread)
    # CVaR is the minimum of the Rockafellar-Uryasev function over the point; the root-finder's tolerance on the VaR
    # moves it at second order only.
    assert cvar_bound(*tensors, alpha, threshold).item() >= mixture_cvar(*tensors, alpha).item() - 1e-6 * spread


def test_cvar_bound_equals_the_mixture_cvar_at_its_var_and_d_only_without_mass_above_d():
    tensors = mixture([0.0, 5.0], [1.0, 0.5], [0.9, 0.1])
    value_at_risk = mixture_var(*tensors, 0.1).item()
    torch.testing.assert_close(cvar_bound(*tensors, 0.1, value_at_risk), mixture_cvar(*tensors, 0.1))
    below = mixture([0.5, 0.7], [0.01, 0.02], [0.5, 0.5])
    assert cvar_bound(*below, 0.1, 1.0).item() == pytest.approx(1.0, abs=1e-12)
    # A crash mode of weight w at C > d adds w (C - d) / alpha, however the rest is spread.
    crash = mixture([0.5, 0.7, 4.0], [0.01, 0.02, 1e-4], [0.45, 0.45, 0.1])
    assert cvar_bound(*crash, 0.1, 1.0).item() == pytest.approx(1.0 + 0.1 * 3.0 / 0.1, rel=1e-9)
    assert CVaRBound(0.1, 1.0)(*crash).item() == cvar_bound(*crash, 0.1, 1.0).item()


def test_mixture_excess_takes_a_point_per_mixture():
    loc, scale, weight = mixture([[0.0, 5.0], [1.0, 2.0]], [[1.0, 0.5], [0.3, 0.3]], [[0.9, 0.1], [0.5, 0.5]])
    points = torch.tensor([1.0, 1.5], dtype=f64)
    expected = [
        reference_excess(loc[i].tolist(), scale[i].tolist(), weight[i].tolist(), float(points[i])) for i in (0, 1)
    ]
    torch.testing.assert_close(mixture_excess(loc, scale, weight, points), torch.tensor(expected, dtype=f64))


def _crash_landscape(action):
    """Mixtures ``[*batch, 2]`` at actions ``action`` ``[*batch]`` of a one-state task where every action reaches the
    crash and only its probability grows with the action: the crash component's weight rises with it, while its
    shape drifts the other way by fit noise (the drift measured on a spread-toy critic, docs/losses.md)."""
    speed = (1 + action) / 2
    crash_weight = 0.02 + 0.03 * speed
    loc = torch.stack([torch.full_like(speed, 1.9), 5.2 - 0.15 * speed], -1)
    scale = torch.stack([torch.full_like(speed, 1.7), torch.full_like(speed, 0.2)], -1)
    return loc, scale, torch.stack([1 - crash_weight, crash_weight], -1)


def test_steered_risk_has_the_value_of_one_measure_and_the_gradient_of_the_other():
    action = torch.linspace(-0.9, 0.9, 7, dtype=f64, requires_grad=True)
    loc, scale, weight = _crash_landscape(action)
    steered = SteeredRisk(SCVaR(0.1), MixtureCVaR(0.1))
    value = steered(loc, scale, weight)
    # direction + (value - direction) rounds to value within one float64 ulp of the operands.
    torch.testing.assert_close(value, scvar(loc, scale, weight, 0.1))
    (slope,) = torch.autograd.grad(value.sum(), action)
    (scvar_slope,) = torch.autograd.grad(scvar(*_crash_landscape(action), 0.1).sum(), action)
    (mixture_slope,) = torch.autograd.grad(mixture_cvar(*_crash_landscape(action), 0.1).sum(), action)
    torch.testing.assert_close(slope, mixture_slope)
    # SCVaR ignores the weights and follows the drifting shape: it calls the faster action the safer one.
    assert (scvar_slope < 0).all() and (slope > 0).all()
    assert steered.uses_alpha and steered.alpha == 0.1


def test_the_cvar_bound_steers_toward_less_crash_weight_where_scvar_follows_the_drift():
    action = torch.linspace(-0.9, 0.9, 7, dtype=f64, requires_grad=True)
    steered = SteeredRisk(SCVaR(0.1, excess_over=2.85), CVaRBound(0.1, 2.85))
    (slope,) = torch.autograd.grad(steered(*_crash_landscape(action)).sum(), action)
    (scvar_slope,) = torch.autograd.grad(scvar(*_crash_landscape(action), 0.1).sum(), action)
    assert (scvar_slope < 0).all() and (slope > 0).all()


def test_steered_risk_reads_only_its_value_without_autograd():
    class Counting(MixtureCVaR):
        calls = 0

        def forward(self, loc, scale, weight, alpha=None):
            Counting.calls += 1
            return super().forward(loc, scale, weight, alpha)

    steered = SteeredRisk(SCVaR(0.1), Counting(0.1))
    loc, scale, weight = _crash_landscape(torch.zeros(3, dtype=f64))
    with torch.no_grad():
        steered(loc, scale, weight)
    assert Counting.calls == 0
    steered(loc.requires_grad_(), scale, weight)
    assert Counting.calls == 1


def test_steered_risk_passes_a_per_sample_level_to_the_measures_with_one():
    loc, scale, weight = _crash_landscape(torch.zeros(3, dtype=f64, requires_grad=True))
    level = torch.tensor([0.1, 0.2, 0.5], dtype=f64)
    torch.testing.assert_close(
        SteeredRisk(Expectation(), MixtureCVaR(0.1))(loc, scale, weight, level), Expectation()(loc, scale, weight)
    )
    with pytest.raises(ValueError, match="direction must be a RiskMeasure"):
        SteeredRisk(SCVaR(0.1), "mixture_cvar")


# --- bad input -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan")])
def test_alpha_outside_the_unit_interval_is_rejected(alpha):
    loc, scale, weight = mixture([0.0], [1.0], [1.0])
    for call in (
        lambda: gaussian_cvar(loc, scale, alpha),
        lambda: scvar(loc, scale, weight, alpha),
        lambda: mixture_cvar(loc, scale, weight, alpha),
        lambda: mixture_var(loc, scale, weight, alpha),
        lambda: monte_carlo_cvar(loc, scale, weight, alpha),
        lambda: SCVaR(alpha),
    ):
        with pytest.raises(ValueError, match=r"alpha must .*\(0, 1\]"):
            call()
    with pytest.raises(ValueError, match="alpha"):
        gaussian_cvar(loc, scale, torch.tensor([alpha], dtype=f64))


def test_bad_mixtures_are_rejected_with_the_argument_named():
    good = mixture([[0.0, 1.0]], [[1.0, 1.0]], [[0.5, 0.5]])
    with pytest.raises(ValueError, match="scale must be finite and >= 0"):
        mixture_cvar(good[0], -good[1], good[2], 0.1)
    with pytest.raises(ValueError, match="weight must sum to 1"):
        scvar(good[0], good[1], good[2] * 0.5, 0.1)
    with pytest.raises(ValueError, match="weight must be finite and >= 0"):
        scvar(good[0], good[1], torch.tensor([[1.5, -0.5]], dtype=f64), 0.1)
    with pytest.raises(ValueError, match="same shape"):
        mixture_cvar(good[0], good[1][..., :1], good[2], 0.1)
    with pytest.raises(ValueError, match="loc must be finite"):
        scvar(torch.tensor([[float("nan"), 0.0]], dtype=f64), good[1], good[2], 0.1)
    with pytest.raises(ValueError, match="alpha must be a number or a tensor of shape"):
        scvar(*good, torch.full((3,), 0.1, dtype=f64))


@pytest.mark.parametrize(
    "arguments, match",
    [
        ((-1, 0.99, 1000), "cost_limit"),
        ((10, 0.0, 1000), "gamma"),
        ((10, 0.99, 0), "horizon"),
        ((10, 0.99, 2.5), "horizon"),
    ],
)
def test_discounted_threshold_rejects_impossible_numbers(arguments, match):
    with pytest.raises(ValueError, match=match):
        discounted_threshold(*arguments)


def test_risk_module_arguments_are_checked():
    with pytest.raises(ValueError, match="k must be >= 0"):
        UpperConfidenceBound(k=-1)
    with pytest.raises(ValueError, match="weight_floor"):
        SCVaR(0.1, weight_floor=1.0)
    with pytest.raises(ValueError, match="first must be a RiskMeasure"):
        MaxRisk(0.1, SCVaR(0.1))
    with pytest.raises(ValueError, match="threshold must be a number >= 0"):
        CVaRBound(0.1, -1.0)


@pytest.mark.parametrize("size, alpha", [(25, 0.25), (20, 0.25), (7, 0.1), (10, 1.0), (4, 0.5)])
def test_the_quantile_cvar_is_the_exact_cvar_of_equal_weight_points(size, alpha):
    from torchrl_scvar.risk import quantile_cvar

    torch.manual_seed(size)
    points = torch.randn(6, size, dtype=torch.float64)
    # The upper alpha share of the mass: the largest points whole, the next one for the fraction left.
    ordered = points.sort(-1, descending=True).values
    mass = torch.full((size,), 1.0 / size, dtype=torch.float64)
    taken = (alpha - (mass.cumsum(0) - mass)).clamp(0.0, 1.0 / size)
    expected = (ordered * taken).sum(-1) / alpha
    torch.testing.assert_close(quantile_cvar(points, alpha), expected)
    zero, equal = torch.zeros_like(points), torch.full_like(points, 1.0 / size)
    torch.testing.assert_close(
        quantile_cvar(points, alpha), mixture_cvar(points, zero, equal, alpha), atol=1e-6, rtol=0
    )
