import pytest
import torch
from tensordict import TensorDict

import torchrl_scvar.bellman_em as bellman_em_module
from torchrl_scvar import (
    BellmanEMEstimator,
    bellman_em_target,
    blend_sizes,
    mixture_from_statistics,
    mixture_moments,
    mixture_statistics,
    wasserstein1_to_samples,
)
from torchrl_scvar.mixture import SAMPLING_METHODS

f64 = torch.float64


def point_mass(value, batch=1, components=1, dtype=f64):
    # A (nearly) deterministic mixture: all components at `value` with a tiny scale.
    loc = torch.full((batch, components), float(value), dtype=dtype)
    return loc, torch.full_like(loc, 1e-6), torch.full_like(loc, 1 / components)


def test_blend_sizes_follow_the_errata():
    assert blend_sizes(500, 0.6) == (200, 300)
    assert blend_sizes(500, 0.0) == (500, 0)
    assert blend_sizes(500, 1.0) == (0, 500)
    assert blend_sizes(7, 0.5) == (4, 3)  # round(3.5) is 4 (half to even)


def test_blend_ratio_and_bellman_map_show_in_a_one_component_fit():
    # Current samples at 0, Bellman samples at c + gamma * 10 = 2 + 0.5 * 10 = 7: one EM step of a single
    # component returns the blend's mean (200 * 0 + 300 * 7) / 500 and its spread.
    loc, scale, weight = bellman_em_target(
        *point_mass(0.0),
        *point_mass(10.0),
        cost=torch.tensor([2.0], dtype=f64),
        terminated=torch.tensor([False]),
        gamma=0.5,
        blend=0.6,
        num_samples=500,
    )
    assert loc.item() == pytest.approx(4.2, abs=1e-5)
    assert scale.item() == pytest.approx((0.4 * 0.6) ** 0.5 * 7, abs=1e-4)
    assert weight.item() == 1.0


def test_terminal_transitions_do_not_bootstrap_and_truncations_do():
    kwargs = dict(cost=torch.tensor([[3.0], [3.0]], dtype=f64), gamma=0.9, blend=1.0, num_samples=100)
    loc, scale, _ = bellman_em_target(
        *point_mass(0.0, batch=2), *point_mass(10.0, batch=2), terminated=torch.tensor([[True], [False]]), **kwargs
    )
    assert loc[:, 0].tolist() == pytest.approx([3.0, 12.0], abs=1e-5)
    assert scale[0, 0].item() == pytest.approx(1e-3)  # a point mass at c, held at the scale floor


def test_bellman_target_of_a_gaussian_is_the_mapped_gaussian():
    next_mixture = (torch.tensor([[5.0]], dtype=f64), torch.tensor([[2.0]], dtype=f64), torch.ones(1, 1, dtype=f64))
    loc, scale, _ = bellman_em_target(
        *point_mass(0.0),
        *next_mixture,
        cost=torch.tensor([1.0], dtype=f64),
        terminated=torch.tensor([False]),
        gamma=0.5,
        blend=1.0,
        num_samples=20000,
        method="stratified",
    )
    assert loc.item() == pytest.approx(3.5, abs=1e-3)
    assert scale.item() == pytest.approx(1.0, abs=1e-3)


def test_no_gradient_flows_through_the_target():
    loc, scale, weight = (t.requires_grad_() for t in (torch.zeros(4, 3), torch.ones(4, 3), torch.full((4, 3), 1 / 3)))
    target = bellman_em_target(
        loc, scale, weight, loc, scale, weight, torch.rand(4, 1), torch.zeros(4, 1, dtype=torch.bool)
    )
    assert not any(t.requires_grad for t in target)


