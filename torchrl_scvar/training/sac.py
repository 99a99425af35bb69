"""The SAC-family training loop behind ``recipes/sac_scvar.py``: collect, store, update, evaluate, log, checkpoint."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig
from torchrl.objectives import SoftUpdate

from torchrl_scvar.envs import env_info, make_env
from torchrl_scvar.modules import make_actor, make_qvalue
from torchrl_scvar.objectives import ALGORITHMS, SafeSACLoss, make_safe_sac_loss
from torchrl_scvar.training.common import prepare_run, seed_everything
from torchrl_scvar.training.config import Number, validate_config
from torchrl_scvar.training.factories import cost_threshold, hidden_sizes, make_replay_buffer, select_device
from torchrl_scvar.training.loop import run_training
from torchrl_scvar.utils import configure_cpu_allocator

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


class SACAgent:
    """The SAC-family learner: a replay buffer and ``optim.utd_ratio`` updates per collected frame (after the
    warm-up), each a step of every ``loss_*`` term of the preset's :class:`~torchrl_scvar.objectives.SafeSACLoss`
    followed by a soft update of every target."""

    def __init__(self, config: DictConfig, run_dir: Path) -> None:
        self.device = select_device(config.device)
        probe = make_env(config.env, num_envs=config.collector.num_envs)
        self.loss, self.actor = make_sac_agent(config, probe)
        probe.close()
        self.loss = self.loss.to(self.device)
        self.optimizer = make_sac_optimizer(config, self.loss)
        self.updater = SoftUpdate(self.loss, tau=config.optim.target_update_tau)
        self.replay_buffer = make_replay_buffer(config, run_dir)
        self.init_random_frames = config.collector.init_random_frames
        self.utd_ratio = config.optim.utd_ratio
        self.updates = 0

    def process(self, data, frames: int):
        self.replay_buffer.extend(data.reshape(-1))
        if frames <= self.init_random_frames:
            return None
        for _ in range(max(1, round(self.utd_ratio * data.numel()))):
            out = self.loss(self.replay_buffer.sample().to(self.device))
            self.optimizer.zero_grad(set_to_none=True)
            sum(value for key, value in out.items() if key.startswith("loss_")).backward()
            self.optimizer.step()
            self.updater.step()
            self.updates += 1
        return out

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = state["updates"]


def run(config: DictConfig, overrides: Sequence[str] = ()) -> dict[str, float]:
    """The recipe's entry point: check the configuration, resolve the run directory (and a resume), then
    :func:`train`."""
    if not config.resume:
        validate_config(config, ALGORITHMS, SAC_NUMBERS)
    config, run_dir, resumed = prepare_run(config, overrides)
    validate_config(config, ALGORITHMS, SAC_NUMBERS)
    configure_cpu_allocator()
    seed_everything(config.seed)
    return run_training(config, run_dir, resumed, SACAgent(config, run_dir))
