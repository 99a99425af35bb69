import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from torchrl_scvar import (
    component_counts,
    em_step,
    mixture_cdf,
    mixture_from_statistics,
    mixture_log_prob,
    mixture_moments,
    mixture_quantile,
    mixture_statistics,
    sample_mixture,
    wasserstein1_between,
    wasserstein1_to_samples,
)
from torchrl_scvar.mixture.density import solve_quantile

f64 = torch.float64


def as_tensors(*values, dtype=f64):
    return tuple(torch.tensor(v, dtype=dtype) for v in values)


# --- the sampling operator ------------------------------------------------------------------------------------


def test_component_counts_floor_then_remainder_to_the_heaviest():
    weight = torch.tensor([[0.33, 0.33, 0.34], [0.25, 0.25, 0.5], [0.1, 0.45, 0.45]])
    # 10 * w floors to (3, 3, 3), (2, 2, 5), (1, 4, 4); the leftovers go to the largest weights (ties: lower index).
    assert component_counts(weight, 10).tolist() == [[3, 3, 4], [2, 2, 6], [1, 5, 4]]


@settings(max_examples=100, deadline=None)
@given(raw=st.lists(st.floats(1e-6, 1.0), min_size=1, max_size=8), total=st.integers(0, 1000))
def test_component_counts_properties(raw, total):
    weight = torch.tensor(raw, dtype=f64) / sum(raw)
    counts = component_counts(weight, total)
    floors = torch.floor(weight * total).long()
    assert counts.sum().item() == total
    extra = counts - floors
    assert ((extra == 0) | (extra == 1)).all()
    if extra.any() and not extra.all():
        assert weight[extra == 1].min() >= weight[extra == 0].max()


def separated_mixture():
    # Tiny scales and far-apart means: each sample's component is read off its value.
    return as_tensors(
        [[0.0, 100.0, 200.0], [0.0, 100.0, 200.0]], [[1e-3] * 3] * 2, [[0.2, 0.5, 0.3], [0.61, 0.0, 0.39]]
    )


@pytest.mark.parametrize("method", ["allocate", "stratified"])
def test_allocated_samples_follow_the_counts_in_component_order(method):
    loc, scale, weight = separated_mixture()
    samples = sample_mixture(loc, scale, weight, 37, method=method)
    assert samples.shape == (2, 37)
    component = torch.round(samples / 100).long()
    counts = torch.stack([(component == k).sum(-1) for k in range(3)], -1)
    assert counts.tolist() == component_counts(weight, 37).tolist()
    assert (component.diff(dim=-1) >= 0).all()


@pytest.mark.parametrize("method", ["allocate", "stratified", "iid"])
def test_samples_have_the_component_distributions(method):
    loc, scale, weight = as_tensors([[-1.0, 2.0]], [[0.5, 1.5]], [[0.3, 0.7]])
    samples = sample_mixture(loc, scale, weight, 20000, generator=torch.Generator().manual_seed(0), method=method)[0]
    cdf = lambda x: 0.3 * stats.norm.cdf(x, -1.0, 0.5) + 0.7 * stats.norm.cdf(x, 2.0, 1.5)  # noqa: E731
    assert stats.kstest(samples.numpy(), cdf).pvalue > 1e-3
    if method != "iid":
        low = samples[:6000].numpy()
        assert stats.kstest(low, stats.norm(-1.0, 0.5).cdf).pvalue > 1e-3


def test_stratified_samples_put_one_uniform_in_each_slice():
    loc, scale, weight = as_tensors([[0.0, 50.0]], [[1.0, 2.0]], [[0.4, 0.6]])
    samples = sample_mixture(loc, scale, weight, 50, method="stratified")[0]
    first = stats.norm.cdf(samples[:20].numpy(), 0.0, 1.0)
    second = stats.norm.cdf(samples[20:].numpy(), 50.0, 2.0)
    for levels in (first, second):
        n = len(levels)
        assert np.array_equal(np.floor(levels * n), np.arange(n))