def test_target_keeps_dtype_shape_and_is_seeded():
    mixture = (torch.randn(2, 5, 4), torch.rand(2, 5, 4) + 0.1, torch.softmax(torch.randn(2, 5, 4), -1))
    args = (*mixture, *mixture, torch.rand(2, 5), torch.zeros(2, 5, dtype=torch.bool))
    first = bellman_em_target(*args, generator=torch.Generator().manual_seed(3))
    second = bellman_em_target(*args, generator=torch.Generator().manual_seed(3))
    for a, b in zip(first, second, strict=True):
        assert a.shape == (2, 5, 4) and a.dtype == torch.float32
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(cost=torch.zeros(3)), "cost must have shape"),
        (dict(gamma=1.5), "gamma"),
        (dict(blend=-0.1), "blend"),
        (dict(num_samples=0), "num_samples"),
        (dict(em_iters=0), "em_iters"),
        (dict(method="halton"), "method"),
    ],
)
def test_bad_arguments_are_rejected(change, match):
    mixture = (torch.zeros(2, 4), torch.ones(2, 4), torch.full((2, 4), 0.25))
    kwargs = dict(
        cost=torch.zeros(2), terminated=torch.zeros(2, dtype=torch.bool), gamma=0.99, blend=0.6, num_samples=50
    )
    kwargs.update(change)
    with pytest.raises(ValueError, match=match):
        bellman_em_target(*mixture, *mixture, **kwargs)


# --- the fixed point on Markov chains whose cost-return law is known ---------------------------------------------


def iterate_tabular_critic(step, start, iterations, batch=500, num_samples=200, blend=0.6, gamma=0.99, seed=0):
    """Tabular Bellman-EM from a wrong start (``start``: ``[num_states, 4]`` locations, scale 1, equal weights).

    Each iteration takes ``batch`` transitions per state, computes the per-transition targets and pools them
    (the statistics average of docs/paper_errata.md §6, i.e. EM on the pooled samples). The transitions of a state
    come in their exact proportions, so what is measured is the operator's fixed point, not the Monte-Carlo error of
    a batch.
    """
    generator = torch.Generator().manual_seed(seed)
    loc = torch.tensor(start, dtype=f64)
    num_states = loc.shape[0]
    scale = torch.ones_like(loc)
    weight = torch.full_like(loc, 0.25)
    state = torch.arange(num_states).repeat_interleave(batch)
    cost, next_state, terminated = step(state, torch.arange(batch).repeat(num_states) / batch)
    for _ in range(iterations):
        target = bellman_em_target(
            loc[state],
            scale[state],
            weight[state],
            loc[next_state],
            scale[next_state],
            weight[next_state],
            cost,
            terminated,
            gamma=gamma,
            blend=blend,
            num_samples=num_samples,
            generator=generator,
        )
        statistics = mixture_statistics(*target).view(num_states, batch, 4, 3).mean(1)
        loc, scale, weight = mixture_from_statistics(statistics)
    return loc, scale, weight


def two_state_chain(state, quantile):
    # s0 -> s1 with cost 1; s1 ends with cost 10 w.p. 0.3, else 0. Returns: G(s1) in {0, 10}, G(s0) in {1, 10.9}.
    crash = quantile < 0.3
    cost = torch.where(state == 0, 1.0, torch.where(crash, 10.0, 0.0)).to(f64)
    return cost, torch.ones_like(state), state == 1


def crash_chain(state, quantile):
    # docs/paper_errata.md §6: every step crashes w.p. 0.2 (cost 4, terminal), else cost 0 and the chain goes on.
    crash = quantile < 0.2
    return torch.where(crash, 4.0, 0.0).to(f64), state, crash


def sample_crash_chain_returns(count, gamma, generator):
    steps = torch.distributions.Geometric(probs=torch.tensor(0.2, dtype=f64)).sample((count,))
    return 4.0 * gamma**steps


def test_bellman_em_converges_to_the_return_law_of_a_two_state_chain():
    loc, scale, weight = iterate_tabular_critic(two_state_chain, [[2.0, 4.0, 6.0, 8.0]] * 2, iterations=100)
    crash = torch.arange(10000) < 3000
    returns = torch.stack([1 + 0.99 * 10 * crash.to(f64), 10 * crash.to(f64)])
    distance = wasserstein1_to_samples(loc, scale, weight, returns)
    assert (distance < 0.03).all(), distance
    assert mixture_moments(loc, scale, weight)[0].tolist() == pytest.approx([1 + 0.99 * 3, 3.0], rel=0.01)


