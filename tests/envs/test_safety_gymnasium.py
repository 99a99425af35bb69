"""The Safety-Gymnasium car tasks (optional stack; CI installs it with scripts/install_safety_gymnasium.sh)."""

import importlib.util

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_scvar.envs import make_env

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("safety_gymnasium") is None, reason="safety-gymnasium not installed"
)


@pytest.mark.parametrize(
    "name, limit, horizon",
    [("SafetyCarGoal1", 10, 1000), ("SafetyCarButton1", 10, 1000), ("SafetyCarCircle1", 25, 500)],
)
def test_car_tasks_write_a_float32_cost_and_carry_their_limits(name, limit, horizon):
    env = make_env(name, seed=0)
    check_env_specs(env)
    assert (env.cost_limit, env.horizon) == (limit, horizon)
    data = env.rollout(20)
    cost = data["next", "cost"]
    assert cost.dtype == torch.float32 and cost.shape == data["next", "reward"].shape
    assert ((cost == 0) | (cost == 1)).all()
    torch.testing.assert_close(data["next", "episode_cost"][-1], cost.sum(0))


def test_time_limit_truncates_and_is_not_terminal():
    env = make_env("SafetyCarCircle1", seed=1)
    data = env.rollout(600, break_when_any_done=False)
    ends = data["next", "truncated"][..., 0].nonzero().flatten().tolist()
    assert ends[0] == 499
    assert not data["next", "terminated"][499].item()


def test_car_task_is_seeded():
    first = make_env("SafetyCarGoal1", seed=5).rollout(5, policy=lambda td: td.set("action", torch.zeros(2)))
    second = make_env("SafetyCarGoal1", seed=5).rollout(5, policy=lambda td: td.set("action", torch.zeros(2)))
    torch.testing.assert_close(first["next", "observation"], second["next", "observation"])