def test_stratified_sampling_lowers_the_variance_of_mixture_estimates():
    loc, scale, weight = as_tensors([[0.0, 5.0]], [[1.0, 2.0]], [[0.5, 0.5]])
    generator = torch.Generator().manual_seed(0)
    spread = {}
    for method in ("allocate", "stratified"):
        means = torch.stack([sample_mixture(loc, scale, weight, 100, generator, method).mean() for _ in range(300)])
        spread[method] = means.std().item()
    assert spread["stratified"] < 0.2 * spread["allocate"]


def test_iid_sampling_draws_components_by_weight():
    loc, scale, weight = separated_mixture()
    samples = sample_mixture(loc, scale, weight, 100000, method="iid")
    frequency = torch.stack([(torch.round(samples / 100) == k).double().mean(-1) for k in range(3)], -1)
    torch.testing.assert_close(frequency, weight, atol=0.01, rtol=0)


def test_samples_are_reparameterised():
    loc, scale, weight = (t.clone().requires_grad_() for t in as_tensors([[0.0, 3.0]], [[1.0, 2.0]], [[0.25, 0.75]]))
    samples = sample_mixture(loc, scale, weight, 8)
    samples.sum().backward()
    assert loc.grad.tolist() == [[2.0, 6.0]]
    torch.testing.assert_close(
        scale.grad,
        torch.stack([((samples[0, :2] - 0) / 1).sum(), ((samples[0, 2:] - 3) / 2).sum()]).unsqueeze(0).detach(),
    )


def test_sampling_is_batched_over_all_leading_dims_and_seeded():
    loc = torch.randn(3, 5, 4)
    scale = torch.rand(3, 5, 4) + 0.1
    weight = torch.softmax(torch.randn(3, 5, 4), -1)
    first = sample_mixture(loc, scale, weight, 11, generator=torch.Generator().manual_seed(7))
    second = sample_mixture(loc, scale, weight, 11, generator=torch.Generator().manual_seed(7))
    assert first.shape == (3, 5, 11)
    torch.testing.assert_close(first, second)


def test_sampling_rejects_bad_arguments():
    loc, scale, weight = separated_mixture()
    with pytest.raises(ValueError, match="method must be one of"):
        sample_mixture(loc, scale, weight, 10, method="sobol")
    with pytest.raises(ValueError, match="num_samples must be an integer"):
        sample_mixture(loc, scale, weight, 2.5)


# --- EM ----------------------------------------------------------------------------------------------------------


def sklearn_one_iteration(samples, loc, scale, weight, sample_weight=None):
    model = GaussianMixture(
        len(loc),
        covariance_type="spherical",
        weights_init=weight,
        means_init=np.asarray(loc)[:, None],
        precisions_init=1 / np.asarray(scale) ** 2,
        max_iter=1,
        tol=0.0,
        reg_covar=0.0,
    )
    with pytest.warns(ConvergenceWarning):
        model.fit(np.asarray(samples)[:, None])
    return model.means_[:, 0], np.sqrt(model.covariances_), model.weights_


def test_em_step_matches_scikit_learn_one_iteration():
    generator = np.random.default_rng(0)
    for _ in range(5):
        samples = np.concatenate(
            [generator.normal(0, 0.5, 300), generator.normal(4, 1.0, 150), generator.normal(9, 2, 50)]
        )
        loc = generator.normal(4, 3, 3)
        scale = generator.uniform(0.5, 3, 3)
        weight = generator.dirichlet(np.ones(3))
        expected = sklearn_one_iteration(samples, loc, scale, weight)
        got = em_step(*(torch.tensor(v)[None] for v in (samples, loc, scale, weight)))
        for value, reference in zip(got, expected, strict=True):
            np.testing.assert_allclose(value[0].numpy(), reference, rtol=1e-6, atol=1e-8)