def test_bellman_em_converges_near_the_return_law_of_the_crash_chain():
    gamma = 0.8
    loc, scale, weight = iterate_tabular_critic(crash_chain, [[0.5, 1.0, 2.0, 3.0]], iterations=200, gamma=gamma)
    returns = sample_crash_chain_returns(100000, gamma, torch.Generator().manual_seed(2))
    distance = wasserstein1_to_samples(loc, scale, weight, returns[None]).item()
    mean = mixture_moments(loc, scale, weight)[0].item()
    assert mean == pytest.approx(0.8 / 0.36, rel=0.02)  # the true mean return 2.2222
    # The law has atoms at 4 * 0.8^n; four components resolve the first few and blur the rest.
    assert distance < 0.12


def test_components_started_far_from_the_data_die_and_only_one_fits():
    # EM is local: a start that does not cover the returns leaves one component to fit everything and the others
    # without responsibility (kept where they were, weight -> 0). The critic head must spread its initial
    # locations over the plausible cost range.
    loc, scale, weight = iterate_tabular_critic(two_state_chain, [[20.0, 30.0, 40.0, 50.0]] * 2, iterations=30)
    assert (weight.max(-1).values > 0.999).all()
    assert mixture_moments(loc, scale, weight)[0].tolist() == pytest.approx([1 + 0.99 * 3, 3.0], rel=0.02)


# --- the module ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", SAMPLING_METHODS)
@pytest.mark.parametrize("num_components", [1, 4])
def test_compiled_bellman_em_gives_the_eager_targets(method, num_components, monkeypatch):
    # The compiled path has its own sampling and EM code (written for inductor's fusion): same draws, same targets
    # up to float32 rounding. How much rounding is allowed follows from the computation, not from one CPU: both
    # float32 results are compared with the float64 EM of the samples the eager path drew, and the compiled one may
    # be off by at most 4x the eager one's worst error (over the eager sums in two reduction orders, as another
    # CPU's vector width would change them), plus 4 ulps of the largest value. Locations and scales are compared
    # where the component is alive with a margin (weight > 1000 eps): near EM's float32 alive rule (mass share
    # > 10 eps) one ulp decides whether a component is refit or kept, so there only the weights are compared.
    shape = (64, num_components)
    mixture = (torch.randn(shape) + 2, torch.rand(shape) + 0.05, torch.softmax(3 * torch.randn(shape), -1))
    mixture[0][:8, -1] = 1e3
    next_mixture = (torch.randn(shape) + 2, torch.rand(shape) + 0.05, torch.softmax(3 * torch.randn(shape), -1))
    args = (*mixture, *next_mixture, torch.rand(64), torch.rand(64) < 0.2)
    fitted = []
    eager_fit = bellman_em_module._fit
    monkeypatch.setattr(bellman_em_module, "_fit", lambda *fit_args: fitted.append(fit_args) or eager_fit(*fit_args))
    eager, compiled = (
        bellman_em_target(
            *args, em_iters=2, method=method, generator=torch.Generator().manual_seed(1), compiled_em=compiled
        )
        for compiled in (False, True)
    )
    if bellman_em_module._COMPILE_FAILURE:
        pytest.skip(f"torch cannot compile here: {bellman_em_module._COMPILE_FAILURE[0]}")
    (samples, *start, em_iters, min_scale), *_ = fitted
    exact = eager_fit(samples.double(), *(t.double() for t in start), em_iters, min_scale)
    reversed_order = eager_fit(samples.flip(-1), *start, em_iters, min_scale)
    eps = torch.finfo(torch.float32).eps
    alive = exact[2] > 1000 * eps
    for name, *values in zip(("loc", "scale", "weight"), eager, reversed_order, compiled, exact, strict=True):
        eager_value, reversed_value, compiled_value, exact_value = values
        compared = alive if name != "weight" else torch.ones_like(alive)

        def error(value, compared=compared, exact_value=exact_value):
            return (value.double() - exact_value)[compared].abs().max().item()

        allowed = 4 * max(error(eager_value), error(reversed_value)) + 4 * eps * exact_value[compared].abs().max()
        assert error(compiled_value) <= allowed, f"{name}: compiled error {error(compiled_value):.3g} > {allowed:.3g}"
    # Far below the alive rule (mass share < eps, 10x under it) a component keeps its start in both paths.
    dead = (exact[2] < eps) & (eager[0] == mixture[0])
    assert dead.any() or num_components == 1
    for value, start in zip(compiled[:2], (mixture[0], mixture[1].clamp_min(min_scale)), strict=True):
        assert torch.equal(value[dead], start[dead])


