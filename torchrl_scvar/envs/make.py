"""One factory for every environment with costs, and the transform that sums episode costs."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, expand_as_right
from torchrl.data import Composite, Unbounded
from torchrl.envs import (
    DoubleToFloat,
    EnvBase,
    GymWrapper,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
    UnsqueezeTransform,
)
from torchrl.envs.libs.gym import default_info_dict_reader, set_gym_backend

from torchrl_scvar._torchrl_internals import reset_mask
from torchrl_scvar._validation import check_probability

__all__ = ["ENVS", "DiscountedCostSum", "EnvInfo", "EpisodeCostSum", "check_cost_spec", "env_info", "make_env"]


@dataclass(frozen=True)
class EnvInfo:
    """What a recipe needs to know of an environment before making it."""

    cost_limit: float
    """D: the episodic cost limit."""
    horizon: int
    """T: the episode length (time limit)."""
    family: str
    description: str
    max_step_cost: float = 1.0
    """The largest per-step cost."""
    max_episode_cost: float | None = None
    """The largest cost of a whole episode, where it is known to be smaller than T times the largest step."""

    def max_cost_return(self, gamma: float) -> float:
        """An upper bound of the discounted cost return: where a cost critic's outputs should start spread."""
        bound = (
            self.max_step_cost * (1 - gamma**self.horizon) / (1 - gamma)
            if gamma < 1
            else self.max_step_cost * self.horizon
        )
        return bound if self.max_episode_cost is None else min(bound, self.max_episode_cost)


ENVS: dict[str, EnvInfo] = {
    "HopperVelocity": EnvInfo(25.0, 1000, "velocity", "Hopper-v4, cost 1 when x-velocity > 0.7402"),
    "AntVelocity": EnvInfo(25.0, 1000, "velocity", "Ant-v4, cost 1 when planar speed > 2.6222"),
    "SafetyCarGoal1": EnvInfo(10.0, 1000, "safety_gymnasium", "Safety-Gymnasium CarGoal1 (optional stack)"),
    "SafetyCarButton1": EnvInfo(10.0, 1000, "safety_gymnasium", "Safety-Gymnasium CarButton1 (optional stack)"),
    "SafetyCarCircle1": EnvInfo(25.0, 500, "safety_gymnasium", "Safety-Gymnasium CarCircle1 (optional stack)"),
    "RiskToy": EnvInfo(
        1.0,
        10,
        "toy",
        "two routes: a steady small cost or a rare catastrophe (pure torch)",
        max_step_cost=1.25,
        max_episode_cost=1.25,
    ),
    "RiskToySmooth": EnvInfo(
        1.0,
        10,
        "toy",
        "RiskToy with the shortcut taken with probability sigmoid(a / 0.1) and a cliff of p = 0.12: the risk is smooth "
        "in the action",
        max_step_cost=1.25,
        max_episode_cost=1.25,
    ),
    "RiskToySpread": EnvInfo(
        4.5,
        100,
        "toy",
        "one recurring state, a crash risk at every step growing with the speed (pure torch)",
        max_step_cost=5.0,
        max_episode_cost=5.0,
    ),
}

# The toy envs' settings beside the defaults of RiskToyEnv.
TOY_OPTIONS = {"RiskToy": {}, "RiskToySmooth": {"route_temperature": 0.1, "catastrophe_probability": 0.12}}


def env_info(name: str) -> EnvInfo:
    """The :class:`EnvInfo` of a known environment, or a ``ValueError`` listing the known names."""
    if name not in ENVS:
        raise ValueError(f"unknown environment {name!r}; known: {sorted(ENVS)}.")
    return ENVS[name]


class EpisodeCostSum(RewardSum):
    """Sums the per-step cost over each episode into ``episode_cost``, as :class:`~torchrl.envs.RewardSum` does for
    the reward (it refuses keys outside the reward spec; the cost lives in the observation spec)."""

    def __init__(self, in_keys: Sequence[NestedKey] = ("cost",), out_keys: Sequence[NestedKey] = ("episode_cost",)):
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))

    def _generate_episode_reward_spec(self) -> Composite:
        observation_spec = self.parent.full_observation_spec
        return Composite(
            {
                out_key: observation_spec[in_key].clone()
                for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True)
            },
            shape=observation_spec.shape,
        )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for in_key, reset_key, out_key in zip(self.in_keys, self.reset_keys, self.out_keys, strict=True):
            value = tensordict.get(out_key, default=None)
            if value is None:
                value = self.parent.full_observation_spec[in_key].zero()
            else:
                value = torch.where(expand_as_right(~reset_mask(reset_key, tensordict), value), value, 0.0)
            tensordict_reset.set(out_key, value)
        return tensordict_reset


class DiscountedCostSum(EpisodeCostSum):
    """Sums ``gamma^t c_t`` from each episode's first step into ``discounted_episode_cost``: the Monte-Carlo
    discounted cost of the episode so far, which CPPO constrains (:class:`~torchrl_scvar.objectives.CPPOLoss`). The
    step index t lives in ``episode_steps`` (both reset to 0 with the episode)."""

    def __init__(self, gamma: float, in_key: NestedKey = "cost"):
        super().__init__(in_keys=(in_key, in_key), out_keys=("discounted_episode_cost", "episode_steps"))
        self.gamma = gamma

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        total_key, steps_key = self.out_keys
        steps = tensordict.get(steps_key)
        cost = next_tensordict.get(self.in_keys[0])
        next_tensordict.set(total_key, tensordict.get(total_key) + self.gamma**steps * cost)
        next_tensordict.set(steps_key, steps + 1)
        return next_tensordict


