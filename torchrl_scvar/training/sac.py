"""The SAC-family training loop behind ``recipes/sac_scvar.py``: collect, store, update, evaluate, log, checkpoint."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.objectives import SoftUpdate

from torchrl_scvar.envs import env_info, make_env
from torchrl_scvar.modules import make_qvalue, make_sac_actor
from torchrl_scvar.objectives import ALGORITHMS, SafeSACLoss, make_safe_sac_loss
from torchrl_scvar.training.checkpoint import Checkpointer, restore_rng_state, rng_state
from torchrl_scvar.training.common import (
    ProgressBar,
    close_quietly,
    episode_statistics,
    evaluate,
    log_scalars,
    prepare_run,
    seed_everything,
    terminate_gracefully,
    trim_logs,
)
from torchrl_scvar.training.config import Number, validate_config
from torchrl_scvar.training.factories import (
    cost_threshold,
    hidden_sizes,
    make_collector,
    make_logger,
    make_replay_buffer,
    select_device,
)
from torchrl_scvar.utils import configure_cpu_allocator

__all__ = ["SAC_NUMBERS", "make_sac_agent", "make_sac_optimizer", "run", "train"]

SAC_NUMBERS = {
    "collector.init_random_frames": Number(0, integer=True),
    "replay_buffer.size": Number(1, integer=True),
    "optim.batch_size": Number(1, integer=True),
    "optim.utd_ratio": Number(0, open_low=True),
    "optim.target_update_tau": Number(0, 1, open_low=True),
}


def make_sac_agent(config: Mapping, env) -> tuple[SafeSACLoss, torch.nn.Module]:
    """The configured preset's loss (with its networks) and the actor that collects data."""
    observation_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.action_spec_unbatched
    hidden = hidden_sizes(config)
    algorithm = ALGORITHMS[config["algorithm"]]
    actor = make_sac_actor(observation_dim, action_spec, hidden, risk_level_head=algorithm.adaptive_risk_level)
    loss_config = config["loss"]
    loss = make_safe_sac_loss(
        config["algorithm"],
        actor,
        make_qvalue(observation_dim, action_spec.shape[-1], hidden),
        observation_dim=observation_dim,
        action_dim=action_spec.shape[-1],
        threshold=cost_threshold(config),
        gamma=config["gamma"],
        hidden=hidden,
        alpha=loss_config["alpha"],
        num_components=loss_config["num_components"],
        regression=loss_config["regression"],
        blend=loss_config["blend"],
        num_samples=loss_config["num_samples"],
        weight_floor=loss_config["weight_floor"],
        loc_range=tuple(loss_config["loc_range"] or (0.0, env_info(config["env"]).max_cost_return(config["gamma"]))),
        sac_kwargs={"loss_function": "l2", "alpha_init": loss_config["entropy_init"]},
    )
    return loss, actor


def make_sac_optimizer(config: Mapping, loss: SafeSACLoss) -> torch.optim.Adam:
    """One Adam over named parameter groups, each at its own learning rate (``optim.lr``): ``actor``, ``critic``
    (the reward Q's), ``cost_critic``, ``alpha`` (the entropy temperature) and ``lagrange`` (the dual weight).
    Adam adapts per parameter, so this is the same as one optimizer per group."""
    lr = config["optim"]["lr"]
    groups = [
        ("actor", list(loss.actor_network_params.values(True, True))),
        ("critic", list(loss.qvalue_network_params.values(True, True))),
        ("alpha", [loss.log_alpha]),
    ]
    if loss.constraint is not None:
        groups += [
            ("cost_critic", list(loss.constraint.cost_critic_network_params.values(True, True))),
            ("lagrange", list(loss.constraint.lagrange.parameters())),
        ]
    return torch.optim.Adam([{"params": params, "lr": lr[name], "name": name} for name, params in groups if params])


