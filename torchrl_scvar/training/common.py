"""Pieces of a run (:class:`~torchrl_scvar.training.run.Run`): evaluation, episode statistics, logging, safe stops
and the progress bar."""

from __future__ import annotations

import random
import signal
import sys
import time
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
    "TrainingClock",
    "episode_statistics",
    "evaluate",
    "log_scalars",
    "read_log_csv",
    "seed_everything",
    "stop_at_safe_points",
    "stop_requested",
    "trim_logs",
]


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def read_log_csv(path: Path) -> np.ndarray:
    """The ``(frames, value)`` rows ``[N, 2]`` of one CSV log, its header line (``frames,<name>``) left out; empty
    where the file is missing (a scalar never logged)."""
    if not Path(path).is_file():
        return np.empty((0, 2))
    lines = [line for line in Path(path).read_text().splitlines() if line and not line.startswith("frames,")]
    return np.array([[float(field) for field in line.split(",")[:2]] for line in lines]).reshape(-1, 2)


def trim_logs(run_dir: Path, frames: int) -> None:
    """Drop the CSV log rows after ``frames`` (written after the checkpoint a resumed run restarts from), so the
    logs of a resumed run count every frame once; headers stay."""
    for path in (run_dir / "logs").rglob("*.csv"):
        lines = [line for line in path.read_text().splitlines() if line]
        kept = [line for line in lines if line.startswith("frames,") or float(line.split(",")[0]) <= frames]
        path.write_text("".join(f"{line}\n" for line in kept))


def episode_statistics(data: TensorDictBase, cost_limit: float) -> dict[str, float]:
    """Mean episode reward and cost, and the fraction of episodes over the cost limit, of the episodes that end in
    ``data`` (empty if none does)."""
    done = data.get(("next", "done"), None)
    if done is None or not bool(done.any()):  # None: no new frames (the updates a stop left owed)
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


def evaluate(
    settings, policy, episodes: int, seed: int, exploration: ExplorationType = ExplorationType.DETERMINISTIC
) -> dict[str, float]:
    """Test episodes on a fresh env, the policy acting as ``exploration`` says (deterministic: the test policy;
    random: the training policy): mean episode reward, cost and length, the cost-limit violation rate, and the fall
    rate, the share of episodes that terminated before the time limit (a fall ends the episode's cost, so an agent
    can look safe by falling). ``settings``: the run's :class:`~torchrl_scvar.training.config.Settings`, for its
    horizon and cost limit. The batched toy envs run all episodes at once; other envs one after another."""
    config, horizon, cost_limit = settings.config, settings.horizon, settings.cost_limit
    batched = settings.env.family == "toy"
    env = make_env(config["env"], seed=seed, device=config["env_device"], num_envs=episodes if batched else 1)
    ends, lengths = [], []
    with torch.no_grad(), set_exploration_type(exploration):
        for _ in range(1 if batched else episodes):
            data = env.rollout(horizon, policy, break_when_any_done=not batched, break_when_all_done=batched)
            if not batched:
                data = data.unsqueeze(0)
            end = data.get(("next", "done"))[..., 0].float().argmax(-1)
            ends.append(_take(data.get("next"), end))
            lengths.append(end.reshape(-1) + 1)
    env.close()
    last, length = torch.cat(ends), torch.cat(lengths).float()
    cost = last.get("episode_cost")
    fell = last.get("terminated").reshape(-1) & (length < horizon)
    return {
        "episode_reward": last.get("episode_reward").mean().item(),
        "episode_cost": cost.mean().item(),
        "violation_rate": (cost > cost_limit).float().mean().item(),
        "episode_length": length.mean().item(),
        "fall_rate": fell.float().mean().item(),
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


class TrainingClock:
    """Frames/s and updates/s of the training phase alone: the random warm-up (no updates, so several times faster)
    is timed as its own phase and never mixed into the training rates or the ETA, and neither is the first batch of
    updates in each process, which compiles (a resumed run compiles again)."""

    def __init__(self, frames: int, updates: int, warmup_frames: int) -> None:
        self.warmup_frames = warmup_frames
        self._start = (time.perf_counter(), frames, updates)
        self._training_start = None

    def phase(self, frames: int) -> str:
        """``"warm-up"`` before the batch that reaches the warm-up's end (which runs the first updates), else
        ``"training"``."""
        return "warm-up" if frames < self.warmup_frames else "training"

    def tick(self, frames: int, updates: int) -> dict[str, float]:
        """The rates after a batch: ``warmup_fps`` during the warm-up; ``fps`` and ``updates_per_s`` of the
        training phase from its second batch in this process on (its first starts the clock)."""
        now = time.perf_counter()
        if self.phase(frames) == "warm-up":
            start, start_frames, _ = self._start
            return {"warmup_fps": (frames - start_frames) / max(now - start, 1e-9)}
        if self._training_start is None:
            self._training_start = (now, frames, updates)
            return {}
        start, start_frames, start_updates = self._training_start
        elapsed = max(now - start, 1e-9)
        return {"fps": (frames - start_frames) / elapsed, "updates_per_s": (updates - start_updates) / elapsed}


class ProgressBar:
    """tqdm over frames: the phase (warm-up, compiling, training), the training phase's frames/s and updates/s and
    the ETA they give (tqdm's own rate would mix in the faster warm-up), recent episode reward and cost, and kappa.
    Its fields keep their place ("-" until a value is known). Without a terminal on stderr (a log file, a pipe) it
    writes nothing: the run's CSV or TensorBoard logs hold the same numbers."""

    _RATES = ("fps", "upd_s", "eta")

    def __init__(self, total: int, initial: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.total, self.frames = total, initial
        self.bar = tqdm(
            total=total,
            initial=initial,
            disable=not (enabled and sys.stderr.isatty()),
            unit="frames",
            dynamic_ncols=True,
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]",
        )
        self.recent: dict[str, str] = {"phase": "warm-up", **dict.fromkeys(self._RATES, "-")}

    def show_phase(self, phase: str) -> None:
        """Name what the run is doing now, e.g. ``"compiling"`` before a first update that compiles."""
        self.recent["phase"] = phase
        self.bar.set_postfix(self.recent, refresh=True)

    def update(self, frames: int, phase: str, rates: dict[str, float], **values: float | None) -> None:
        self.bar.update(frames)
        self.frames += frames
        self.recent["phase"] = phase
        if "fps" in rates:
            left = (self.total - self.frames) / max(rates["fps"], 1e-9)
            self.recent.update(fps=f"{rates['fps']:.3g}", upd_s=f"{rates['updates_per_s']:.3g}", eta=_duration(left))
        elif "warmup_fps" in rates:
            self.recent["fps"] = f"{rates['warmup_fps']:.3g}"
        else:  # the first training batch: the warm-up's rate no longer holds, the training one is not known yet
            self.recent.update(dict.fromkeys(self._RATES, "-"))
        self.recent.update({k: f"{v:.3g}" for k, v in values.items() if v is not None})
        self.bar.set_postfix(self.recent, refresh=True)

    def close(self) -> None:
        self.bar.close()


def _duration(seconds: float) -> str:
    minutes, seconds = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"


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
