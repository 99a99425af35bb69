import numpy as np
import pytest
import torch
from scipy import stats

from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import TruncatedNormalSampler, make_actor, make_qvalue
from torchrl_scvar.objectives import ConstraintOptions, SRCPOLoss, make_safe_ppo_loss
from torchrl_scvar.objectives.srcpo import cvar_spectrum, srcpo_risk_surrogate
from torchrl_scvar.risk import check_spectrum, quantile_cvar, spectral_risk_dual

f64 = torch.float64
TWO_LEVELS = ((0.5, 0.8), (0.5, 0.5, 1.0))  # eta = 0.5 below the median, 1 to 0.8, 2 above: mass 0.5 + 0.25 + 0.2


def exact_spectral_risk(points, levels, slopes):
    """sum_i z_(i) * integral of eta over ((i - 1) / N, i / N], for N equal-weight points."""
    z = np.sort(points)
    edges = np.linspace(0, 1, len(z) + 1)

    def eta_integral(u):  # integral of eta from 0 to u
        return slopes[0] * u + sum(slope * max(0.0, u - level) for slope, level in zip(slopes[1:], levels, strict=True))

    masses = [eta_integral(b) - eta_integral(a) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return float(np.dot(z, masses))


@pytest.mark.parametrize("spectrum", [cvar_spectrum(0.25), cvar_spectrum(0.1), TWO_LEVELS])
def test_the_dual_form_is_minimised_at_the_spectral_risk(spectrum):
    levels, slopes = spectrum
    points = torch.tensor(stats.lognorm(0.8).rvs(40, random_state=0), dtype=f64)
    exact = exact_spectral_risk(points.numpy(), levels, slopes)
    # Piecewise linear and convex in each beta_k, separately: its minimum sits at one of the points.
    grid = torch.cartesian_prod(*[points] * len(levels)).reshape(-1, len(levels))
    duals = spectral_risk_dual(points.expand(len(grid), -1), grid, levels, slopes)
    assert duals.min().item() == pytest.approx(exact, rel=1e-12)
    assert (duals >= exact - 1e-12).all()
    if len(levels) == 1:
        assert exact == pytest.approx(quantile_cvar(points, 1 - levels[0]).item(), rel=1e-12)


def test_a_spectrum_out_of_range_is_refused():
    with pytest.raises(ValueError, match="M >= 1 levels and M \\+ 1 slopes"):
        check_spectrum((0.5,), (1.0,))
    with pytest.raises(ValueError, match="increase strictly inside \\(0, 1\\)"):
        check_spectrum((0.8, 0.5), (0.0, 2.0, 2.0))
    with pytest.raises(ValueError, match="increase strictly inside \\(0, 1\\)"):
        check_spectrum((1.0,), (0.0, 4.0))
    with pytest.raises(ValueError, match="slopes must be >= 0"):
        check_spectrum((0.5,), (1.5, -1.0))
    with pytest.raises(ValueError, match="unit mass"):
        check_spectrum((0.75,), (0.0, 3.0))
    with pytest.raises(ValueError, match="alpha in \\(0, 1\\)"):
        cvar_spectrum(1.0)


@pytest.mark.parametrize("mean", [0.5, 0.03, 0.9])
def test_the_sampler_is_scipys_truncated_normal(mean):
    sampler = TruncatedNormalSampler(1, std=0.05).double()
    with torch.no_grad():
        sampler.pre_mean.fill_(float(np.log(mean / (1 - mean))))
    law = stats.truncnorm(-mean / 0.05, (1 - mean) / 0.05, loc=mean, scale=0.05)
    points = torch.linspace(0.001, 0.999, 9, dtype=f64).unsqueeze(-1)
    np.testing.assert_allclose(sampler.log_prob(points).detach().numpy(), law.logpdf(points.squeeze(-1).numpy()))
    torch.manual_seed(0)
    draws = sampler.rsample((200_000,))
    assert ((draws >= 0) & (draws <= 1)).all()
    # The draws' mean within 5 standard errors of the law's.
    assert abs(draws.mean().item() - law.mean()) < 5 * law.std() / np.sqrt(len(draws))
    # The reparameterised gradient of E[x] in the (untruncated) mean, against scipy's by central differences.
    draws.mean().backward()
    step = 1e-5

    def truncated_mean(m):
        return stats.truncnorm(-m / 0.05, (1 - m) / 0.05, loc=m, scale=0.05).mean()

    derivative = (truncated_mean(mean + step) - truncated_mean(mean - step)) / (2 * step) * mean * (1 - mean)
    assert sampler.pre_mean.grad.item() == pytest.approx(derivative, abs=0.01 * abs(derivative) + 5e-4)


def test_the_risk_gradient_at_an_episodes_start_is_the_dual_forms():
    """With nothing spent and no discount yet (t = 0), the reference's indicator of the whole episode's cost beyond
    beta is the quantile's own: the surrogate's gradient in the quantiles is the dual form's."""
    quantiles = torch.tensor(stats.norm(2, 1).rvs((6, 25), random_state=1), dtype=f64, requires_grad=True)
    betas = torch.tensor([1.5, 2.5], dtype=f64)
    levels, slopes = TWO_LEVELS
    (surrogate_gradient,) = torch.autograd.grad(
        srcpo_risk_surrogate(quantiles, torch.zeros(6, 1, dtype=f64), torch.ones(6, 1, dtype=f64), betas, slopes),
        quantiles,
    )
    (dual_gradient,) = torch.autograd.grad(spectral_risk_dual(quantiles, betas, levels, slopes).mean(), quantiles)
    torch.testing.assert_close(surrogate_gradient, dual_gradient)
    # What the episode already spent moves a quantile past beta: its weight rises.
    spent = torch.full((6, 1), 10.0, dtype=f64)
    (late_gradient,) = torch.autograd.grad(
        srcpo_risk_surrogate(quantiles, spent, torch.ones(6, 1, dtype=f64), betas, slopes), quantiles
    )
    torch.testing.assert_close(late_gradient, torch.full_like(quantiles, sum(slopes) / quantiles.numel()))


def make_loss(seed=0, threshold=0.5):
    torch.manual_seed(seed)
    env = make_env("RiskToy")
    actor = make_actor(17, env.action_spec_unbatched, (16,), return_log_prob=True, observation_key="beta_observation")
    loss = make_safe_ppo_loss(
        "srcpo",
        actor,
        make_qvalue(17, 1, (16,), observation_key="beta_observation"),
        observation_dim=16,
        threshold=threshold,
        options=ConstraintOptions(hidden=(16,)),
    )
    return loss, loss.acting_policy(actor)


def rollout(policy, steps=32, seed=0):
    env = make_env("RiskToy", num_envs=8, seed=seed, cost_discount=0.99)
    with torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)


