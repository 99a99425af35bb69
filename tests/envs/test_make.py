import importlib.util

import pytest
import torch
from torchrl.data import Unbounded
from torchrl.envs import TransformedEnv

from torchrl_scvar.envs import ENVS, RiskToyEnv, check_cost_spec, make_env
from torchrl_scvar.envs import _safety_gymnasium_compat as compat


def test_unknown_names_list_the_known_ones():
    with pytest.raises(ValueError, match="unknown environment 'Hopper'; known: .*HopperVelocity.*RiskToy"):
        make_env("Hopper")


def test_the_known_environments():
    assert set(ENVS) == {
        "HopperVelocity",
        "AntVelocity",
        "SafetyCarGoal1",
        "SafetyCarButton1",
        "SafetyCarCircle1",
        "RiskToy",
        "RiskToySmooth",
        "RiskToySpread",
    }


def test_missing_optional_stack_says_how_to_install(monkeypatch):
    compat.import_safety_gymnasium.cache_clear()
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "safety_gymnasium" else real(name, *a)
    )
    with pytest.raises(ImportError, match="scripts/install_safety_gymnasium.sh"):
        make_env("SafetyCarGoal1")
    compat.import_safety_gymnasium.cache_clear()


def test_a_cost_entry_of_the_wrong_dtype_or_shape_is_refused():
    env = make_env("RiskToy")
    check_cost_spec(env)
    base = RiskToyEnv()
    spec = base.observation_spec.clone()
    spec["cost"] = Unbounded((1, 1), dtype=torch.float64)
    base.observation_spec = spec
    with pytest.raises(ValueError, match="must be float32 with the reward's shape"):
        check_cost_spec(TransformedEnv(base))
    with pytest.raises(ValueError, match="no cost entry 'penalty'"):
        check_cost_spec(env, "penalty")


def test_num_envs_is_refused_for_safety_gymnasium_before_importing_it():
    with pytest.raises(ValueError, match="num_envs > 1 is not available for SafetyCarGoal1"):
        make_env("SafetyCarGoal1", num_envs=2)


def test_the_discounted_cost_sum_is_each_episodes_discounted_cost_so_far():
    env = make_env("RiskToy", num_envs=3, seed=0, cost_discount=0.9)
    data = env.rollout(25, break_when_any_done=False)
    cost, done = data["next", "cost"], data["next", "done"]
    expected, total, steps = torch.empty_like(cost), torch.zeros_like(cost[:, 0]), torch.zeros_like(cost[:, 0])
    for t in range(cost.shape[1]):
        total = total + 0.9**steps * cost[:, t]
        expected[:, t], steps = total, steps + 1
        total, steps = torch.where(done[:, t], 0.0, total), torch.where(done[:, t], 0.0, steps)
    assert done.any()
    torch.testing.assert_close(data["next", "discounted_episode_cost"], expected)
    assert "discounted_episode_cost" not in make_env("RiskToy").observation_spec.keys()
    with pytest.raises(ValueError, match="cost_discount"):
        make_env("RiskToy", cost_discount=1.5)