def test_em_step_in_float32_is_close_to_float64():
    # A tight far cluster beside a wide one: the case where one-pass variance formulas lose float32 precision.
    samples = torch.cat([torch.randn(256, 300) * 0.01 + 40, torch.randn(256, 200) * 3], dim=-1)
    loc, scale = (
        torch.tensor([[0.0, 39.0, 5.0, -3.0]]).expand(256, 4),
        torch.tensor([[1.0, 1.0, 2.0, 0.5]]).expand(256, 4),
    )
    weight = torch.full((256, 4), 0.25)
    single = em_step(samples, loc, scale, weight)
    double = em_step(samples.double(), loc.double(), scale.double(), weight.double())
    for value, reference in zip(single, double, strict=True):
        torch.testing.assert_close(value.double(), reference, rtol=1e-4, atol=1e-5)


def test_em_sample_weights_count_like_duplicates():
    samples = torch.tensor([[0.0, 0.5, 3.0, 3.2, 7.0]], dtype=f64)
    start = as_tensors([[0.0, 4.0]], [[1.0, 1.0]], [[0.5, 0.5]])
    counts = torch.tensor([[1.0, 3.0, 1.0, 2.0, 1.0]], dtype=f64)
    weighted = em_step(samples, *start, sample_weight=counts)
    duplicated = em_step(samples.repeat_interleave(counts[0].long(), dim=-1), *start)
    for first, second in zip(weighted, duplicated, strict=True):
        torch.testing.assert_close(first, second)


def test_em_component_without_responsibility_keeps_its_parameters():
    samples = torch.randn(1, 400, dtype=f64)
    loc, scale, weight = as_tensors([[0.0, 1000.0]], [[1.0, 0.5]], [[0.9, 0.1]])
    new_loc, new_scale, new_weight = em_step(samples, loc, scale, weight)
    assert new_loc[0, 1].item() == 1000.0 and new_scale[0, 1].item() == 0.5
    assert new_weight[0, 1].item() < 1e-12
    assert new_loc[0, 0].item() == pytest.approx(samples.mean().item())
    assert torch.isfinite(torch.stack([new_loc, new_scale, new_weight])).all()


def test_em_scales_never_fall_below_min_scale():
    samples = torch.full((2, 50), 3.0)
    loc, scale, weight = em_step(
        samples, torch.tensor([[3.0, 10.0]] * 2), torch.ones(2, 2), torch.full((2, 2), 0.5), min_scale=0.05
    )
    assert (scale >= 0.05).all()
    assert scale[:, 0].tolist() == pytest.approx([0.05, 0.05])


def test_em_is_batched_like_a_loop():
    samples = torch.randn(3, 2, 40, dtype=f64) * 2
    loc = torch.randn(3, 2, 4, dtype=f64)
    scale = torch.rand(3, 2, 4, dtype=f64) + 0.5
    weight = torch.softmax(torch.randn(3, 2, 4, dtype=f64), -1)
    batched = em_step(samples, loc, scale, weight)
    for i in range(3):
        for j in range(2):
            single = em_step(samples[i, j : j + 1], loc[i, j : j + 1], scale[i, j : j + 1], weight[i, j : j + 1])
            for value, reference in zip(batched, single, strict=True):
                torch.testing.assert_close(value[i, j : j + 1], reference)


def test_em_rejects_bad_input():
    loc, scale, weight = as_tensors([[0.0, 1.0]], [[1.0, 1.0]], [[0.5, 0.5]])
    with pytest.raises(ValueError, match="samples must have shape"):
        em_step(torch.zeros(2, 10, dtype=f64), loc, scale, weight)
    with pytest.raises(ValueError, match="sample_weight must be >= 0"):
        em_step(
            torch.zeros(1, 3, dtype=f64), loc, scale, weight, sample_weight=torch.tensor([[1.0, -1.0, 1.0]], dtype=f64)
        )
    with pytest.raises(ValueError, match="min_scale"):
        em_step(torch.zeros(1, 3, dtype=f64), loc, scale, weight, min_scale=0.0)


# --- densities, moments, pooling -------------------------------------------------------------------------------


