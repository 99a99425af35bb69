"""The services a recipe's loop calls: its run directory and resume, the resolved settings, the logger, checkpoints,
evaluation, safe stops and the progress bar (:class:`Run`). The loop itself (collect, store, update, log, evaluate,
checkpoint) is in the recipe, where a reader sees it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from torchrl_scvar.training.checkpoint import Checkpointer, restore_rng_state, rng_state
from torchrl_scvar.training.common import (
    ProgressBar,
    close_quietly,
    episode_statistics,
    evaluate,
    log_scalars,
    seed_everything,
    stop_at_safe_points,
    stop_requested,
    trim_logs,
)
from torchrl_scvar.training.config import RECIPES, ConfigError, Settings, resolve_settings, validate_config
from torchrl_scvar.training.factories import make_logger, select_device
from torchrl_scvar.utils import configure_cpu_allocator

__all__ = ["CONFIG_FILE", "Run", "exit_on_config_error", "prepare_run"]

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


@contextmanager
def exit_on_config_error():
    """A recipe's ``main`` runs inside: a bad configuration exits with its message, without a traceback."""
    try:
        yield
    except ConfigError as error:
        sys.exit(str(error))


class Run:
    """One training run: what a recipe's loop needs besides its loss, collector and replay buffer.

    :meth:`start` checks the configuration (before any work), prepares the run directory (or finds the one to
    resume), resolves the :class:`~torchrl_scvar.training.config.Settings` and seeds the process. The loop then:

    - :meth:`checkpointed` names what a checkpoint holds (the loss, the optimizer, a replay buffer) and, when
      resuming, restores it, the counters and the random states from the latest checkpoint;
    - :meth:`batches` iterates the collector, counting frames, within safe stops: a SIGINT or SIGTERM lets the
      current update finish (:attr:`stop_requested` tells the update loop to stop early) and ends the iteration
      after the batch is logged; a batch being collected when the signal came is dropped, not counted;
    - :meth:`log_batch`, :meth:`evaluate_if_due`, :meth:`checkpoint_if_due` after each batch;
    - :meth:`finish`: a last checkpoint, a last evaluation, the summary.
    """

    def __init__(self, settings: Settings, directory: Path, resumed: bool) -> None:
        config = settings.config
        self.settings, self.config, self.directory, self.resumed = settings, config, directory, resumed
        self.device = select_device(config.device)
        self.frames, self.updates = 0, 0
        self.next_eval, self.next_checkpoint = config.eval.interval_frames, config.checkpoint.interval_frames
        self.checkpointer = Checkpointer(directory, keep=config.checkpoint.keep)
        self._state: dict = {}
        self._replay_buffer = None
        self._logger = None
        self._progress: ProgressBar | None = None
        self._clock: tuple[float, int] = (time.perf_counter(), 0)
        self.evaluation: dict[str, float] = {}
        self.interrupted = False

    @classmethod
    def start(cls, config: DictConfig, overrides: Sequence[str], recipe: str) -> Run:
        """Check ``config`` against the recipe's accepted values (:data:`~torchrl_scvar.training.config.RECIPES`),
        prepare or find the run directory, resolve the settings and seed the process."""
        accepted = RECIPES[recipe]
        if not config.resume:
            validate_config(config, accepted)
        config, directory, resumed = prepare_run(config, overrides)
        validate_config(config, accepted)
        configure_cpu_allocator()
        seed_everything(config.seed)
        return cls(resolve_settings(config), directory, resumed)

    @property
    def logger(self):
        if self._logger is None:
            self._logger = make_logger(self.config, self.directory)
        return self._logger

    @property
    def frames_left(self) -> int:
        return self.config.collector.total_frames - self.frames

    # --- checkpoints ---------------------------------------------------------------------------------------------

    def checkpointed(self, replay_buffer=None, **modules) -> None:
        """What every checkpoint holds: ``modules`` (objects with ``state_dict``, e.g. ``loss=..., optimizer=...``)
        and ``replay_buffer``; restored from the latest checkpoint when the run resumes."""
        self._state, self._replay_buffer = modules, replay_buffer
        if not self.resumed or self.checkpointer.latest() is None:
            return
        state = self.checkpointer.load(replay_buffer)
        for name, module in modules.items():
            module.load_state_dict(state["agent"][name])
        restore_rng_state(state["rng"])
        counters = state["counters"]
        self.frames, self.updates = counters["frames"], counters["updates"]
        self.next_eval, self.next_checkpoint = counters["next_eval"], counters["next_checkpoint"]
        trim_logs(self.directory, self.frames)

    def save(self) -> None:
        state = {
            "agent": {name: module.state_dict() for name, module in self._state.items()},
            "rng": rng_state(),
            "counters": {
                "frames": self.frames,
                "updates": self.updates,
                "next_eval": self.next_eval,
                "next_checkpoint": self.next_checkpoint,
            },
            "config": OmegaConf.to_container(self.config),
        }
        self.checkpointer.save(state, self.frames, self._replay_buffer)

    def checkpoint_if_due(self) -> None:
        if self.frames >= self.next_checkpoint:
            self.save()
            self.next_checkpoint += self.config.checkpoint.interval_frames

    # --- the loop ------------------------------------------------------------------------------------------------

    @property
    def stop_requested(self) -> bool:
        """Whether a SIGINT or SIGTERM asked the run to stop at the next safe point."""
        return stop_requested()

    def batches(self, collector) -> Iterator[TensorDictBase]:
        """The collector's batches, each counted in :attr:`frames` before it is handed over; the collector and the
        progress bar are closed when the iteration ends."""
        self._progress = ProgressBar(self.config.collector.total_frames, self.frames, self.config.progress_bar)
        self._clock = (time.perf_counter(), self.frames)
        try:
            with stop_at_safe_points():
                for data in collector:
                    if self.stop_requested:  # during collection: the batch is dropped, not counted
                        break
                    self.frames += data.numel()
                    yield data
                    if self.stop_requested:
                        break
        except KeyboardInterrupt:  # a second signal: stop now
            pass
        finally:
            self.interrupted = self.frames < self.config.collector.total_frames
            close_quietly(collector, self._progress)

    def log(self, prefix: str, values: Mapping) -> None:
        log_scalars(self.logger, prefix, values, self.frames)

    def log_batch(self, data: TensorDictBase, out: TensorDictBase | None) -> None:
        """Log the batch's episodes, the last update's losses and diagnostics, frames/s and updates; refresh the
        progress bar."""
        if out is not None:
            self.log("loss", out.detach())
        statistics = episode_statistics(data, self.settings.cost_limit)
        self.log("train", statistics)
        start, start_frames = self._clock
        speed = (self.frames - start_frames) / (time.perf_counter() - start)
        self.log("train", {"fps": speed, "updates": self.updates})
        kappa = out.get("kappa", None) if out is not None else None
        self._progress.update(
            data.numel(),
            reward=statistics.get("episode_reward"),
            cost=statistics.get("episode_cost"),
            kappa=None if kappa is None else kappa.item(),
        )

    def evaluate(self, policy) -> dict[str, float]:
        """Deterministic test episodes of ``policy`` (``eval.episodes``), logged under ``eval/``."""
        seed = self.config.seed + 10_000 + self.frames
        self.evaluation = evaluate(self.settings, policy, self.config.eval.episodes, seed)
        self.log("eval", self.evaluation)
        return self.evaluation

    def evaluate_if_due(self, policy) -> None:
        if self.frames >= self.next_eval:
            self.evaluate(policy)
            self.next_eval += self.config.eval.interval_frames

    def finish(self, policy) -> dict[str, float]:
        """A final checkpoint and, unless the last batch was just evaluated, a final evaluation; the summary."""
        self.save()
        if not self.evaluation or self.interrupted:
            self.evaluate(policy)
        return {
            **self.evaluation,
            "frames": float(self.frames),
            "updates": float(self.updates),
            "interrupted": float(self.interrupted),
        }
