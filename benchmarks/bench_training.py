"""The recipe's training speed against its floor, and the checkpoint's size, on HopperVelocity, in one run.

- floor: one update of the preset (Hopper-sized batch 256, 256x256 networks) plus one env step of the actor, the
  least a UTD-1 loop can cost per frame;
- the recipe: ``recipes/sac_scvar.py`` on HopperVelocity, frames/s after the random warm-up (the rate its progress
  bar and ``train/fps`` report), with the same threads;
- checkpoints: the size of a checkpoint at a few frame counts (only the filled part of the replay buffer is saved).

Target (issue 11): the recipe at >= 0.9x its floor.

    python -m benchmarks.bench_training [--algorithm gmm_ssac] [--threads 1] [--train-frames 3000]
"""

from __future__ import annotations

import statistics
import tempfile
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from benchmarks._timing import make_sac_update, median_ms
from recipes import compose_config
from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor
from torchrl_scvar.training.checkpoint import Checkpointer
from torchrl_scvar.training.plot import read_scalar
from torchrl_scvar.utils import command_line, configure_cpu_allocator


def recipe_config(*overrides):
    return compose_config("sac_scvar", overrides)


def env_step_with_actor_ms(steps: int = 2000) -> float:
    """Wall time of one HopperVelocity step with the actor choosing the action (random exploration)."""
    env = make_env("HopperVelocity", seed=0)
    actor = make_actor(11, env.action_spec_unbatched)
    state = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(100):
            state = env.step_and_maybe_reset(actor(state))[1]
        start = time.perf_counter()
        for _ in range(steps):
            state = env.step_and_maybe_reset(actor(state))[1]
    return (time.perf_counter() - start) / steps * 1e3


def recipe_frames_per_second(algorithm: str, frames: int, threads: int) -> float:
    from recipes.sac_scvar import train

    with tempfile.TemporaryDirectory() as run_dir:
        train(
            recipe_config(
                f"algorithm={algorithm}",
                f"run_dir={run_dir}/run",
                f"threads={threads}",
                f"collector.total_frames={frames}",
                "collector.frames_per_batch=500",
                "collector.init_random_frames=1000",
                f"eval.interval_frames={frames}",
                "eval.episodes=1",
                f"checkpoint.interval_frames={frames}",
                "replay_buffer.size=100000",
                "progress_bar=false",
            )
        )
        _, fps = read_scalar(f"{run_dir}/run", "train/fps")
    return float(fps[-1])


def checkpoint_megabytes(frames: int) -> float:
    """The size of a gmm_ssac checkpoint (networks, Adam, the replay buffer's filled part) after ``frames``
    HopperVelocity transitions of random actions."""
    from torchrl_scvar.training.factories import make_optimizer, make_replay_buffer, make_sac_loss
    from torchrl_scvar.training.settings import resolve_settings

    env = make_env("HopperVelocity", seed=0, num_envs=50)
    with tempfile.TemporaryDirectory() as run_dir:
        config = recipe_config(f"run_dir={run_dir}", "replay_buffer.size=1000000")
        loss, _ = make_sac_loss(resolve_settings(config), env)
        buffer = make_replay_buffer(config, run_dir)
        while len(buffer) < frames:
            buffer.extend(env.rollout(min(1000, (frames - len(buffer)) // 50), break_when_any_done=False).reshape(-1))
        state = {"agent": {"loss": loss.state_dict(), "optimizer": make_optimizer(config, loss).state_dict()}}
        path = Checkpointer(run_dir).save(state, frames, buffer)
        return sum(file.stat().st_size for file in path.iterdir()) / 2**20


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--algorithm", default="gmm_ssac", help="the preset")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads")
    parser.add_argument("--train-frames", type=int, default=3000, help="frames timed after the warm-up")
    parser.add_argument(
        "--checkpoint-frames",
        type=int,
        nargs="*",
        default=[5000, 100000],
        help="replay sizes whose checkpoint is measured",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    configure_cpu_allocator()
    update_ms = median_ms(make_sac_update(args.algorithm, torch.device("cpu")), torch.device("cpu"), repeats=100)[0]
    step_ms = statistics.median(env_step_with_actor_ms() for _ in range(3))
    floor = 1e3 / (update_ms + step_ms)
    fps = recipe_frames_per_second(args.algorithm, args.train_frames, args.threads)
    print(f"# CPU, {args.threads} thread(s), torch {torch.__version__}; wall time")
    print(f"{args.algorithm}: one update {update_ms:.2f} ms + one env step with the actor {step_ms:.2f} ms")
    print(f"floor {floor:.1f} frames/s; recipe after warm-up {fps:.1f} frames/s = {fps / floor:.2f}x the floor")
    for frames in args.checkpoint_frames:
        print(f"checkpoint after {frames} HopperVelocity frames: {checkpoint_megabytes(frames):.1f} MB")


if __name__ == "__main__":
    main()