def test_log_prob_and_cdf_match_scipy():
    loc, scale, weight = as_tensors([[-2.0, 0.5, 6.0]], [[0.3, 1.0, 2.5]], [[0.2, 0.5, 0.3]])
    x = torch.linspace(-5, 12, 41, dtype=f64)[None]
    pdf = sum(w * stats.norm.pdf(x.numpy(), m, s) for m, s, w in zip(loc[0], scale[0], weight[0], strict=True))
    cdf = sum(w * stats.norm.cdf(x.numpy(), m, s) for m, s, w in zip(loc[0], scale[0], weight[0], strict=True))
    np.testing.assert_allclose(mixture_log_prob(x, loc, scale, weight).numpy(), np.log(pdf), rtol=1e-10)
    np.testing.assert_allclose(mixture_cdf(x, loc, scale, weight).numpy(), cdf, rtol=1e-10, atol=1e-14)


def test_moments_and_statistics_round_trip():
    loc, scale, weight = as_tensors([[-2.0, 0.5, 6.0]], [[0.3, 1.0, 2.5]], [[0.2, 0.5, 0.3]])
    mean, variance = mixture_moments(loc, scale, weight)
    samples = sample_mixture(loc, scale, weight, 400000, method="iid")
    assert mean.item() == pytest.approx(samples.mean().item(), abs=0.02)
    assert variance.item() == pytest.approx(samples.var().item(), rel=0.01)
    for value, reference in zip(
        mixture_from_statistics(mixture_statistics(loc, scale, weight)), (loc, scale, weight), strict=True
    ):
        torch.testing.assert_close(value, reference)


def test_averaging_statistics_of_em_results_is_em_on_the_pooled_samples():
    # docs/paper_errata.md §6: the pooled fixed point. Per-transition EM from one start, statistics averaged over
    # transitions, equals one EM step on all the transitions' samples together.
    start = as_tensors([[0.0, 4.0]], [[1.0, 1.0]], [[0.7, 0.3]])
    samples = torch.cat([torch.randn(6, 50, dtype=f64), torch.randn(6, 50, dtype=f64) * 0.5 + 4], -1)
    per_transition = em_step(samples, *(t.expand(6, 2) for t in start))
    pooled_statistics = mixture_statistics(*per_transition).mean(0, keepdim=True)
    pooled = em_step(samples.reshape(1, -1), *start)
    for value, reference in zip(mixture_from_statistics(pooled_statistics), pooled, strict=True):
        torch.testing.assert_close(value, reference)


# --- quantiles and Wasserstein distances -------------------------------------------------------------------------


def test_mixture_quantile_inverts_the_cdf_and_has_the_implicit_gradient():
    loc, scale, weight = (t.clone().requires_grad_() for t in as_tensors([[0.0, 5.0]], [[1.0, 0.5]], [[0.6, 0.4]]))
    levels = torch.tensor([0.01, 0.3, 0.6, 0.99], dtype=f64)
    points = mixture_quantile(levels, loc.expand(4, 2), scale.expand(4, 2), weight.expand(4, 2))
    torch.testing.assert_close(
        mixture_cdf(points.detach()[:, None], loc.expand(4, 2), scale.expand(4, 2), weight.expand(4, 2))[:, 0], levels
    )
    assert torch.autograd.gradcheck(lambda m, s, w: mixture_quantile(0.3, m, s, w), (loc, scale, weight))
    assert mixture_quantile(0.0, loc, scale, weight).item() == -math.inf
    assert mixture_quantile(1.0, loc, scale, weight).item() == math.inf


def reference_w1_to_samples(loc, scale, weight, samples):
    cdf = lambda x: float(sum(w * stats.norm.cdf(x, m, s) for m, s, w in zip(loc, scale, weight, strict=True)))  # noqa: E731
    points = np.sort(samples)
    n = len(points)
    low, high = min(loc) - 40 * max(scale), max(loc) + 40 * max(scale)
    edges = [low, *points, high]
    total = 0.0
    for i in range(n + 1):
        level = i / n
        value, _ = integrate.quad(
            lambda x, level=level: abs(cdf(x) - level), edges[i], edges[i + 1], limit=200, epsabs=1e-12
        )
        total += value
    return total


