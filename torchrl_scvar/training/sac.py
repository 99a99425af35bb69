"""The SAC-family training loop behind ``recipes/sac_scvar.py``: collect, store, update, evaluate, log, checkpoint."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig

from torchrl_scvar.modules import make_actor, make_qvalue
from torchrl_scvar.objectives import ALGORITHMS, SafeSACLoss, make_safe_sac_loss
from torchrl_scvar.training.config import Number
from torchrl_scvar.training.factories import (
    constraint_options,
    cost_threshold,
    hidden_sizes,
    make_optimizer,
    make_replay_buffer,
)
from torchrl_scvar.training.loop import LossAgent, run_recipe

__all__ = ["SAC_NUMBERS", "SACAgent", "make_sac_agent", "make_sac_optimizer", "run"]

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
    actor = make_actor(observation_dim, action_spec, hidden, risk_level_head=algorithm.adaptive_risk_level)
    loss = make_safe_sac_loss(
        config["algorithm"],
        actor,
        make_qvalue(observation_dim, action_spec.shape[-1], hidden),
        observation_dim=observation_dim,
        action_dim=action_spec.shape[-1],
        threshold=cost_threshold(config),
        gamma=config["gamma"],
        sac_kwargs={"loss_function": "l2", "alpha_init": config["loss"]["entropy_init"]},
        **constraint_options(config),
    )
    return loss, actor


def make_sac_optimizer(config: Mapping, loss: SafeSACLoss) -> torch.optim.Adam:
    """Adam over the groups ``actor``, ``critic`` (the reward Q's), ``alpha`` (the entropy temperature) and, with a
    constraint, ``cost_critic`` and ``lagrange``, each at its ``optim.lr``."""
    groups = [
        ("actor", list(loss.actor_network_params.values(True, True))),
        ("critic", list(loss.qvalue_network_params.values(True, True))),
        ("alpha", [loss.log_alpha]),
    ]
    return make_optimizer(config, groups, loss)


class SACAgent(LossAgent):
    """The SAC-family learner: a replay buffer and ``optim.utd_ratio`` updates per collected frame (after the
    warm-up), each a step of every ``loss_*`` term of the preset's :class:`~torchrl_scvar.objectives.SafeSACLoss`
    followed by a soft update of every target."""

    def __init__(self, config: DictConfig, run_dir: Path) -> None:
        super().__init__(config, make_sac_agent, make_sac_optimizer)
        self.replay_buffer = make_replay_buffer(config, run_dir)
        self.init_random_frames = config.collector.init_random_frames
        self.utd_ratio = config.optim.utd_ratio

    def process(self, data, frames: int):
        self.replay_buffer.extend(data.reshape(-1))
        if frames <= self.init_random_frames:
            return None
        for _ in range(max(1, round(self.utd_ratio * data.numel()))):
            out = self.step(self.replay_buffer.sample().to(self.device))
        return out


def run(config: DictConfig, overrides: Sequence[str] = ()) -> dict[str, float]:
    """The SAC recipe's entry point (:func:`~torchrl_scvar.training.loop.run_recipe`)."""
    return run_recipe(config, overrides, ALGORITHMS, SAC_NUMBERS, SACAgent)
