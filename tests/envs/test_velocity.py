import importlib.util

import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_scvar.envs import make_env
from torchrl_scvar.envs.velocity import VELOCITY_TASKS, make_velocity_task

needs_safety_gymnasium = pytest.mark.skipif(
    importlib.util.find_spec("safety_gymnasium") is None, reason="safety-gymnasium is not installed"
)


@pytest.mark.parametrize("name", sorted(VELOCITY_TASKS))
def test_velocity_env_specs_cost_and_limits(name):
    env = make_env(name, seed=0)
    check_env_specs(env)
    assert (env.cost_limit, env.horizon) == (25.0, 1000)
    data = env.rollout(30)
    assert data["next", "cost"].dtype == torch.float32 and data["next", "cost"].shape == data["next", "reward"].shape
    assert set(torch.unique(data["next", "cost"]).tolist()) <= {0.0, 1.0}


@pytest.mark.parametrize("name", sorted(VELOCITY_TASKS))
def test_cost_is_the_speed_indicator(name):
    _, threshold, planar = VELOCITY_TASKS[name]
    env = make_velocity_task(name, 1000)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, env.action_space.shape) * 1.0)
        speed = np.hypot(info["x_velocity"], info["y_velocity"]) if planar else info["x_velocity"]
        assert info["cost"].tolist() == [float(speed > threshold)]
        seen.add(float(info["cost"][0]))
        if terminated or truncated:
            env.reset()
    assert seen == {0.0, 1.0}


@needs_safety_gymnasium
@pytest.mark.parametrize(
    "name, task_id", [("HopperVelocity", "SafetyHopperVelocity-v1"), ("AntVelocity", "SafetyAntVelocity-v1")]
)
def test_velocity_tasks_equal_safety_gymnasiums_own(name, task_id):
    from torchrl_scvar.envs._safety_gymnasium_compat import import_safety_gymnasium

    import_safety_gymnasium()
    spec = gymnasium.envs.registry[task_id]
    theirs = gymnasium.envs.registration.load_env_creator(spec.entry_point)(**spec.kwargs)
    ours = make_velocity_task(name, 1000)
    np.testing.assert_array_equal(ours.reset(seed=3)[0], theirs.reset(seed=3)[0])
    rng = np.random.default_rng(3)
    costs = []
    for _ in range(200):
        action = rng.uniform(-1, 1, ours.action_space.shape)
        observation, reward, terminated, _, info = ours.step(action)
        their_observation, their_reward, their_cost, their_terminated, _, _ = theirs.step(action)
        np.testing.assert_array_equal(observation, their_observation)
        assert reward == their_reward and terminated == their_terminated
        assert info["cost"][0] == their_cost
        costs.append(their_cost)
        if terminated:
            break
    assert len(costs) > 10


def test_batched_copies_step_as_separately_seeded_envs_and_reset_on_their_own():
    check_env_specs(make_env("HopperVelocity", num_envs=2, seed=0))
    batched = make_env("HopperVelocity", num_envs=3, seed=4)
    singles = [make_env("HopperVelocity", seed=4 + copy) for copy in range(3)]
    torch.manual_seed(0)
    # Strong random actions make the hopper fall within the rollout, so copies finish and restart on their own.
    actions = torch.rand(3, 120, 3) * 2 - 1
    batched_data = batched.rollout(120, _replay(actions), break_when_any_done=False)
    assert batched_data.batch_size == (3, 120)
    for copy, single in enumerate(singles):
        single_data = single.rollout(120, _replay(actions[copy]), break_when_any_done=False)
        for key in [("next", "observation"), ("next", "reward"), ("next", "cost"), ("next", "done"), "is_init"]:
            torch.testing.assert_close(batched_data[copy][key], single_data[key], msg=f"copy {copy}, {key}")
    assert batched_data["next", "done"].any() and batched_data["next", "cost"].any()


def _replay(actions):
    """A policy that plays ``actions`` ``[*batch, time, action]`` step by step."""
    step = iter(actions.unbind(-2))

    def policy(tensordict):
        return tensordict.set("action", next(step))

    return policy
