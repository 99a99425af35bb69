"""The PPO-family learner behind ``recipes/ppo_scvar.py`` (GMM-SPPO, PPO-Lag, CVaR-PPO, PPO), on the loop the SAC
recipe uses."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig

from torchrl_scvar.envs import env_info
from torchrl_scvar.modules import make_actor, make_value
from torchrl_scvar.objectives import PPO_ALGORITHMS, SafePPOLoss, make_safe_ppo_loss
from torchrl_scvar.training.config import Number
from torchrl_scvar.training.factories import constraint_options, cost_threshold, hidden_sizes, make_optimizer
from torchrl_scvar.training.loop import LossAgent, run_recipe

__all__ = ["PPO_NUMBERS", "PPOAgent", "make_ppo_agent", "make_ppo_optimizer", "run"]

PPO_NUMBERS = {
    "loss.clip_epsilon": Number(0, 1, open_low=True),
    "loss.gae_lambda": Number(0, 1),
    "loss.entropy_coeff": Number(0),
    "loss.critic_coeff": Number(0),
    "optim.num_epochs": Number(1, integer=True),
    "optim.minibatch_size": Number(1, integer=True),
    "optim.max_grad_norm": Number(0, open_low=True),
    "optim.target_update_tau": Number(0, 1, open_low=True),
}


def make_ppo_agent(config: Mapping, env) -> tuple[SafePPOLoss, torch.nn.Module]:
    """The configured PPO preset's loss (with its networks) and the actor that collects data."""
    observation_dim = env.observation_spec["observation"].shape[-1]
    hidden = hidden_sizes(config)
    actor = make_actor(observation_dim, env.action_spec_unbatched, hidden, return_log_prob=True)
    loss_config = config["loss"]
    info = env_info(config["env"])
    loss = make_safe_ppo_loss(
        config["algorithm"],
        actor,
        make_value(observation_dim, hidden),
        observation_dim=observation_dim,
        threshold=cost_threshold(config),
        gamma=config["gamma"],
        gae_lambda=loss_config["gae_lambda"],
        dual_signal=loss_config["dual_signal"],
        cost_limit=info.cost_limit if config["cost_limit"] is None else float(config["cost_limit"]),
        ppo_kwargs={
            "clip_epsilon": loss_config["clip_epsilon"],
            "entropy_coeff": loss_config["entropy_coeff"],
            "critic_coeff": loss_config["critic_coeff"],
            "loss_critic_type": "l2",
        },
        **constraint_options(config),
    )
    return loss, actor


def make_ppo_optimizer(config: Mapping, loss: SafePPOLoss) -> torch.optim.Adam:
    """Adam over the groups ``actor``, ``critic`` (the reward value) and, with a constraint, ``cost_critic`` and
    ``lagrange``, each at its ``optim.lr``."""
    groups = [
        ("actor", list(loss.actor_network_params.values(True, True))),
        ("critic", list(loss.critic_network_params.values(True, True))),
    ]
    return make_optimizer(config, groups, loss)


class PPOAgent(LossAgent):
    """On-policy learner: each collected batch gets its advantages (reward GAE and, with a constraint, cost GAE
    over the risk value) and ``optim.num_epochs`` passes of shuffled minibatches (gradients clipped to
    ``optim.max_grad_norm``); nothing is kept between batches."""

    def __init__(self, config: DictConfig, run_dir: Path) -> None:
        super().__init__(config, make_ppo_agent, make_ppo_optimizer, max_grad_norm=config.optim.max_grad_norm)
        self.num_epochs, self.minibatch_size = config.optim.num_epochs, config.optim.minibatch_size

    def process(self, data, frames: int):
        data = self.loss.compute_advantages(data.to(self.device)).reshape(-1)
        for _ in range(self.num_epochs):
            for indices in torch.randperm(data.numel(), device=self.device).split(self.minibatch_size):
                out = self.step(data[indices])
        return out


def run(config: DictConfig, overrides: Sequence[str] = ()) -> dict[str, float]:
    """The PPO recipe's entry point (:func:`~torchrl_scvar.training.loop.run_recipe`)."""
    return run_recipe(config, overrides, PPO_ALGORITHMS, PPO_NUMBERS, PPOAgent)
