"""The training loop the SAC and PPO recipes share: collect, hand each batch to the agent, evaluate, log, checkpoint.

An agent (:class:`~torchrl_scvar.training.sac.SACAgent`, :class:`~torchrl_scvar.training.ppo.PPOAgent`) owns the
loss, the optimizer and whatever it keeps between batches (a replay buffer); the loop owns the collector, the
counters, the logs and the checkpoints.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

from omegaconf import DictConfig, OmegaConf

from torchrl_scvar.envs import env_info
from torchrl_scvar.training.checkpoint import Checkpointer, restore_rng_state, rng_state
from torchrl_scvar.training.common import (
    ProgressBar,
    close_quietly,
    episode_statistics,
    evaluate,
    log_scalars,
    terminate_gracefully,
    trim_logs,
)
from torchrl_scvar.training.factories import make_collector, make_logger

__all__ = ["Agent", "run_training"]


class Agent(Protocol):
    actor: Any
    """The policy the collector acts with (and the evaluation, deterministically)."""
    init_random_frames: int
    """Frames collected with random actions before the agent's own (0 for on-policy agents)."""
    replay_buffer: Any
    """Checkpointed with the agent, or None."""
    updates: int
    """Gradient steps taken so far."""

    def process(self, data, frames: int):
        """Learn from one collected batch; returns the last loss output (None if no update ran)."""

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


def run_training(config: DictConfig, run_dir: Path, resumed: bool, agent: Agent) -> dict[str, float]:
    """Run (or continue from the latest checkpoint) a training run; returns the last evaluation and the counters."""
    info = env_info(config.env)
    cost_limit = info.cost_limit if config.cost_limit is None else float(config.cost_limit)
    checkpointer = Checkpointer(run_dir, keep=config.checkpoint.keep)
    counters = {
        "frames": 0,
        "next_eval": config.eval.interval_frames,
        "next_checkpoint": config.checkpoint.interval_frames,
    }
    if resumed and checkpointer.latest() is not None:
        state = checkpointer.load(agent.replay_buffer)
        agent.load_state_dict(state["agent"])
        restore_rng_state(state["rng"])
        counters = state["counters"]
        trim_logs(run_dir, counters["frames"])
    logger = make_logger(config, run_dir)
    total = config.collector.total_frames
    collector = make_collector(
        config,
        agent.actor,
        total_frames=total - counters["frames"],
        init_random_frames=max(0, agent.init_random_frames - counters["frames"]),
    )
    progress = ProgressBar(total, counters["frames"], config.progress_bar)

    def save() -> None:
        state = {
            "agent": agent.state_dict(),
            "rng": rng_state(),
            "counters": dict(counters),
            "config": OmegaConf.to_container(config),
        }
        checkpointer.save(state, counters["frames"], agent.replay_buffer)

    def test() -> dict[str, float]:
        result = evaluate(config, agent.actor, config.eval.episodes, config.seed + 10_000 + counters["frames"])
        log_scalars(logger, "eval", result, counters["frames"])
        return result

    evaluation: dict[str, float] = {}
    start, start_frames, interrupted = time.perf_counter(), counters["frames"], False
    try:
        with terminate_gracefully():
            for data in collector:
                counters["frames"] += data.numel()
                frames = counters["frames"]
                out = agent.process(data, frames)
                if out is not None:
                    collector.update_policy_weights_()
                    log_scalars(logger, "loss", out.detach(), frames)
                statistics = episode_statistics(data, cost_limit)
                log_scalars(logger, "train", statistics, frames)
                speed = (frames - start_frames) / (time.perf_counter() - start)
                log_scalars(logger, "train", {"fps": speed, "updates": agent.updates}, frames)
                if frames >= counters["next_eval"]:
                    evaluation = test()
                    counters["next_eval"] += config.eval.interval_frames
                if frames >= counters["next_checkpoint"]:
                    save()
                    counters["next_checkpoint"] += config.checkpoint.interval_frames
                kappa = out.get("kappa", None) if out is not None else None
                progress.update(
                    data.numel(),
                    reward=statistics.get("episode_reward"),
                    cost=statistics.get("episode_cost"),
                    kappa=None if kappa is None else kappa.item(),
                )
    except KeyboardInterrupt:
        interrupted = True
    finally:
        close_quietly(collector, progress)
    save()
    if not evaluation or interrupted:
        evaluation = test()
    return {**evaluation, **{k: float(v) for k, v in counters.items()}, "interrupted": float(interrupted)}
