"""The training loop the SAC and PPO recipes share: collect, hand each batch to the agent, evaluate, log, checkpoint.

An agent (:class:`~torchrl_scvar.training.sac.SACAgent`, :class:`~torchrl_scvar.training.ppo.PPOAgent`) owns the
loss, the optimizer and whatever it keeps between batches (a replay buffer); the loop owns the collector, the
counters, the logs and the checkpoints.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.objectives import SoftUpdate

from torchrl_scvar.envs import env_info, make_env
from torchrl_scvar.training.checkpoint import Checkpointer, restore_rng_state, rng_state
from torchrl_scvar.training.common import (
    ProgressBar,
    close_quietly,
    episode_statistics,
    evaluate,
    log_scalars,
    prepare_run,
    safe_point,
    seed_everything,
    stop_at_safe_points,
    trim_logs,
)
from torchrl_scvar.training.config import validate_config
from torchrl_scvar.training.factories import make_collector, make_logger, select_device
from torchrl_scvar.utils import configure_cpu_allocator

__all__ = ["Agent", "LossAgent", "run_recipe", "run_training"]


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


class LossAgent:
    """What the agents share: the preset's loss and its networks (built with ``make_agent(config, env)`` on a probe
    of the env, then moved to ``config.device``), one optimizer (``make_optimizer(config, loss)``), a soft updater of
    every target, and :meth:`step`, one gradient step of the sum of the ``loss_*`` terms."""

    init_random_frames = 0
    replay_buffer = None

    def __init__(self, config: DictConfig, make_agent, make_optimizer, max_grad_norm: float | None = None) -> None:
        self.device = select_device(config.device)
        probe = make_env(config.env, num_envs=config.collector.num_envs)
        self.loss, self.actor = make_agent(config, probe)
        probe.close()
        self.loss = self.loss.to(self.device)
        self.optimizer = make_optimizer(config, self.loss)
        has_targets = any(name.startswith("target_") for name, _ in self.loss.named_children())
        self.updater = SoftUpdate(self.loss, tau=config.optim.target_update_tau) if has_targets else None
        self.max_grad_norm = max_grad_norm
        self.updates = 0

    def step(self, batch):
        safe_point()
        out = self.loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        if self.max_grad_norm is not None:
            parameters = [p for group in self.optimizer.param_groups for p in group["params"]]
            torch.nn.utils.clip_grad_norm_(parameters, self.max_grad_norm)
        self.optimizer.step()
        if self.updater is not None:
            self.updater.step()
        self.updates += 1
        return out

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = state["updates"]


def run_recipe(config: DictConfig, overrides, algorithms, numbers, make_learner) -> dict[str, float]:
    """A recipe's entry point: check the configuration (before any work), resolve the run directory and a resume,
    then :func:`run_training` with the agent ``make_learner(config, run_dir)``."""
    if not config.resume:
        validate_config(config, algorithms, numbers)
    config, run_dir, resumed = prepare_run(config, overrides)
    validate_config(config, algorithms, numbers)
    configure_cpu_allocator()
    seed_everything(config.seed)
    return run_training(config, run_dir, resumed, make_learner(config, run_dir))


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
        with stop_at_safe_points():
            for data in collector:
                safe_point()  # a stop requested during collection: the batch is dropped, not counted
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
                safe_point()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        close_quietly(collector, progress)
    save()
    if not evaluation or interrupted:
        evaluation = test()
    return {**evaluation, **{k: float(v) for k, v in counters.items()}, "interrupted": float(interrupted)}
