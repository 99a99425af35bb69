"""Pieces of a run (:class:`~torchrl_scvar.training.run.Run`): evaluation, episode statistics, logging, safe stops
and the progress bar."""

from __future__ import annotations

import random
import signal
import sys
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_scvar.envs import make_env

__all__ = [
    "ProgressBar",
    "episode_statistics",
    "evaluate",
    "log_scalars",
    "seed_everything",
    "stop_at_safe_points",
    "stop_requested",
    "trim_logs",
]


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


def evaluate(settings, policy, episodes: int, seed: int) -> dict[str, float]:
    """Deterministic test episodes on a fresh env: mean episode reward and cost, and the cost-limit violation rate
    (``settings``: the run's :class:`~torchrl_scvar.training.config.Settings`, for its horizon and cost limit). The
    batched RiskToy env runs all episodes at once; other envs run them one after another."""
    config, horizon, cost_limit = settings.config, settings.horizon, settings.cost_limit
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
    turns any exception raised in it into a RuntimeError): the first one is remembered, :func:`stop_requested`
    tells the loop at its next safe point (between gradient steps and between batches), and the run stops there and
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


def stop_requested() -> bool:
    """Whether a stop was requested inside :func:`stop_at_safe_points`."""
    return bool(_stop_requests)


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
