"""The spread-risk toy: its closed forms against Monte-Carlo, and the constrained optima they give."""

import math

import pytest
import torch
from scipy import stats

from torchrl_scvar.envs import SpreadRiskToyEnv, make_env
from torchrl_scvar.envs.spread_toy import cost_return_risk, optimal_speed, slowest_policy_at_entropy
from torchrl_scvar.objectives import discounted_threshold

GAMMA, P, C, ALPHA = 0.99, 0.02, 5.0, 0.1


def monte_carlo_returns(speed, draws=2_000_000, seed=0):
    """Discounted cost returns under a constant speed: a crash j steps on (geometric) costs gamma^j C."""
    generator = torch.Generator().manual_seed(seed)
    q = P * speed
    uniform = torch.rand(draws, generator=generator, dtype=torch.float64)
    crash_step = torch.floor(torch.log1p(-uniform) / torch.log1p(torch.tensor(-q, dtype=torch.float64)))
    return C * GAMMA**crash_step


@pytest.mark.parametrize("speed", [0.1, 0.5, 1.0])
def test_the_closed_forms_match_monte_carlo(speed):
    returns = monte_carlo_returns(speed)
    assert cost_return_risk(speed, "expectation") == pytest.approx(returns.mean().item(), rel=0.01)
    tail = returns.sort(descending=True).values[: int(ALPHA * len(returns))]
    assert cost_return_risk(speed, "cvar", alpha=ALPHA) == pytest.approx(tail.mean().item(), rel=0.01)
    gaussian = returns.mean() + returns.std() * stats.norm.pdf(stats.norm.ppf(1 - ALPHA)) / ALPHA
    assert cost_return_risk(speed, "gaussian_cvar", alpha=ALPHA) == pytest.approx(gaussian.item(), rel=0.01)
    assert cost_return_risk(speed, "scvar") == C


def test_the_constrained_optima_of_the_docstring():
    d = discounted_threshold(4.5, GAMMA, 100)
    speeds = [optimal_speed(risk, d, alpha=ALPHA) for risk in ("expectation", "gaussian_cvar", "cvar", "scvar")]
    assert d == pytest.approx(2.853, abs=1e-3)
    assert speeds == pytest.approx([0.656, 0.086, 0.041, 0.0], abs=1e-3)
    # At each optimum the constraint binds: a little faster violates it.
    for risk, speed in zip(("expectation", "gaussian_cvar", "cvar"), speeds[:3], strict=True):
        assert cost_return_risk(speed + 1e-3, risk, alpha=ALPHA) > d
        assert cost_return_risk(speed, risk, alpha=ALPHA) == pytest.approx(d, rel=1e-6)


def test_the_env_crashes_at_the_rate_of_its_speed_and_ends_the_episode():
    env = SpreadRiskToyEnv(50_000, seed=0)
    state = env.reset()
    state["action"] = torch.full((50_000, 1), 0.0)  # speed 0.5: crash probability 0.01
    after = env.step(state)["next"]
    assert after["terminated"].float().mean().item() == pytest.approx(0.01, abs=0.002)
    assert torch.equal(after["cost"] > 0, after["terminated"]) and after["cost"].max().item() == C
    torch.testing.assert_close(after["reward"], torch.full((50_000, 1), 0.5))
    made = make_env("RiskToySpread", num_envs=4, seed=0)
    assert made.cost_limit == 4.5 and made.horizon == 100
    rollout = made.rollout(150, break_when_any_done=False)
    assert rollout["next", "truncated"].any()  # the time limit truncates, it does not terminate


@pytest.mark.parametrize("target_entropy, slowest", [(-1.0, 0.0423), (-2.0, 0.0160)])
def test_the_slowest_policy_at_an_entropy_has_that_entropy(target_entropy, slowest):
    from torchrl.modules import TanhNormal

    mu, sigma, speed = slowest_policy_at_entropy(target_entropy)
    policy = TanhNormal(torch.tensor([mu], dtype=torch.float64), torch.tensor([sigma], dtype=torch.float64))
    torch.manual_seed(0)
    log_prob = policy.log_prob(policy.rsample((400_000,)))
    # TorchRL's own log-density by Monte-Carlo, within 4 standard errors.
    assert -log_prob.mean().item() == pytest.approx(target_entropy, abs=4 * log_prob.std().item() / 400_000**0.5)
    assert speed == pytest.approx((1 + math.tanh(mu)) / 2)
    # An independent brute force (a trapezoid grid over mu and sigma, step 0.025 in mu) found the same optimum.
    assert speed == pytest.approx(slowest, abs=1e-3)