def test_the_policy_acts_with_the_current_beta_and_the_targets_read_it_at_the_next_state():
    loss, policy = make_loss()
    loss.beta_sampler.current.fill_(0.3)
    data = loss.compute_advantages(rollout(policy))
    assert (data["risk_beta"] == 0.3).all()
    torch.testing.assert_close(data["beta_observation"][..., -1], torch.full(data.shape, 0.3))
    nxt = data["next"]
    torch.testing.assert_close(nxt["beta_observation"], torch.cat([nxt["observation"], data["risk_beta"]], -1))
    with torch.no_grad():
        with loss.target_critic_network_params.to_module(loss.critic_network):
            q = loss.critic_network(nxt.select("beta_observation", "action").copy())["state_action_value"]
    torch.testing.assert_close(data["reward_target"], nxt["reward"] + 0.99 * (1 - nxt["terminated"].float()) * q)


def objective_and_risk(loss, batch, seed=0):
    """E[Q(s, beta, a_theta)] and the spectral risk at the batch's beta, on fixed draws."""
    torch.manual_seed(seed)
    states = batch.select("beta_observation").copy()
    betas = loss.betas(batch["risk_beta"][0])
    with torch.no_grad():
        with loss.actor_network_params.to_module(loss.actor_network):
            states["action"] = loss.actor_network.get_dist(states.copy()).rsample()
        objective = loss._q(states, loss.critic_network_params).mean()
        risk = spectral_risk_dual(loss._cost_quantiles(states), betas, loss.levels, loss.slopes).mean()
    return objective.item(), risk.item()


