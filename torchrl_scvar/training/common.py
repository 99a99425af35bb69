"""What the SAC and PPO recipes share: run directories and resume, evaluation, episode statistics, logging and the
progress bar."""

from __future__ import annotations

import random
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_scvar.envs import env_info, make_env

__all__ = [
    "ProgressBar",
    "launch",
    "episode_statistics",
    "evaluate",
    "log_scalars",
    "prepare_run",
    "seed_everything",
    "safe_point",
    "stop_at_safe_points",
    "trim_logs",
]

CONFIG_FILE = "config.yaml"


def prepare_run(config: DictConfig, overrides: Sequence[str] = ()) -> tuple[DictConfig, Path, bool]:
    """The run's configuration and directory, and whether it resumes.

    With ``resume=<run dir>`` the configuration stored in that directory is used, with this invocation's
    command-line overrides (but ``resume``) on top; otherwise the directory is ``run_dir`` or
    ``runs/<algorithm>-<env>-s<seed>-<time>``, and the configuration is stored there.
    """
    if config.resume:
        run_dir = Path(config.resume)
        stored = run_dir / CONFIG_FILE
        if not stored.is_file():
            raise FileNotFoundError(f"resume={config.resume!r}: no {CONFIG_FILE} there; is it a run directory?")
        config = OmegaConf.merge(
            OmegaConf.load(stored), OmegaConf.from_dotlist([o for o in overrides if not o.startswith("resume=")])
        )
        config.resume = str(run_dir)
        return config, run_dir, True
    name = f"{config.algorithm}-{config.env}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = Path(config.run_dir) if config.run_dir else Path("runs") / name
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(config, run_dir / CONFIG_FILE)
    return config, run_dir, False


def launch(run, config: DictConfig) -> None:
    """What a recipe's ``main`` does: :func:`run` the configuration with the command-line overrides; a bad
    configuration exits with its message (no traceback), a finished run prints its summary."""
    import sys

    from hydra.core.hydra_config import HydraConfig

    from torchrl_scvar.training.config import ConfigError

    try:
        summary = run(config, HydraConfig.get().overrides.task)
    except ConfigError as error:
        sys.exit(str(error))
    print(" ".join(f"{key}={value:.4g}" for key, value in summary.items()))


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def trim_logs(run_dir: Path, frames: int) -> None:
    """Drop the CSV log rows after ``frames`` (written after the checkpoint a resumed run restarts from), so the
    logs of a resumed run count every frame once."""
    for path in (run_dir / "logs").rglob("*.csv"):
        rows = [line for line in path.read_text().splitlines() if line and float(line.split(",")[0]) <= frames]
        path.write_text("".join(f"{row}\n" for row in rows))


def episode_statistics(data: TensorDictBase, cost_limit: float) -> dict[str, float]:
    """Mean episode reward and cost, and the fraction of episodes over the cost limit, of the episodes that end in
    ``data`` (empty if none does)."""
    done = data.get(("next", "done"))
    if not bool(done.any()):
        return {}
    reward = data.get(("next", "episode_reward"))[done]
    cost = data.get(("next", "episode_cost"))[done]
    return {
        "episode_reward": reward.mean().item(),
        "episode_cost": cost.mean().item(),
        "violation_rate": (cost > cost_limit).float().mean().item(),
        "episodes": float(done.sum().item()),
    }


def _take(next_data: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    """``next_data[..., index]`` for each copy: ``next_data`` is ``[*copies, time]``, ``index`` ``[*copies]``."""
    flat = next_data.reshape(-1, next_data.shape[-1])
    rows = torch.arange(flat.shape[0])
    return flat[rows, index.reshape(-1)]


def evaluate(config: Mapping, policy, episodes: int, seed: int) -> dict[str, float]:
    """Deterministic test episodes on a fresh env: mean episode reward and cost, and the cost-limit violation rate.
    The batched RiskToy env runs all episodes at once; other envs run them one after another."""
    info = env_info(config["env"])
    horizon = info.horizon if config["horizon"] is None else int(config["horizon"])
    cost_limit = info.cost_limit if config["cost_limit"] is None else float(config["cost_limit"])
    batched = config["env"] == "RiskToy"
    env = make_env(config["env"], seed=seed, device=config["env_device"], num_envs=episodes if batched else 1)
    ends = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(1 if batched else episodes):
            data = env.rollout(horizon, policy, break_when_any_done=not batched, break_when_all_done=batched)
            if not batched:
                data = data.unsqueeze(0)
            ends.append(_take(data.get("next"), data.get(("next", "done"))[..., 0].float().argmax(-1)))
    env.close()
    last = torch.cat(ends)
    cost = last.get("episode_cost")
    return {
        "episode_reward": last.get("episode_reward").mean().item(),
        "episode_cost": cost.mean().item(),
        "violation_rate": (cost > cost_limit).float().mean().item(),
    }


def log_scalars(logger, prefix: str, values: Mapping, step: int) -> None:
    """Log every entry of ``values`` under ``prefix/``; a vector entry becomes one scalar per element."""
    for key, value in values.items():
        if isinstance(value, torch.Tensor) and value.numel() > 1:
            for index, element in enumerate(value.flatten().tolist()):
                logger.log_scalar(f"{prefix}/{key}/{index}", element, step=step)
        else:
            logger.log_scalar(f"{prefix}/{key}", float(value), step=step)


_stop_requests: list[int] = []


@contextmanager
def stop_at_safe_points():
    """Within the block SIGINT (Ctrl-C) and SIGTERM (a scheduler's stop) do not raise where they land, which can be
    the middle of an optimizer step or a replay-buffer write (or inside tensordict's ``to_module`` context, which
    turns any exception raised in it into a RuntimeError): the first one is remembered, and :func:`safe_point`
    raises KeyboardInterrupt at the next safe point (between gradient steps and between batches), so the run
    checkpoints a consistent state. A second signal raises at once. (kill -9 cannot be caught: the last checkpoint
    is what survives.)"""

    def request_stop(signum, frame):
        if _stop_requests:
            raise KeyboardInterrupt
        _stop_requests.append(signum)
        name = signal.Signals(signum).name
        print(f"{name}: stopping at the next safe point (send it again to stop now).", file=sys.stderr)

    previous = {signum: signal.signal(signum, request_stop) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        _stop_requests.clear()


def safe_point() -> None:
    """Raise KeyboardInterrupt if a stop was requested inside :func:`stop_at_safe_points`."""
    if _stop_requests:
        raise KeyboardInterrupt


class ProgressBar:
    """tqdm over frames: frames/s, recent episode reward and cost, and kappa."""

    def __init__(self, total: int, initial: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, disable=not enabled, unit="frames", dynamic_ncols=True)
        self.recent: dict[str, float] = {}

    def update(self, frames: int, **values: float) -> None:
        self.recent.update({k: v for k, v in values.items() if v is not None})
        self.bar.set_postfix({k: f"{v:.3g}" for k, v in self.recent.items()}, refresh=False)
        self.bar.update(frames)

    def close(self) -> None:
        self.bar.close()


def close_quietly(*objects) -> None:
    for item in objects:
        with _suppressed():
            item.shutdown() if hasattr(item, "shutdown") else item.close()


@contextmanager
def _suppressed():
    try:
        yield
    except Exception:  # noqa: BLE001 - shutting down: the run's own error matters more
        pass