def train(config: DictConfig, run_dir: Path, resumed: bool) -> dict[str, float]:
    """Run (or continue) one training run; returns the last evaluation and the counters."""
    validate_config(config, ALGORITHMS, SAC_NUMBERS)
    configure_cpu_allocator()
    device = select_device(config.device)
    seed_everything(config.seed)
    info = env_info(config.env)
    cost_limit = info.cost_limit if config.cost_limit is None else float(config.cost_limit)
    probe = make_env(config.env, num_envs=config.collector.num_envs)
    loss, actor = make_sac_agent(config, probe)
    probe.close()
    loss = loss.to(device)
    optimizer = make_sac_optimizer(config, loss)
    updater = SoftUpdate(loss, tau=config.optim.target_update_tau)
    buffer = make_replay_buffer(config, run_dir)
    checkpointer = Checkpointer(run_dir, keep=config.checkpoint.keep)
    counters = {
        "frames": 0,
        "updates": 0,
        "next_eval": config.eval.interval_frames,
        "next_checkpoint": config.checkpoint.interval_frames,
    }
    if resumed and checkpointer.latest() is not None:
        state = checkpointer.load(buffer)
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        restore_rng_state(state["rng"])
        counters = state["counters"]
        trim_logs(run_dir, counters["frames"])
    logger = make_logger(config, run_dir)
    total = config.collector.total_frames
    warmup = max(0, config.collector.init_random_frames - counters["frames"])
    collector = make_collector(config, actor, total_frames=total - counters["frames"], init_random_frames=warmup)
    progress = ProgressBar(total, counters["frames"], config.progress_bar)
    evaluation: dict[str, float] = {}

    def save() -> None:
        state = {
            "loss": loss.state_dict(),
            "optimizer": optimizer.state_dict(),
            "rng": rng_state(),
            "counters": dict(counters),
            "config": OmegaConf.to_container(config),
        }
        checkpointer.save(state, counters["frames"], buffer)

    start = time.perf_counter()
    interrupted = False
    try:
        with terminate_gracefully():
            for data in collector:
                batch_frames = data.numel()
                counters["frames"] += batch_frames
                buffer.extend(data.reshape(-1))
                out = None
                if counters["frames"] > config.collector.init_random_frames:
                    for _ in range(max(1, round(config.optim.utd_ratio * batch_frames))):
                        out = loss(buffer.sample().to(device))
                        optimizer.zero_grad(set_to_none=True)
                        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
                        optimizer.step()
                        updater.step()
                        counters["updates"] += 1
                    collector.update_policy_weights_()
                frames = counters["frames"]
                statistics = episode_statistics(data, cost_limit)
                log_scalars(logger, "train", statistics, frames)
                log_scalars(
                    logger,
                    "train",
                    {"fps": frames / (time.perf_counter() - start), "updates": counters["updates"]},
                    frames,
                )
                if out is not None:
                    log_scalars(logger, "loss", out.detach(), frames)
                if frames >= counters["next_eval"]:
                    evaluation = evaluate(config, actor, config.eval.episodes, config.seed + 10_000 + frames)
                    log_scalars(logger, "eval", evaluation, frames)
                    counters["next_eval"] += config.eval.interval_frames
                if frames >= counters["next_checkpoint"]:
                    save()
                    counters["next_checkpoint"] += config.checkpoint.interval_frames
                progress.update(
                    batch_frames,
                    reward=statistics.get("episode_reward"),
                    cost=statistics.get("episode_cost"),
                    kappa=None if out is None or "kappa" not in out.keys() else out["kappa"].item(),
                )
    except KeyboardInterrupt:
        interrupted = True
    finally:
        close_quietly(collector, progress)
    save()
    if not evaluation or interrupted:
        evaluation = evaluate(config, actor, config.eval.episodes, config.seed + 10_000 + counters["frames"])
        log_scalars(logger, "eval", evaluation, counters["frames"])
    return {**evaluation, **{k: float(v) for k, v in counters.items()}, "interrupted": float(interrupted)}


def run(config: DictConfig, overrides: Sequence[str] = ()) -> dict[str, float]:
    """The recipe's entry point: check the configuration, resolve the run directory (and a resume), then
    :func:`train`."""
    if not config.resume:
        validate_config(config, ALGORITHMS, SAC_NUMBERS)
    config, run_dir, resumed = prepare_run(config, overrides)
    return train(config, run_dir, resumed)