@pytest.mark.parametrize("threshold, measure", [(1e6, 0), (1e-3, 1)])
def test_the_trust_region_step_raises_the_objective_when_feasible_and_lowers_the_risk_when_not(threshold, measure):
    loss, policy = make_loss(threshold=threshold)
    assert not hasattr(loss, "recovery_margin")  # SDAC's; the reference's MultiTROptimizer recovers without one
    data = loss.compute_advantages(rollout(policy))
    batch = data.reshape(-1)
    for _ in range(3):
        before = objective_and_risk(loss, batch)[measure]
        loss._policy_step(batch)
        after = objective_and_risk(loss, batch)[measure]
        diagnostics = loss.diagnostics(data)
        assert diagnostics["kl"].item() <= 1.5 * loss.max_kl
        assert diagnostics["recovery"].item() == (threshold < 1)
        # On the same draws a step of KL ~1e-3 moves its target measure by ~1e-3; float rounding is ~1e-7.
        assert (after - before > 1e-5) if measure == 0 else (before - after > 1e-5)


def flatten_critics(loss, cost):
    """Q = 0 and every cost quantile = ``cost`` at every input: only beta's own term is left in beta's loss."""
    with torch.no_grad():
        for params, value in ((loss.critic_network_params, 0.0), (loss.cost_critic_network_params, cost)):
            last_weight, last_bias = [key for key in params.keys(True, True) if "head" in "".join(key)][-2:]
            params[last_weight].zero_()
            params[last_bias].fill_(value)


@pytest.mark.parametrize("cost, rises", [(0.0, False), (5.0, True)])
def test_betas_step_raises_beta_where_the_risk_exceeds_d_and_stands_where_it_cannot(cost, rises):
    """CVaR at 0.25 of quantiles all equal to c, at beta in [0, d]: R = beta + 4 (c - beta)+. With c = 0, R = beta
    <= d: no penalty and no gradient; with c = 5 > d, R = 20 - 3 beta > d, which beta's rise lowers."""
    loss, policy = make_loss(threshold=0.5)
    data = loss.compute_advantages(rollout(policy)).reshape(-1)
    flatten_critics(loss, cost)
    before = loss.beta_sampler.mean.item()
    for _ in range(5):
        loss._beta_step(data)
    after = loss.beta_sampler.mean.item()
    if rises:
        assert after - before > 1e-4  # Adam's 5 steps of ~3e-4 on pre_mean, times the sigmoid's slope 0.25
    else:
        assert after == before


def test_the_checkpoint_holds_beta_its_law_and_its_optimizer():
    loss, policy = make_loss()
    loss.after_epochs(loss.compute_advantages(rollout(policy)))
    restored, _ = make_loss(seed=1)
    restored.load_state_dict(loss.state_dict())
    torch.testing.assert_close(restored.beta_sampler.current, loss.beta_sampler.current)
    torch.testing.assert_close(restored.beta_sampler.pre_mean, loss.beta_sampler.pre_mean)
    state, restored_state = loss.beta_optimizer.state_dict()["state"], restored.beta_optimizer.state_dict()["state"]
    assert state.keys() == restored_state.keys() and len(state)
    for key in state:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            torch.testing.assert_close(restored_state[key][name], state[key][name])


def test_bad_input_is_rejected():
    loss, policy = make_loss()
    with pytest.raises(KeyError, match="acting_policy"):
        loss.compute_advantages(rollout(policy).exclude("risk_beta"))
    with pytest.raises(ValueError, match="pass both or neither"):
        SRCPOLoss(loss.actor_network, make_qvalue(17, 1, (16,)), loss.constraint, levels=(0.5,))
    with pytest.raises(ValueError, match="unit mass"):
        SRCPOLoss(loss.actor_network, make_qvalue(17, 1, (16,)), loss.constraint, levels=(0.5,), slopes=(0.0, 1.0))
    with pytest.raises(ValueError, match="num_beta_samples"):
        SRCPOLoss(loss.actor_network, make_qvalue(17, 1, (16,)), loss.constraint, num_beta_samples=0)
    with pytest.raises(ValueError, match="alpha in \\(0, 1\\)"):
        make_safe_ppo_loss(
            "srcpo",
            loss.actor_network,
            make_qvalue(17, 1, (16,), observation_key="beta_observation"),
            observation_dim=16,
            threshold=0.5,
            options=ConstraintOptions(alpha=1.0, hidden=(16,)),
        )
