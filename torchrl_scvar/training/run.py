"""The services a recipe's loop calls: its run directory and resume, the resolved settings, the logger, checkpoints,
evaluation, safe stops and the progress bar (:class:`Run`). The loop itself (collect, store, update, log, evaluate,
checkpoint) is in the recipe, where a reader sees it.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType

from torchrl_scvar.bellman_em import compiled_em_problem
from torchrl_scvar.training.checkpoint import Checkpointer, CheckpointError, restore_rng_state, rng_state
from torchrl_scvar.training.common import (
    ProgressBar,
    TrainingClock,
    close_quietly,
    episode_statistics,
    evaluate,
    log_scalars,
    seed_everything,
    stop_at_safe_points,
    stop_requested,
    trim_logs,
)
from torchrl_scvar.training.config import RECIPES, ConfigError, validate_config
from torchrl_scvar.training.factories import make_logger, select_device
from torchrl_scvar.training.settings import Settings, resolve_settings
from torchrl_scvar.utils import configure_cpu_allocator

__all__ = [
    "CONFIG_FILE",
    "RESOLVED_FILE",
    "RESUME_FIXED",
    "STATUS_FILE",
    "Run",
    "check_finite_batch",
    "exit_on_config_error",
    "exit_with_help_if_asked",
    "prepare_run",
]

CONFIG_FILE = "config.yaml"
RESOLVED_FILE = "resolved.yaml"
STATUS_FILE = "status.json"


def _not_the_missing_cuda_notice(record: logging.LogRecord) -> bool:
    # torch says so whenever it looks for a C++ toolchain on a machine with CUDA files but no GPU: noise on a CPU run.
    return not record.getMessage().startswith("No CUDA runtime is found")


# SACLoss's names for its entropy temperature, logged under names that cannot be read as the risk level alpha.
LOGGED_NAMES = {"alpha": "entropy_temperature", "loss_alpha": "loss_entropy_temperature"}

# What a resumed run keeps from its stored configuration: changing these would not fit its checkpoint.
RESUME_FIXED = ("algorithm", "env", "network.hidden_size", "network.hidden_layers", "loss.num_components")


def prepare_run(config: DictConfig, overrides: Sequence[str] = ()) -> tuple[DictConfig, Path, bool]:
    """The run's configuration and directory, and whether it resumes; nothing is written before the configuration
    is known to be valid (the caller validates a new run's first).

    With ``resume=<run dir>`` the configuration stored in that directory is used, with this invocation's
    command-line overrides (but ``resume``) on top; keys it lacks (options added after the run began) take today's
    defaults, which keep the earlier behaviour; the caller stores it back once it is known to be valid
    (:func:`store_config`). Otherwise the directory is ``run_dir`` or ``runs/<algorithm>-<env>-s<seed>-<time>``,
    which must not hold a run already, and the configuration is stored there.
    """
    if config.resume:
        resume = str(config.resume)
        run_dir = Path(resume)
        stored = run_dir / CONFIG_FILE
        if not stored.is_file():
            missing = f"no {CONFIG_FILE} there" if run_dir.is_dir() else "no such directory"
            raise ConfigError(
                f"invalid configuration:\n  - resume={config.resume!r}: {missing}; resume takes the directory of an "
                "earlier run (runs/<algorithm>-<env>-s<seed>-<time>)"
            )
        stored_config = OmegaConf.load(stored)
        updates = [o for o in overrides if not o.startswith("resume=")]
        config = OmegaConf.merge(config, stored_config, OmegaConf.from_dotlist(updates))
        changed = [
            f"{key}={OmegaConf.select(config, key)!r} (the run's: {OmegaConf.select(stored_config, key)!r})"
            for key in RESUME_FIXED
            if OmegaConf.select(config, key) != OmegaConf.select(stored_config, key)
        ]
        if changed:
            raise ConfigError(
                f"invalid configuration:\n  - resume={resume!r} continues the run as it was built; these "
                f"cannot change: {', '.join(changed)}"
            )
        config.resume = resume
        return config, run_dir, True
    name = f"{config.algorithm}-{config.env}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = Path(config.run_dir) if config.run_dir else Path("runs") / name
    if (run_dir / CONFIG_FILE).exists():
        raise ConfigError(
            f"invalid configuration:\n  - run_dir={str(run_dir)!r} holds a run already: continue it with "
            f"resume={run_dir}, or choose another run_dir"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    store_config(config, run_dir)
    return config, run_dir, False


def store_config(config: DictConfig, run_dir: Path) -> None:
    """Write ``config.yaml`` atomically (a temporary file renamed): a kill never leaves half a configuration."""
    temporary = run_dir / f".{CONFIG_FILE}.tmp"
    OmegaConf.save(config, temporary)
    os.replace(temporary, run_dir / CONFIG_FILE)


def record_resolved(run_dir: Path, resolved: Mapping, frames: int) -> None:
    """Append to ``resolved.yaml`` the values this start of the run uses (:meth:`Settings.resolved`): all of them at
    the first start, and at a resume the ones that changed (``{key: [before, now]}``) with the frame it resumed at."""
    path = run_dir / RESOLVED_FILE
    history = OmegaConf.to_container(OmegaConf.load(path)) if path.is_file() else {"resolved": None, "resumes": []}
    if history["resolved"] is None:
        history["resolved"] = dict(resolved)
    else:
        current = dict(history["resolved"])
        for resume in history["resumes"]:
            current.update({key: change[1] for key, change in resume["changed"].items()})
        changed = {key: [current.get(key), value] for key, value in resolved.items() if current.get(key) != value}
        history["resumes"].append({"frames": frames, "changed": changed})
    temporary = run_dir / f".{RESOLVED_FILE}.tmp"
    OmegaConf.save(OmegaConf.create(history), temporary)
    os.replace(temporary, path)


@contextmanager
def exit_on_config_error():
    """A recipe's ``main`` runs inside: a bad configuration or an unloadable checkpoint exits with its message,
    without a traceback."""
    try:
        yield
    except (ConfigError, CheckpointError) as error:
        sys.exit(str(error))


def exit_with_help_if_asked(doc: str, config_dir: Path, config_name: str, argv: Sequence[str] | None = None) -> None:
    """A recipe's ``--help`` (or ``-h``): its docstring and its configuration files as written, with their comments
    (Hydra's own help prints the composed values without them), then exit; nothing otherwise. ``--hydra-help`` still
    shows Hydra's flags."""
    argv = sys.argv[1:] if argv is None else argv
    if not {"--help", "-h"} & set(argv):
        return
    sections = [
        doc.strip(),
        "",
        "Every key below can be set on the command line as key=value (nested: loss.alpha=0.1).",
    ]
    for name in ("base.yaml", f"{config_name}.yaml"):
        sections += ["", f"# ---- {name} ----", _without_hydra_blocks((Path(config_dir) / name).read_text())]
    print("\n".join(sections))
    sys.exit(0)


def _without_hydra_blocks(text: str) -> str:
    """A recipe YAML without its top-level ``defaults:`` and ``hydra:`` blocks (Hydra's plumbing, not settings)."""
    kept, skipping = [], False
    for line in text.splitlines():
        if line and not line[0].isspace() and not line.startswith("#"):
            skipping = line.split(":")[0] in ("defaults", "hydra")
        if not skipping:
            kept.append(line)
    return "\n".join(kept).strip("\n")


class Run:
    """One training run: what a recipe's loop needs besides its loss, collector and replay buffer.

    :meth:`start` checks the configuration (before any work or any file is written), prepares the run directory
    (or finds the one to resume), resolves the :class:`~torchrl_scvar.training.config.Settings` and seeds the
    process. The loop then:

    - :meth:`checkpointed` names what a checkpoint holds (the loss, the optimizer, a replay buffer) and, when
      resuming, restores it, the counters and the random states from the latest checkpoint, and trims the logs
      written after it (every frame is counted once, however often the run was killed); :attr:`finished` says
      whether the run had already done its work: its frame budget collected and every update of it taken;
    - :meth:`batches` iterates the collector, counting frames, within safe stops: a SIGINT or SIGTERM lets the
      current update finish and ends the iteration after the batch is logged; a batch being collected when the
      signal came is dropped, not counted. A batch with a non-finite reward or cost is refused there, before it
      reaches a loss;
    - :meth:`updates_due` paces a batch's updates: it stops at a stop request, and the updates left are owed,
      checkpointed and taken first when the run resumes (at the end of the budget, on an empty batch), so a stop
      anywhere leaves an interrupted run that resuming completes;
    - :meth:`log_batch`, :meth:`evaluate_if_due`, :meth:`checkpoint_if_due` after each batch (the schedules are
      multiples of ``eval.interval_frames`` and ``checkpoint.interval_frames``, so a resumed run may change them);
    - :meth:`finish`: a last checkpoint and a last evaluation (unless already done at this frame), the summary.
    """

    def __init__(self, settings: Settings, directory: Path, resumed: bool) -> None:
        config = settings.config
        self.settings, self.config, self.directory, self.resumed = settings, config, directory, resumed
        self.device = select_device(config.device)
        self.frames, self.updates, self.updates_owed = 0, 0, 0
        self.checkpointer = Checkpointer(directory, keep=config.checkpoint.keep)
        self.evaluation: dict[str, float] = {}
        self.interrupted = False
        self._state: dict = {}
        self._replay_buffer = None
        self._logger = None
        self._progress: ProgressBar | None = None
        self._clock: TrainingClock | None = None
        self._batch_start = 0
        self._batch_dropped = False
        self._first_update_pending = True
        # (frames, updates) of the last checkpoint and evaluation: the owed updates of a resume change the policy
        # at the same frame count.
        self._saved_at: tuple[int, int] | None = None
        self._evaluated_at: tuple[int, int] | None = None

    @classmethod
    def start(cls, config: DictConfig, overrides: Sequence[str], recipe: str) -> Run:
        """Check ``config`` against the recipe's accepted values (:data:`~torchrl_scvar.training.config.RECIPES`),
        prepare or find the run directory, resolve the settings and seed the process."""
        accepted = RECIPES[recipe]
        if not config.resume:
            validate_config(config, accepted, overrides)
        config, directory, resumed = prepare_run(config, overrides)
        validate_config(config, accepted, overrides)
        if resumed:
            store_config(config, directory)
        configure_cpu_allocator()
        if not config.device.startswith("cuda"):
            logging.getLogger("torch.utils.cpp_extension").addFilter(_not_the_missing_cuda_notice)
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        seed_everything(config.seed)
        print(f"{'resuming' if resumed else 'run directory'}: {directory}", flush=True)
        return cls(resolve_settings(config), directory, resumed)

    @property
    def logger(self):
        if self._logger is None:
            self._logger = make_logger(self.config, self.directory, self.frames if self.resumed else None)
        return self._logger

    @property
    def frames_left(self) -> int:
        return self.config.collector.total_frames - self.frames

    @property
    def finished(self) -> bool:
        """Whether the run has collected its frame budget and taken every update of it (a resumed run that had
        finished: nothing to do)."""
        return self.frames_left <= 0 and not self.updates_owed

    @property
    def summary(self) -> dict[str, float]:
        """The last evaluation and the counters."""
        return {
            **self.evaluation,
            "frames": float(self.frames),
            "updates": float(self.updates),
            "interrupted": float(self.interrupted),
        }

    # --- checkpoints ---------------------------------------------------------------------------------------------

    def checkpointed(self, replay_buffer=None, **modules) -> None:
        """What every checkpoint holds: ``modules`` (objects with ``state_dict``, e.g. ``loss=..., optimizer=...``)
        and ``replay_buffer``; restored from the latest checkpoint when the run resumes."""
        self._state, self._replay_buffer = modules, replay_buffer
        if not self.resumed:
            self._record_settings()
            return
        if self.checkpointer.latest() is None:
            # Killed before its first checkpoint: it starts again from frame 0, without the rows it had logged.
            trim_logs(self.directory, 0)
            self._record_settings()
            return
        state = self.checkpointer.load(replay_buffer)
        try:
            for name, module in modules.items():
                module.load_state_dict(state["agent"][name])
        except (KeyError, RuntimeError, ValueError) as error:
            raise CheckpointError(
                f"the checkpoint of {self.directory} does not fit the {self.config.algorithm} networks built from "
                f"its configuration: {str(error).splitlines()[0]}"
            ) from None
        restore_rng_state(state["rng"])
        counters = state["counters"]
        self.frames, self.updates = counters["frames"], counters["updates"]
        self.updates_owed = counters.get("updates_owed", 0)  # absent from checkpoints written before it
        self.evaluation = state.get("evaluation", {})
        self._saved_at = self._evaluated_at = self._counts
        trim_logs(self.directory, self.frames)
        self._record_settings()
        if self.finished:
            print(f"{self.directory} has finished its {self.frames} frames: nothing to do.", flush=True)

    def _record_settings(self) -> None:
        resolved = self.settings.resolved()
        record_resolved(self.directory, resolved, self.frames)
        self.logger.log_hparams({key: _hparam(value) for key, value in resolved.items()})

    def save(self) -> None:
        state = {
            "agent": {name: module.state_dict() for name, module in self._state.items()},
            "rng": rng_state(),
            "counters": {"frames": self.frames, "updates": self.updates, "updates_owed": self.updates_owed},
            "evaluation": dict(self.evaluation),
            "config": OmegaConf.to_container(self.config),
        }
        self.checkpointer.save(state, self.frames, self._replay_buffer)
        self._saved_at = self._counts

    @property
    def batch_frames(self) -> int:
        """The frames the last batch of :meth:`batches` added (0 for the one that carries only owed updates)."""
        return self.frames - self._batch_start

    @property
    def _counts(self) -> tuple[int, int]:
        return self.frames, self.updates

    def _due(self, interval: int) -> bool:
        """Whether the last batch crossed a multiple of ``interval`` frames."""
        return self.frames // interval > self._batch_start // interval

    def checkpoint_if_due(self) -> None:
        if self._due(self.config.checkpoint.interval_frames):
            self.save()

    # --- the loop ------------------------------------------------------------------------------------------------

    @property
    def stop_requested(self) -> bool:
        """Whether a SIGINT or SIGTERM asked the run to stop at the next safe point."""
        return stop_requested()

    def batches(self, collector) -> Iterator[TensorDictBase]:
        """The collector's batches, each checked and counted in :attr:`frames` before it is handed over; the
        collector and the progress bar are closed when the iteration ends."""
        self._progress = ProgressBar(self.config.collector.total_frames, self.frames, self.config.progress_bar)
        warmup = self.config.collector.get("init_random_frames", 0)
        self._clock = TrainingClock(self.frames, self.updates, warmup)
        try:
            with stop_at_safe_points():
                if self.updates_owed and self.frames_left <= 0:
                    # Stopped during the updates of its last batch: no frames are left to collect, only those updates.
                    self._batch_start = self.frames
                    yield TensorDict({}, batch_size=[0])
                for data in collector:
                    if self.stop_requested:  # during collection: the batch is dropped, not counted
                        break
                    check_finite_batch(data, self.frames)
                    self._batch_start = self.frames
                    self.frames += data.numel()
                    yield data
                    if self.stop_requested:
                        break
        except KeyboardInterrupt:  # a second signal: stop now
            pass
        finally:
            self.interrupted = not self.finished
            close_quietly(collector, self._progress)

    def drop_batch(self) -> None:
        """Uncount the last batch (an on-policy batch whose updates a stop cut short, which is not stored): it is not
        logged, the run stays interrupted and collects its frames again when it resumes."""
        self.frames = self._batch_start
        self._batch_dropped = True

    def updates_due(self, count: int) -> Iterator[int]:
        """Pace the ``count`` updates a batch earns, after any that a stop left owed: yields before each update and
        counts it in :attr:`updates` when the loop comes back for the next; a stop request ends it, and the updates
        not taken stay in :attr:`updates_owed` (checkpointed, taken first on resume)."""
        self.updates_owed += count
        if self.updates_owed and self._first_update_pending:
            self._first_update_pending = False
            if self._progress is not None and self._first_update_compiles():
                self._progress.show_phase("compiling")
        while self.updates_owed and not self.stop_requested:
            yield self.updates
            self.updates += 1
            self.updates_owed -= 1

    def _first_update_compiles(self) -> bool:
        """Whether this process's first update compiles (a compiled update, or a GMM critic's Bellman-EM): it then
        takes ~20 s longer than the others, which the progress bar says."""
        if self.config.compile.compile:
            return True
        if self.settings.algorithm.cost_critic != "gmm":
            return False
        chosen = self.settings.constraint.compiled_em
        return chosen if chosen is not None else compiled_em_problem(self.device.type) is None

    def log(self, prefix: str, values: Mapping) -> None:
        log_scalars(self.logger, prefix, values, self.frames)

    def log_batch(
        self, data: TensorDictBase, out: TensorDictBase | None, diagnostics: TensorDictBase | None = None
    ) -> None:
        """Log the batch's episodes, the last update's losses (``out``) and the loss's ``diagnostics`` (both under
        ``loss/``), the rates of the current phase (:class:`~torchrl_scvar.training.common.TrainingClock`) and the
        update count; refresh the progress bar. A dropped batch (:meth:`drop_batch`) is not logged."""
        if self._batch_dropped:
            self._batch_dropped = False
            return
        for values in (out, diagnostics):
            if values is not None:
                values = values.detach()
                self.log("loss", {LOGGED_NAMES.get(key, key): value for key, value in values.items()})
        statistics = episode_statistics(data, self.settings.cost_limit)
        self.log("train", statistics)
        rates = self._clock.tick(self.frames, self.updates)
        self.log("train", {**rates, "updates": self.updates})
        # The dual weights on the bar: kappa, and a measured multiplier's lambda where it sets the scale.
        duals = {key: diagnostics.get(key, None) if diagnostics is not None else None for key in ("kappa", "lambda")}
        self._progress.update(
            self.batch_frames,
            self._clock.phase(self.frames),
            rates,
            reward=statistics.get("episode_reward"),
            cost=statistics.get("episode_cost"),
            **{key: None if value is None else value.item() for key, value in duals.items()},
        )

    def evaluate(self, policy) -> dict[str, float]:
        """``eval.episodes`` test episodes of ``policy`` acting deterministically (the test policy, logged under
        ``eval/``) and as it trains (stochastic, under ``eval_stochastic/``), on the same env seeds; the wall time
        of both under ``eval/seconds`` (its share of the run). The summary holds the deterministic ones and the
        stochastic ones prefixed ``stochastic_``."""
        seed, episodes = self.config.seed + 10_000 + self.frames, self.config.eval.episodes
        started = time.perf_counter()
        test = evaluate(self.settings, policy, episodes, seed)
        training = evaluate(self.settings, policy, episodes, seed, ExplorationType.RANDOM)
        self.log("eval", {**test, "seconds": time.perf_counter() - started})
        self.log("eval_stochastic", training)
        self.evaluation = {**test, **{f"stochastic_{key}": value for key, value in training.items()}}
        self._evaluated_at = self._counts
        return self.evaluation

    def evaluate_if_due(self, policy) -> None:
        if self._due(self.config.eval.interval_frames):
            self.evaluate(policy)

    def finish(self, policy) -> dict[str, float]:
        """The final policy evaluated and checkpointed (unless already done at this frame); the summary."""
        if self._evaluated_at != self._counts:
            self.evaluate(policy)
        if self._saved_at != self._counts:
            self.save()
        close_logger(self._logger)
        self._write_status()
        print(f"{'stopped' if self.interrupted else 'finished'} at {self.frames} frames: {self.directory}", flush=True)
        return self.summary

    def _write_status(self) -> None:
        """``status.json``: the summary and the updates owed, written atomically at the end of each process; a run
        is complete when it says ``"interrupted": 0``."""
        temporary = self.directory / f".{STATUS_FILE}.tmp"
        temporary.write_text(json.dumps({**self.summary, "updates_owed": self.updates_owed}, indent=2) + "\n")
        os.replace(temporary, self.directory / STATUS_FILE)


def _hparam(value):
    """A value the loggers' hyperparameter tables take (TensorBoard's: numbers, strings and booleans)."""
    return value if isinstance(value, (bool, int, float, str)) else str(value)


def close_logger(logger) -> None:
    """Flush and close a TorchRL logger's backend (wandb writes its run file on ``finish``)."""
    experiment = getattr(logger, "experiment", None)
    for method in ("finish", "close"):
        if hasattr(experiment, method):
            getattr(experiment, method)()
            return


def check_finite_batch(data: TensorDictBase, frames: int, keys=(("next", "reward"), ("next", "cost"))) -> None:
    """Raise a ``ValueError`` naming the entry if a collected batch has a NaN or infinite reward or cost (the
    environment's fault, which a loss would otherwise turn into NaN parameters silently). Two reductions a batch."""
    for key in keys:
        value = data.get(key, None)
        if value is not None and not bool(torch.isfinite(value).all()):
            raise ValueError(
                f"the batch collected after frame {frames} has non-finite values in {key}: the environment returned "
                "NaN or inf; check its reward and cost."
            )
