"""``make_*`` factories of the recipes: the losses with their networks, the optimizer, environments, collectors,
replay buffer and logger.

Each takes the recipe configuration (see ``recipes/config/``) or its resolved
:class:`~torchrl_scvar.training.config.Settings` and returns TorchRL objects. The accepted values of the named
choices (:data:`COLLECTORS`, :data:`STORAGES`, :data:`LOGGERS`) are the keys of the tables that build them.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor, make_qvalue, make_value
from torchrl_scvar.objectives import (
    PPO_ALGORITHMS,
    CPPOLoss,
    CVaRCPOLoss,
    SafePPOLoss,
    SafeSACLoss,
    SDACLoss,
    SDPOLoss,
    SRCPOLoss,
    make_safe_ppo_loss,
    make_safe_sac_loss,
)
from torchrl_scvar.objectives.srcpo import CVAR_NUM_BETAS

if TYPE_CHECKING:
    from torchrl_scvar.training.settings import Settings

__all__ = [
    "COLLECTORS",
    "LOGGERS",
    "STORAGES",
    "make_collector",
    "make_env_factory",
    "make_logger",
    "make_optimizer",
    "make_ppo_loss",
    "make_replay_buffer",
    "make_sac_loss",
    "select_device",
]


def make_sac_loss(settings: Settings, env: EnvBase) -> tuple[SafeSACLoss, torch.nn.Module]:
    """The preset's :class:`~torchrl_scvar.objectives.SafeSACLoss` (with its networks, sized for ``env``) and the
    actor that collects data."""
    config = settings.config
    observation_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.action_spec_unbatched
    actor = make_actor(
        observation_dim, action_spec, settings.hidden, risk_level_head=settings.algorithm.adaptive_risk_level
    )
    loss = make_safe_sac_loss(
        config["algorithm"],
        actor,
        make_qvalue(observation_dim, action_spec.shape[-1], settings.hidden),
        observation_dim=observation_dim,
        action_dim=action_spec.shape[-1],
        threshold=settings.threshold,
        gamma=config["gamma"],
        options=settings.constraint,
        cost_limit=settings.cost_limit,
        sac_kwargs={
            "loss_function": "l2",
            "alpha_init": config["loss"]["entropy_init"],
            "target_entropy": settings.target_entropy(action_spec.shape[-1]),
        },
    )
    if (
        loss.constraint is not None
        and loss.constraint.measured is not None
        and "episode_cost" not in env.observation_spec
    ):
        raise ValueError(
            f"loss.dual_signal={loss.constraint.measured.signal} is driven by the training episodes' costs, and "
            f"{config['env']} writes no episode_cost (torchrl_scvar.envs.EpisodeCostSum adds it)."
        )
    return loss, actor


def make_ppo_loss(
    settings: Settings, env: EnvBase
) -> tuple[SafePPOLoss | CPPOLoss | CVaRCPOLoss | SDPOLoss | SDACLoss | SRCPOLoss, torch.nn.Module]:
    """The PPO preset's loss (:func:`~torchrl_scvar.objectives.make_safe_ppo_loss`, with its networks, sized for
    ``env``) and the actor that collects data (recording its log-probabilities; SRCPO's writes its current beta
    first, :meth:`~torchrl_scvar.objectives.SRCPOLoss.acting_policy`)."""
    config, loss_config = settings.config, settings.config["loss"]
    observation_dim = env.observation_spec["observation"].shape[-1]
    preset = PPO_ALGORITHMS[config["algorithm"]]
    trust_region = preset.trust_region
    if preset.policy_step == "spectral_trust_region":  # SRCPO's networks read its risk's dual variables too
        num_betas = CVAR_NUM_BETAS
        network_input = {"observation_key": "beta_observation"}
    else:
        num_betas, network_input = 0, {}
    actor = make_actor(
        observation_dim + num_betas, env.action_spec_unbatched, settings.hidden, return_log_prob=True, **network_input
    )
    if trust_region:  # SDAC's and SRCPO's reward critic is Q(s, a), and their policy step not PPO's surrogate
        critic = make_qvalue(
            observation_dim + num_betas, env.action_spec_unbatched.shape[-1], settings.hidden, **network_input
        )
    else:
        critic = make_value(observation_dim, settings.hidden)
    surrogate = {
        "clip_epsilon": loss_config["clip_epsilon"],
        "entropy_coeff": loss_config["entropy_coeff"],
        "critic_coeff": loss_config["critic_coeff"],
        "loss_critic_type": "l2",
    }
    loss = make_safe_ppo_loss(
        config["algorithm"],
        actor,
        critic,
        observation_dim=observation_dim,
        threshold=settings.threshold,
        gamma=config["gamma"],
        gae_lambda=loss_config["gae_lambda"],
        dual_signal=loss_config["dual_signal"],
        cost_limit=settings.cost_limit,
        options=settings.constraint,
        ppo_kwargs=None if trust_region else surrogate,
    )
    return loss, loss.acting_policy(actor) if isinstance(loss, SRCPOLoss) else actor


def make_optimizer(config: Mapping, loss: SafeSACLoss | SafePPOLoss) -> torch.optim.Adam:
    """One Adam over named parameter groups, each at its own learning rate ``optim.lr.<name>``: ``actor``,
    ``critic`` (SAC's Q critics or PPO's value), ``alpha`` (SAC's temperature) and, with a constraint,
    ``cost_critic`` and ``lagrange``. Adam adapts per parameter, so this is the same as one optimizer per group."""
    critic = loss.qvalue_network_params if isinstance(loss, SafeSACLoss) else loss.critic_network_params
    groups = {"actor": loss.actor_network_params, "critic": critic}
    if isinstance(loss, SafeSACLoss):
        groups["alpha"] = [loss.log_alpha]
    if loss.constraint is not None:
        groups["cost_critic"] = loss.cost_critic_network_params
        groups["lagrange"] = loss.constraint.dual_parameters()
    lr = config["optim"]["lr"]
    return torch.optim.Adam(
        [
            {"params": params, "lr": lr[name], "name": name}
            for name, params in ((name, _parameters(group)) for name, group in groups.items())
            if params
        ],
        capturable=config["compile"]["cudagraphs"],  # a CUDA graph replays the step with its state on the GPU
    )


def compile_update(config: Mapping, update: Callable) -> Callable:
    """``update`` as the ``compile`` section asks: eager, ``torch.compile(update, mode=...)`` with ``compile``, and
    captured in a :class:`~tensordict.nn.CudaGraphModule` with ``cudagraphs`` (CUDA), as in TorchRL's
    sota-implementations. The update must return what it computed (no side effects beyond the parameters').
    (``compile.bellman_em``, which compiles only a GMM critic's Bellman-EM target and pays on CPU where a compiled
    update does not, is an option of the loss: :class:`~torchrl_scvar.objectives.ConstraintOptions`.)"""
    options = config["compile"]
    if options["compile"]:
        update = torch.compile(update, mode=options["mode"])
    if options["cudagraphs"]:
        from tensordict.nn import CudaGraphModule

        update = CudaGraphModule(update, in_keys=[], out_keys=[], warmup=5)
    return update


def _parameters(group) -> list:
    return list(group.values(True, True)) if hasattr(group, "values") else list(group)


def make_env_factory(config: Mapping, seed_offset: int = 0) -> Callable[[], EnvBase]:
    """A picklable factory of the configured env (collector workers are spawned and call it themselves); CPPO's and
    CVaR-CPO's also sum each episode's discounted cost."""
    preset = PPO_ALGORITHMS.get(config["algorithm"])
    return functools.partial(
        make_env,
        config["env"],
        seed=config["seed"] + seed_offset,
        device=config["env_device"],
        num_envs=config["collector"]["num_envs"],
        cost_discount=config["gamma"] if preset is not None and preset.reads_discounted_cost else None,
    )


def make_collector(config: Mapping, policy, *, total_frames: int, init_random_frames: int = 0):
    """The configured TorchRL collector over ``policy`` (``collector.kind``, one of :data:`COLLECTORS`).

    ``single`` (:class:`~torchrl.collectors.Collector`, in this process), ``multi_sync`` / ``multi_async``
    (:class:`~torchrl.collectors.MultiSyncCollector` / ``MultiAsyncCollector``, one process per worker),
    ``distributed`` (:class:`~torchrl.collectors.distributed.DistributedCollector`, torch.distributed with
    ``collector.backend`` gloo or nccl; launched here with ``collector.launcher``, ``mp`` on one machine or
    ``submitit`` on a SLURM cluster) or ``ray`` (:class:`~torchrl.collectors.distributed.RayCollector`; a local
    ``ray.init`` unless ``collector.ray_address`` names a cluster).

    Weights: the learner calls ``collector.update_policy_weights_()`` after each batch of updates; the
    single-process collector acts with the learner's module itself, the others receive a copy of its weights then
    (``multi_*``: TorchRL's shared-memory scheme with ``atomic=True``, so a worker never acts with a half-written
    update). Worker processes ignore SIGINT: a terminal's Ctrl-C stops the learner at a safe point, which then shuts
    them down.
    """
    kind = config["collector"]["kind"]
    common = dict(
        frames_per_batch=config["collector"]["frames_per_batch"],
        total_frames=total_frames,
        init_random_frames=init_random_frames,
    )
    if kind == "single":
        collector = COLLECTORS[kind](config, policy, common)
    else:
        with _workers_ignore_sigint():
            collector = COLLECTORS[kind](config, policy, common)
    if kind in ("single", "multi_sync", "multi_async"):
        collector.set_seed(config["seed"])
    return collector


@contextlib.contextmanager
def _workers_ignore_sigint():
    """Processes started inside inherit SIGINT ignored (CPython installs its KeyboardInterrupt handler only where
    SIGINT is not ignored). A terminal's Ctrl-C goes to the whole process group: without this the workers die at
    once and the learner fails on a dead worker before it can checkpoint; with it only the learner hears it, stops
    at a safe point and shuts the workers down."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _worker_factories(config: Mapping) -> list[Callable[[], EnvBase]]:
    return [make_env_factory(config, seed_offset=i) for i in range(config["collector"]["num_workers"])]


def _single_collector(config: Mapping, policy, common: dict):
    return Collector(make_env_factory(config), policy, **common, device=config["device"])


def _multi_process_collector(cls):
    def build(config: Mapping, policy, common: dict):
        # Workers keep their own copy of the weights, replaced whole on update_policy_weights_(): with the default
        # (shared in place) a worker can act with half of an optimizer step applied.
        # (A policy without weights, e.g. TorchRL's RandomPolicy, has nothing to sync.)
        schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)} if isinstance(policy, torch.nn.Module) else None
        return cls(_worker_factories(config), policy, **common, device=config["device"], weight_sync_schemes=schemes)

    return build


