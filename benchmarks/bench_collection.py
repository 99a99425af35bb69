"""Collection speed on HopperVelocity: the raw gymnasium env, the recipe's single-process collector (one env, and
``--num-envs`` copies stepped as one batched env), and two worker processes, all measured in one run
(training speed: ``benchmarks/bench_training.py``). Goal: the collector's overhead above the raw env under 30%
single-process.

    python -m benchmarks.bench_collection [--frames 20000] [--num-envs 32]
"""

from __future__ import annotations

import functools
import time

import gymnasium
import numpy as np
from torchrl.envs.utils import RandomPolicy

from recipes import compose_config
from torchrl_scvar.envs import make_env
from torchrl_scvar.envs.velocity import make_velocity_task
from torchrl_scvar.training.factories import make_collector
from torchrl_scvar.utils import command_line


def raw_steps_per_second(frames: int, num_envs: int = 1) -> float:
    """Random actions through the gymnasium env itself (``num_envs`` copies: a ``SyncVectorEnv`` auto-resetting on
    its own)."""
    rng = np.random.default_rng(0)
    if num_envs == 1:
        env = make_velocity_task("HopperVelocity", 1000)
        env.reset(seed=0)
        actions = rng.uniform(-1, 1, (frames, *env.action_space.shape)).astype(np.float32)
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return frames / (time.perf_counter() - start)
    env = gymnasium.vector.SyncVectorEnv([functools.partial(make_velocity_task, "HopperVelocity", 1000)] * num_envs)
    env.reset(seed=0)
    actions = rng.uniform(-1, 1, (frames // num_envs, *env.action_space.shape)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return len(actions) * num_envs / (time.perf_counter() - start)


def rollout_frames_per_second(env, steps: int) -> float:
    policy = RandomPolicy(env.action_spec)
    env.rollout(100, policy, break_when_any_done=False)
    start = time.perf_counter()
    data = env.rollout(steps, policy, break_when_any_done=False)
    return data.numel() / (time.perf_counter() - start)


def recipe_config(*overrides):
    return compose_config("sac_scvar", overrides)


def collector_frames_per_second(kind: str, frames: int, num_envs: int = 1) -> float:
    batch = 1000 // (2 * num_envs) * 2 * num_envs
    config = recipe_config(
        f"collector.kind={kind}",
        "collector.num_workers=2",
        f"collector.num_envs={num_envs}",
        f"collector.frames_per_batch={batch}",
    )
    policy = RandomPolicy(make_env("HopperVelocity", num_envs=num_envs).action_spec)
    collector = make_collector(config, policy, total_frames=(frames // batch + 1) * batch)
    iterator = iter(collector)
    next(iterator)  # workers started and warmed up
    start, collected = time.perf_counter(), 0
    for data in iterator:
        collected += data.numel()
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return collected / elapsed


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--frames", type=int, default=20000, help="frames per measurement")
    parser.add_argument("--num-envs", type=int, default=32, help="copies stepped as one batched env")
    args = parser.parse_args()
    from torchrl.envs import GymEnv

    envs = args.num_envs
    raw = raw_steps_per_second(args.frames)
    rows = [
        ("raw gymnasium HopperVelocity (VelocityCost wrapper)", raw, ""),
        (f"raw gymnasium SyncVectorEnv of {envs} copies", raw_steps_per_second(args.frames, envs), ""),
        (
            "TorchRL GymEnv('Hopper-v4').rollout, no transforms",
            rollout_frames_per_second(GymEnv("Hopper-v4"), args.frames),
            "",
        ),
        ("make_env('HopperVelocity').rollout", rollout_frames_per_second(make_env("HopperVelocity"), args.frames), ""),
        (
            f"make_env('HopperVelocity', num_envs={envs}).rollout",
            rollout_frames_per_second(make_env("HopperVelocity", num_envs=envs), args.frames // envs),
            "",
        ),
        ("recipe collector, single process", collector_frames_per_second("single", args.frames), ""),
        (
            f"recipe collector, single process, num_envs={envs}",
            collector_frames_per_second("single", args.frames, envs),
            "",
        ),
    ]
    single = rows[-2][1]
    multi = collector_frames_per_second("multi_sync", args.frames)
    rows.append(("recipe collector, 2 worker processes (multi_sync)", multi, f"{multi / single:.2f}x single"))
    for name, speed, note in rows:
        print(f"{name:<58} {speed:8.0f} frames/s  overhead above the raw env {100 * (1 - speed / raw):3.0f}%  {note}")


if __name__ == "__main__":
    main()