def test_estimator_module_reads_and_writes_renamed_keys_like_the_function():
    batch = 8
    mixture = (torch.randn(batch, 4), torch.rand(batch, 4) + 0.2, torch.softmax(torch.randn(batch, 4), -1))
    next_mixture = (torch.randn(batch, 4), torch.rand(batch, 4) + 0.2, torch.softmax(torch.randn(batch, 4), -1))
    data = TensorDict(
        {
            "cost_loc": mixture[0],
            "cost_scale": mixture[1],
            "cost_weight": mixture[2],
            "next": {
                "cost_loc": next_mixture[0],
                "cost_scale": next_mixture[1],
                "cost_weight": next_mixture[2],
                "penalty": torch.rand(batch, 1),
                "terminated": torch.rand(batch, 1) < 0.3,
            },
        },
        batch_size=[batch],
    )
    estimator = BellmanEMEstimator(gamma=0.9, blend=0.5, num_samples=64, generator=torch.Generator().manual_seed(0))
    estimator.set_keys(
        loc="cost_loc", scale="cost_scale", weight="cost_weight", cost="penalty", target_loc=("target", "loc")
    )
    assert ("next", "penalty") in estimator.in_keys and ("target", "loc") in estimator.out_keys
    estimator(data)
    expected = bellman_em_target(
        *mixture,
        *next_mixture,
        data["next", "penalty"],
        data["next", "terminated"],
        gamma=0.9,
        blend=0.5,
        num_samples=64,
        generator=torch.Generator().manual_seed(0),
    )
    for key, value in zip([("target", "loc"), "target_scale", "target_weight"], expected, strict=True):
        torch.testing.assert_close(data[key], value)


def test_estimator_module_errors():
    estimator = BellmanEMEstimator()
    with pytest.raises(ValueError, match="not a key of BellmanEMEstimator"):
        estimator.set_keys(reward="r")
    with pytest.raises(KeyError, match="cost"):
        estimator(TensorDict({"loc": torch.zeros(2, 4)}, batch_size=[2]))
    with pytest.raises(ValueError, match="blend"):
        BellmanEMEstimator(blend=2.0)


def test_compiled_em_inside_a_compiled_function_is_traced_into_it(monkeypatch):
    # Inside torch.compile the target is traced into the caller's graph: the caller must not guard on the cache of
    # compiled functions, or every eager call that fills the cache recompiles it (seen: a compiled SAC update).
    from torchrl_scvar import bellman_em as module

    monkeypatch.setattr(module, "_COMPILED", {})
    shape = (16, 2)
    mixture = (torch.randn(shape), torch.rand(shape) + 0.1, torch.softmax(torch.randn(shape), -1))
    args = (*mixture, *mixture, torch.rand(16), torch.zeros(16, dtype=torch.bool))
    graphs = []

    def counting_backend(graph, example_inputs):
        graphs.append(graph)
        return graph.forward

    caller = torch.compile(lambda: bellman_em_target(*args, num_samples=50, compiled_em=True), backend=counting_backend)
    caller()
    compiled_at_first_call = len(graphs)
    bellman_em_target(*args, num_samples=50, compiled_em=True)  # eager: fills the cache
    caller()
    assert len(graphs) == compiled_at_first_call