def _distributed_collector(config: Mapping, policy, common: dict):
    from torchrl.collectors.distributed import DistributedCollector

    collector_config = config["collector"]
    return DistributedCollector(
        _worker_factories(config),
        policy,
        **common,
        sync=True,
        backend=collector_config["backend"],
        launcher=collector_config["launcher"],
        tcp_port=collector_config["tcp_port"],
    )


def _ray_collector(config: Mapping, policy, common: dict):
    from torchrl.collectors.distributed import RayCollector

    address, workers = config["collector"]["ray_address"], config["collector"]["num_workers"]
    return RayCollector(
        _worker_factories(config),
        policy,
        **common,
        sync=True,
        # Workers' stdout stays in Ray's logs: each prints its collector's repr (~70 lines) when it starts.
        ray_init_config={"address": address, "log_to_driver": False}
        if address
        else {"num_cpus": max(workers, 1) + 1, "include_dashboard": False, "log_to_driver": False},
    )


COLLECTORS: dict[str, Callable] = {
    "single": _single_collector,
    "multi_sync": _multi_process_collector(MultiSyncCollector),
    "multi_async": _multi_process_collector(MultiAsyncCollector),
    "distributed": _distributed_collector,
    "ray": _ray_collector,
}
"""``collector.kind``: how each kind is built from ``(config, policy, collector arguments)``."""