def test_wasserstein_to_samples_is_exact():
    loc, scale, weight = [0.0, 3.0], [1.0, 0.4], [0.7, 0.3]
    samples = np.random.default_rng(1).normal(1.0, 2.0, 40)
    expected = reference_w1_to_samples(loc, scale, weight, samples)
    got = wasserstein1_to_samples(*as_tensors([loc], [scale], [weight]), torch.tensor(samples)[None])
    assert got.item() == pytest.approx(expected, rel=1e-7, abs=1e-9)


def test_wasserstein_to_many_samples_of_itself_is_small_and_matches_scipy():
    loc, scale, weight = as_tensors([[0.0, 5.0]], [[1.0, 0.5]], [[0.3, 0.7]])
    generator = torch.Generator().manual_seed(0)
    samples = sample_mixture(loc, scale, weight, 4000, generator, method="iid")
    reference = sample_mixture(loc, scale, weight, 1_000_000, generator, method="iid")
    got = wasserstein1_to_samples(loc, scale, weight, samples).item()
    assert got == pytest.approx(stats.wasserstein_distance(samples[0].numpy(), reference[0].numpy()), abs=5e-3)
    assert got < 0.06


def test_wasserstein_between_mixtures_closed_forms():
    loc, scale, weight = as_tensors([[0.0], [0.0]], [[1.0], [1.0]], [[1.0], [1.0]])
    other = as_tensors([[1.5], [0.0]], [[1.0], [3.0]], [[1.0], [1.0]])
    # A shift moves every quantile by 1.5; same-mean Gaussians differ by |d sigma| E|Z| = 2 sqrt(2 / pi).
    torch.testing.assert_close(
        wasserstein1_between(loc, scale, weight, *other),
        torch.tensor([1.5, 2 * math.sqrt(2 / math.pi)], dtype=f64),
        rtol=1e-5,
        atol=0,
    )
    first = as_tensors([[0.0, 4.0]], [[1.0, 0.3]], [[0.5, 0.5]])
    assert wasserstein1_between(*first, *first).item() == 0.0


def test_a_dead_component_is_reseeded_by_splitting_the_heaviest_and_live_mixtures_are_left_alone():
    from torchrl_scvar import reseed_dead_component

    loc = torch.tensor([[0.0, 1.0, 5.0], [0.0, 1.0, 5.0]])
    scale = torch.tensor([[0.2, 0.4, 0.1], [0.2, 0.4, 0.1]])
    weight = torch.tensor([[0.3, 0.695, 0.005], [0.3, 0.4, 0.3]])
    new_loc, new_scale, new_weight = reseed_dead_component(loc, scale, weight)
    torch.testing.assert_close(new_loc[0], torch.tensor([0.0, 0.8, 1.2]))
    torch.testing.assert_close(new_scale[0], torch.tensor([0.2, 0.4, 0.4]))
    torch.testing.assert_close(new_weight[0], torch.tensor([0.3, 0.35, 0.35]))
    torch.testing.assert_close(new_weight.sum(-1), torch.ones(2))
    for new, old in ((new_loc, loc), (new_scale, scale), (new_weight, weight)):
        torch.testing.assert_close(new[1], old[1])
    # The pair keeps the heaviest's mean; the mixture's mean moves only by the dead component's share.
    assert abs(float((new_loc[0] * new_weight[0]).sum() - (loc[0] * weight[0]).sum())) < 0.005 * 5 + 1e-6


def test_the_quantile_solver_stops_at_a_converged_root_instead_of_bisecting_away():
    """Newton converges from one side of the root, which then sits on its bracket's end: a solver that only tests
    the bracket's width bisects away from it for ~40 more iterations. Within 12 iterations every row is solved."""
    generator = torch.Generator().manual_seed(0)
    loc = torch.rand(256, 4, generator=generator, dtype=f64) * 10
    scale = torch.rand(256, 4, generator=generator, dtype=f64) + 0.1
    weight = torch.softmax(torch.randn(256, 4, generator=generator, dtype=f64), -1)
    for level in (0.5, 0.9):
        root = solve_quantile(torch.tensor(level, dtype=f64), loc, scale, weight, max_iter=12)
        error = (mixture_cdf(root[:, None], loc, scale, weight)[:, 0] - level).abs()
        assert error.max().item() < 1e-11
