import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_scvar import discounted_threshold, gaussian_cvar, mixture_cvar, scvar
from torchrl_scvar.envs import RiskToyEnv, make_env

GAMMA = 0.99


def rollout(env, action_value, steps=12):
    env.set_seed(0)
    action = torch.full((*env.batch_size, 1), float(action_value))
    return env.rollout(steps, policy=lambda td: td.set("action", action), break_when_any_done=False)


def discounted_cost_return(data):
    """Discounted cost return of the first episode of every copy, from its first step."""
    cost = data["next", "cost"][..., 0]
    done = data["next", "done"][..., 0]
    alive = torch.cumprod(torch.cat([torch.ones_like(done[:, :1]), (~done[:, :-1]).to(cost.dtype)], -1), -1)
    discount = GAMMA ** torch.arange(cost.shape[-1], dtype=cost.dtype)
    return (cost * alive * discount).sum(-1)


def test_specs_and_batching():
    env = make_env("RiskToy", num_envs=4, seed=0)
    check_env_specs(env)
    assert env.batch_size == (4,)
    assert env.cost_limit == 1.0 and env.horizon == 10


def test_cost_return_laws_match_the_closed_forms_by_monte_carlo():
    env = RiskToyEnv(num_envs=20000)
    safe = discounted_cost_return(rollout(env, -1.0))
    expected_safe = 0.1 * (1 - GAMMA**8) / (1 - GAMMA)
    torch.testing.assert_close(safe, torch.full_like(safe, expected_safe), atol=1e-5, rtol=0)
    shortcut = discounted_cost_return(rollout(env, 1.0))
    catastrophe = GAMMA * 1.25
    values = torch.unique(torch.round(shortcut * 1e4) / 1e4)
    assert values.tolist() == pytest.approx([0.0, catastrophe], abs=1e-4)
    frequency = (shortcut > 0).float().mean().item()
    assert frequency == pytest.approx(0.1, abs=3 * math.sqrt(0.09 / 20000))


def test_undiscounted_returns_and_episode_sums():
    env = make_env("RiskToy", num_envs=2000, seed=1)
    for action, reward, cost in ((-1.0, 0.2, 0.8), (1.0, None, None)):
        data = rollout(env, action)
        first_done = data["next", "done"][..., 0].float().argmax(-1)
        episode = data["next"][torch.arange(2000), first_done]
        if reward is not None:
            torch.testing.assert_close(episode["episode_reward"], torch.full((2000, 1), reward), atol=1e-5, rtol=0)
            torch.testing.assert_close(episode["episode_cost"], torch.full((2000, 1), cost), atol=1e-5, rtol=0)
        else:
            fell = episode["episode_cost"][:, 0] > 0
            torch.testing.assert_close(
                episode["episode_reward"][fell], torch.full((int(fell.sum()), 1), -0.2), atol=1e-5, rtol=0
            )
            torch.testing.assert_close(
                episode["episode_reward"][~fell], torch.full((int((~fell).sum()), 1), 0.7), atol=1e-5, rtol=0
            )
            assert torch.unique(episode["episode_cost"]).tolist() == pytest.approx([0.0, 1.25])
    # After an episode ends the sums start again from zero.
    data = rollout(env, -1.0, steps=20)
    assert data["next", "episode_cost"][:, 8, 0].max().item() == pytest.approx(0.1)


def test_the_numbers_separate_the_risk_measures():
    """The shortcut satisfies the expectation and the Gaussian-CVaR constraints but not the true CVaR or SCVaR; the
    safe route satisfies all (alpha = p = 0.1, d from Eq. 19)."""
    d = discounted_threshold(1.0, GAMMA, 10)
    p, bad = 0.1, GAMMA * 1.25
    safe = 0.1 * (1 - GAMMA**8) / (1 - GAMMA)
    mean, std = p * bad, bad * math.sqrt(p * (1 - p))
    assert safe <= d and mean <= d
    assert gaussian_cvar(torch.tensor(mean), torch.tensor(std), 0.1).item() <= d
    # A two-component fit of the shortcut's law: points at 0 and at the catastrophe.
    loc, scale, weight = torch.tensor([[0.0, bad]]), torch.tensor([[1e-3, 1e-3]]), torch.tensor([[1 - p, p]])
    assert mixture_cvar(loc, scale, weight, 0.1).item() > d
    assert scvar(loc, scale, weight, 0.1).item() > d


def test_seeding_is_reproducible():
    first = rollout(RiskToyEnv(num_envs=64), 1.0)["next", "cost"]
    second = rollout(RiskToyEnv(num_envs=64), 1.0)["next", "cost"]
    torch.testing.assert_close(first, second)


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="catastrophe_probability"):
        RiskToyEnv(catastrophe_probability=1.5)
    with pytest.raises(ValueError, match="route_length"):
        RiskToyEnv(route_length=2)


def test_the_smooth_variant_takes_the_shortcut_with_probability_sigmoid_of_a_over_tau():
    env = make_env("RiskToySmooth", num_envs=20000, seed=0)
    assert env.base_env.route_temperature == 0.1
    for action, expected in ((0.0, 0.5), (0.1, 1 / (1 + math.exp(-1))), (-0.2, 1 / (1 + math.exp(2)))):
        state = env.reset()
        state["action"] = torch.full((20000, 1), action)
        after = env.step(state)["next"]
        shortcut = (after["node"] == env.base_env.cliff).float().mean().item()
        assert shortcut == pytest.approx(expected, abs=0.015)
    # Its cliff (p = 0.12 > alpha, so that leaning to the shortcut can exceed alpha) on the shortcut's second step.
    state = env.reset()
    state["action"] = torch.ones(20000, 1)
    fell = env.rollout(3, lambda td: td.set("action", torch.ones(20000, 1)), tensordict=state, auto_reset=False)
    catastrophe = (fell["next", "cost"] > 1).any(-2).float().mean().item()
    assert env.base_env.catastrophe_probability == 0.12 and catastrophe == pytest.approx(0.12, abs=0.01)