STORAGES: dict[str, Callable] = {
    "memory": lambda config, size, run_dir: LazyTensorStorage(size, device=config["buffer_device"]),
    "memmap": lambda config, size, run_dir: LazyMemmapStorage(
        size, scratch_dir=Path(run_dir) / "replay_buffer_storage"
    ),
}
"""``replay_buffer.storage``: :class:`~torchrl.data.LazyTensorStorage` (in memory) or
:class:`~torchrl.data.LazyMemmapStorage` (memory-mapped files under the run directory)."""


def make_replay_buffer(config: Mapping, run_dir: str | os.PathLike) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` on the ``replay_buffer.storage`` of :data:`STORAGES`."""
    buffer_config = config["replay_buffer"]
    storage = STORAGES[buffer_config["storage"]](config, buffer_config["size"], run_dir)
    return TensorDictReplayBuffer(storage=storage, batch_size=config["optim"]["batch_size"])


def _csv_logger(config: Mapping, run_dir: Path, resume_frames: int | None):
    from torchrl.record.loggers import CSVLogger
    from torchrl.record.loggers.csv import CSVExperiment

    class HeadedCSVExperiment(CSVExperiment):
        # TorchRL's rows are "step,value": a header names both columns, and the video and text folders, which the
        # recipes never fill, are made only when something is written there.
        def __init__(self, log_dir: str, **kwargs) -> None:
            super().__init__(log_dir, **kwargs)
            for unused in ("videos", "texts"):
                with contextlib.suppress(OSError):
                    os.rmdir(os.path.join(log_dir, unused))

        def add_scalar(self, name: str, value: float, global_step: int | None = None) -> None:
            path = Path(self.log_dir) / "scalars" / f"{name}.csv"
            if not path.is_file() or path.stat().st_size == 0:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(f"frames,{name}\n")
            super().add_scalar(name, value, global_step)

    class HeadedCSVLogger(CSVLogger):
        def _create_experiment(self) -> CSVExperiment:
            log_dir = os.path.join(self.log_dir, self.exp_name)
            return HeadedCSVExperiment(log_dir, video_format=self.video_format, video_fps=self.video_fps)

    # A resumed run's rows past its checkpoint are trimmed by the run (trim_logs) before the logger opens the files.
    return HeadedCSVLogger(exp_name="train", log_dir=str(run_dir / "logs"))


def _tensorboard_logger(config: Mapping, run_dir: Path, resume_frames: int | None):
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.record.loggers import TensorboardLogger

    class ResumingTensorboardLogger(TensorboardLogger):
        # purge_step: TensorBoard hides the events a killed run logged past the checkpoint it resumes from (those
        # at a later step than its frame count; the checkpoint's own step stays).
        def _create_experiment(self) -> SummaryWriter:
            purge_step = None if resume_frames is None else resume_frames + 1
            return SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=purge_step)

    return ResumingTensorboardLogger(exp_name="train", log_dir=str(run_dir / "logs"))


def _wandb_logger(config: Mapping, run_dir: Path, resume_frames: int | None):
    from torchrl.record.loggers import WandbLogger

    os.makedirs(run_dir / "logs", exist_ok=True)
    return WandbLogger(
        exp_name=run_dir.name,
        offline=config["logger"]["wandb_mode"] != "online",
        save_dir=str(run_dir / "logs"),
        project=config["logger"]["project"],
    )


LOGGERS: dict[str, Callable] = {"csv": _csv_logger, "tensorboard": _tensorboard_logger, "wandb": _wandb_logger}
"""``logger.backend``: CSV (default, no account needed), TensorBoard, or wandb (``logger.wandb_mode`` offline by
default: there may be no network; ``online`` to sync)."""


def make_logger(config: Mapping, run_dir: str | os.PathLike, resume_frames: int | None = None):
    """The ``logger.backend`` of :data:`LOGGERS`, a TorchRL logger writing under ``run_dir/logs``; a resumed run
    passes the frame count it resumes from, past which earlier logs are dropped (CSV, TensorBoard)."""
    return LOGGERS[config["logger"]["backend"]](config, Path(run_dir), resume_frames)


def select_device(name: str) -> torch.device:
    """The torch device ``name``, or a ``ValueError`` where it is CUDA and none is here."""
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available here; use device=cpu.")
    return torch.device(name)
