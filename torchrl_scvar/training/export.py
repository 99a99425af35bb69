"""A trained agent: rebuilt from a run directory (:func:`load_run`, what the plots, the experiments and export use),
or as one weights-only file to share: the loss's tensors (actor, critics, targets, dual weight) and the run's
configuration, loadable with ``torch.load(weights_only=True)``, which runs no code.

    python -m torchrl_scvar.training.export RUN_DIR agent.pt    # the run's latest checkpoint
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from torchrl_scvar.envs import make_env
from torchrl_scvar.objectives import ALGORITHMS
from torchrl_scvar.training.checkpoint import Checkpointer
from torchrl_scvar.training.factories import make_ppo_loss, make_sac_loss
from torchrl_scvar.training.settings import resolve_settings
from torchrl_scvar.utils import command_line

__all__ = ["LoadedRun", "export_agent", "load_agent", "load_run"]


@dataclass(frozen=True)
class LoadedRun:
    """A run's agent as its latest checkpoint left it."""

    config: Any
    """The run's configuration (``config.yaml``)."""
    settings: Any
    """Its :class:`~torchrl_scvar.training.settings.Settings`."""
    loss: Any
    """The preset's loss, every network and dual weight loaded."""
    actor: Any
    """The policy, sharing the loss's actor parameters."""


def load_run(run_dir: str | os.PathLike, replay_buffer=None) -> LoadedRun:
    """The agent of ``run_dir``'s latest checkpoint (a ``CheckpointError`` if it has none); ``replay_buffer``, if
    given, is filled with the checkpoint's transitions."""
    config = OmegaConf.load(Path(run_dir) / "config.yaml")
    loss, actor, settings = _build_agent(config)
    loss.load_state_dict(Checkpointer(run_dir).load(replay_buffer=replay_buffer)["agent"]["loss"])
    return LoadedRun(config, settings, loss, actor)


def _build_agent(config):
    """``(loss, actor, settings)`` of a configuration, fresh: the preset's loss of its family."""
    settings = resolve_settings(config)
    env = make_env(config.env, num_envs=config.collector.num_envs)
    make_loss = make_sac_loss if config.algorithm in ALGORITHMS else make_ppo_loss
    loss, actor = make_loss(settings, env)
    env.close()
    return loss, actor, settings


def export_agent(run_dir: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Write the latest checkpoint's loss (every network of the agent) and the run's configuration to ``path``."""
    state = Checkpointer(run_dir).load()
    path = Path(path)
    torch.save({"config": state["config"], "loss": state["agent"]["loss"]}, path)
    return path


def load_agent(path: str | os.PathLike):
    """``(loss, actor, config)`` of an exported agent: the preset's loss rebuilt from the configuration and loaded
    with the exported tensors; ``actor`` acts in the env the configuration names."""
    exported = torch.load(path, weights_only=True)
    config = OmegaConf.create(exported["config"])
    loss, actor, _ = _build_agent(config)
    loss.load_state_dict(exported["loss"])
    return loss, actor, config


def main(argv=None) -> Path:
    parser = command_line(__doc__)
    parser.add_argument("run_dir", type=Path, help="a run directory with a checkpoint")
    parser.add_argument("path", type=Path, help="the file to write (a .pt)")
    args = parser.parse_args(argv)
    path = export_agent(args.run_dir, args.path)
    print(path)
    return path


if __name__ == "__main__":
    main()