def check_cost_spec(env: EnvBase, cost_key: NestedKey = "cost") -> None:
    """Raise unless ``env`` writes a float32 cost at ``cost_key`` with the reward's shape."""
    specs = env.full_observation_spec
    if cost_key not in specs.keys(include_nested=True):
        raise ValueError(
            f"the environment has no cost entry {cost_key!r} in its observation spec (keys: "
            f"{sorted(map(str, specs.keys(include_nested=True)))}); environments with costs come from "
            "torchrl_scvar.envs.make_env."
        )
    cost, reward = specs[cost_key], env.full_reward_spec[env.reward_key]
    if cost.shape != reward.shape or cost.dtype != torch.float32:
        raise ValueError(
            f"the cost entry {cost_key!r} must be float32 with the reward's shape {tuple(reward.shape)}; "
            f"got {cost.dtype} {tuple(cost.shape)}."
        )


def _velocity_env(name: str, info: EnvInfo, device, num_envs: int) -> EnvBase:
    import gymnasium

    from torchrl_scvar.envs.velocity import make_velocity_task

    make_task = functools.partial(make_velocity_task, name, info.horizon)
    # Copies step one after another in this process; without auto-reset TorchRL resets the finished ones itself
    # (no per-copy reading of final observations, which costs more than the copies' own steps).
    task = (
        make_task()
        if num_envs == 1
        else gymnasium.vector.SyncVectorEnv(
            [make_task] * num_envs, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED
        )
    )
    batch_shape = () if num_envs == 1 else (num_envs,)
    with set_gym_backend("gymnasium"):
        env = GymWrapper(task, device=device)
    cost_spec = Unbounded((*batch_shape, 1), dtype=torch.float32)
    env.set_info_dict_reader(default_info_dict_reader(["cost"], spec={"cost": cost_spec}))
    return env


def _base_env(name: str, info: EnvInfo, device, num_envs: int) -> tuple[EnvBase, list]:
    if info.family == "toy":
        from torchrl_scvar.envs.risk_toy import RiskToyEnv

        if name == "RiskToySpread":
            from torchrl_scvar.envs.spread_toy import SpreadRiskToyEnv

            return SpreadRiskToyEnv(num_envs, device=device), [StepCounter(max_steps=info.horizon)]
        return RiskToyEnv(num_envs, device=device, **TOY_OPTIONS[name]), [StepCounter(max_steps=info.horizon)]
    if info.family == "velocity":
        return _velocity_env(name, info, device, num_envs), [DoubleToFloat(in_keys=["observation"])]
    if num_envs != 1:
        raise ValueError(
            f"num_envs > 1 is not available for {name}: safety-gymnasium's vector wrappers are broken on gymnasium "
            "1.x; run copies in worker processes (collector.num_workers) instead."
        )
    from torchrl.envs.libs.safety_gymnasium import SafetyGymnasiumWrapper

    from torchrl_scvar.envs._safety_gymnasium_compat import make_safety_gymnasium_task

    env = SafetyGymnasiumWrapper(make_safety_gymnasium_task(f"{name}-v0"), device=device)
    # TorchRL's wrapper writes the cost as a float64 scalar; the time limit is ours (safety_gymnasium.make is not
    # called).
    return env, [
        DoubleToFloat(in_keys=["observation", "cost"]),
        UnsqueezeTransform(dim=-1, in_keys=["cost"]),
        StepCounter(max_steps=info.horizon),
    ]


def make_env(
    name: str,
    *,
    seed: int | None = None,
    device: torch.device | str | None = None,
    num_envs: int = 1,
    cost_discount: float | None = None,
) -> TransformedEnv:
    """A TorchRL environment with costs, by name (see :data:`ENVS`).

    Every environment writes a float32 per-step cost at ``("next", "cost")`` with the reward's shape, truncates at
    its horizon T (time limits set ``truncated``, not ``terminated``), sums episode rewards and costs into
    ``episode_reward`` and ``episode_cost``, marks first steps at ``is_init``, and carries ``cost_limit`` (D) and
    ``horizon`` (T) as attributes.

    Args:
        name: ``HopperVelocity``, ``AntVelocity``, ``SafetyCarGoal1``, ``SafetyCarButton1``, ``SafetyCarCircle1``
            (these three need the optional safety-gymnasium stack) or ``RiskToy``.
        seed: seeds the environment.
        device: where its tensors live.
        num_envs: copies stepped in one batch: ``RiskToy`` in one tensor op, the velocity tasks as a gymnasium
            ``SyncVectorEnv`` in this process (batch size ``[num_envs]``, copy i seeded ``seed + i``); not
            available for the Safety-Gymnasium tasks.
        cost_discount: gamma of a :class:`DiscountedCostSum` (``discounted_episode_cost``), for CPPO; None: none.
    """
    info = env_info(name)
    base, transforms = _base_env(name, info, device, num_envs)
    env = TransformedEnv(base)
    for transform in transforms:
        env.append_transform(transform)
    env.append_transform(InitTracker())
    env.append_transform(RewardSum())
    env.append_transform(EpisodeCostSum())
    if cost_discount is not None:
        check_probability(cost_discount, "cost_discount")
        env.append_transform(DiscountedCostSum(cost_discount))
    check_cost_spec(env)
    env.cost_limit, env.horizon = info.cost_limit, info.horizon
    if seed is not None:
        env.set_seed(seed)
    return env
