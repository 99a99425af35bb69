"""``make_*`` factories of the recipes: environments, collectors, replay buffer, agent, optimizer and logger.

Each takes the recipe configuration (see ``recipes/config/``) and returns TorchRL objects.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import threading
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_scvar.envs import env_info, make_env
from torchrl_scvar.risk import discounted_threshold

__all__ = [
    "constraint_options",
    "cost_threshold",
    "hidden_sizes",
    "make_collector",
    "make_env_factory",
    "make_logger",
    "make_optimizer",
    "make_replay_buffer",
]


def hidden_sizes(config: Mapping) -> tuple[int, ...]:
    return (config["network"]["hidden_size"],) * config["network"]["hidden_layers"]


def cost_threshold(config: Mapping) -> float:
    """d: ``config.threshold`` if set, else Eq. 19 from the env's D and T (or ``cost_limit`` / ``horizon``)."""
    if config["threshold"] is not None:
        return float(config["threshold"])
    info = env_info(config["env"])
    cost_limit = info.cost_limit if config["cost_limit"] is None else config["cost_limit"]
    horizon = info.horizon if config["horizon"] is None else config["horizon"]
    return discounted_threshold(float(cost_limit), config["gamma"], int(horizon))


def constraint_options(config: Mapping) -> dict:
    """The keyword arguments of :func:`~torchrl_scvar.objectives.make_constraint` that the ``loss`` section sets."""
    loss = config["loss"]
    return {
        "hidden": hidden_sizes(config),
        "alpha": loss["alpha"],
        "num_components": loss["num_components"],
        "regression": loss["regression"],
        "blend": loss["blend"],
        "num_samples": loss["num_samples"],
        "weight_floor": loss["weight_floor"],
        "augmented_scale": loss.get("augmented_scale"),
        "loc_range": tuple(loss["loc_range"] or (0.0, env_info(config["env"]).max_cost_return(config["gamma"]))),
    }


def make_optimizer(config: Mapping, groups: list[tuple[str, list]], loss) -> torch.optim.Adam:
    """One Adam over named parameter groups, each at its own learning rate ``optim.lr.<name>``; the constraint's
    ``cost_critic`` and ``lagrange`` groups are added when ``loss`` has one. Adam adapts per parameter, so this is
    the same as one optimizer per group."""
    if loss.constraint is not None:
        groups = [
            *groups,
            ("cost_critic", list(loss.constraint.cost_critic_network_params.values(True, True))),
            ("lagrange", list(loss.constraint.lagrange.parameters())),
        ]
    lr = config["optim"]["lr"]
    return torch.optim.Adam([{"params": params, "lr": lr[name], "name": name} for name, params in groups if params])


def make_env_factory(config: Mapping, seed_offset: int = 0) -> Callable[[], EnvBase]:
    """A picklable factory of the configured env (collector workers are spawned and call it themselves)."""
    return functools.partial(
        make_env,
        config["env"],
        seed=config["seed"] + seed_offset,
        device=config["env_device"],
        num_envs=config["collector"]["num_envs"],
    )


def make_collector(config: Mapping, policy, *, total_frames: int, init_random_frames: int = 0):
    """The configured TorchRL collector over ``policy``.

    ``collector.kind``: ``single`` (:class:`~torchrl.collectors.Collector`, in this process), ``multi_sync`` /
    ``multi_async`` (:class:`~torchrl.collectors.MultiSyncCollector` / ``MultiAsyncCollector``, one process per
    worker), ``distributed`` (:class:`~torchrl.collectors.distributed.DistributedCollector`, torch.distributed
    with ``collector.backend`` gloo or nccl; launched here with ``collector.launcher``, ``mp`` on one machine or
    ``submitit`` on a SLURM cluster) or ``ray`` (:class:`~torchrl.collectors.distributed.RayCollector`; a local
    ``ray.init`` unless ``collector.ray_address`` names a cluster).

    Weights: the learner calls ``collector.update_policy_weights_()`` after each batch of updates; the
    single-process collector acts with the learner's module itself, the others receive a copy of its weights then
    (``multi_*``: TorchRL's shared-memory scheme with ``atomic=True``, so a worker never acts with a half-written
    update). Worker processes ignore SIGINT: a terminal's Ctrl-C stops the learner at a safe point, which then shuts
    them down.
    """
    collector_config = config["collector"]
    kind = collector_config["kind"]
    common = dict(
        frames_per_batch=collector_config["frames_per_batch"],
        total_frames=total_frames,
        init_random_frames=init_random_frames,
    )
    if kind == "single":
        collector = Collector(make_env_factory(config), policy, **common, device=config["device"])
    else:
        with _workers_ignore_sigint():
            collector = _worker_collector(config, policy, common)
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


def _worker_collector(config: Mapping, policy, common: dict):
    collector_config = config["collector"]
    kind, workers = collector_config["kind"], collector_config["num_workers"]
    if kind in ("multi_sync", "multi_async"):
        factories = [make_env_factory(config, seed_offset=i) for i in range(workers)]
        cls = MultiSyncCollector if kind == "multi_sync" else MultiAsyncCollector
        # Workers keep their own copy of the weights, replaced whole on update_policy_weights_(): with the default
        # (shared in place) a worker can act with half of an optimizer step applied.
        schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        return cls(factories, policy, **common, device=config["device"], weight_sync_schemes=schemes)
    if kind == "distributed":
        from torchrl.collectors.distributed import DistributedCollector

        return DistributedCollector(
            [make_env_factory(config, seed_offset=i) for i in range(workers)],
            policy,
            **common,
            sync=True,
            backend=collector_config["backend"],
            launcher=collector_config["launcher"],
            tcp_port=collector_config["tcp_port"],
        )
    from torchrl.collectors.distributed import RayCollector

    address = collector_config["ray_address"]
    return RayCollector(
        [make_env_factory(config, seed_offset=i) for i in range(workers)],
        policy,
        **common,
        sync=True,
        ray_init_config={"address": address}
        if address
        else {"num_cpus": max(workers, 1) + 1, "include_dashboard": False},
    )


def make_replay_buffer(config: Mapping, run_dir: str | os.PathLike) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` on :class:`~torchrl.data.LazyTensorStorage` (in memory) or,
    with ``replay_buffer.storage=memmap``, :class:`~torchrl.data.LazyMemmapStorage` under the run directory."""
    buffer_config = config["replay_buffer"]
    size = buffer_config["size"]
    if buffer_config["storage"] == "memmap":
        storage = LazyMemmapStorage(size, scratch_dir=Path(run_dir) / "replay_buffer_storage")
    else:
        storage = LazyTensorStorage(size, device=config["buffer_device"])
    return TensorDictReplayBuffer(storage=storage, batch_size=config["optim"]["batch_size"])


def make_logger(config: Mapping, run_dir: str | os.PathLike):
    """A TorchRL logger writing under ``run_dir/logs``: CSV (default, no account needed), TensorBoard, or wandb
    (``logger.wandb_mode`` offline by default: there may be no network; ``online`` to sync)."""
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    backend, log_dir = config["logger"]["backend"], str(Path(run_dir) / "logs")
    if backend == "csv":
        return CSVLogger(exp_name="train", log_dir=log_dir)
    if backend == "tensorboard":
        return TensorboardLogger(exp_name="train", log_dir=log_dir)
    from torchrl.record.loggers import WandbLogger

    os.makedirs(log_dir, exist_ok=True)
    return WandbLogger(
        exp_name=Path(run_dir).name,
        offline=config["logger"]["wandb_mode"] != "online",
        save_dir=log_dir,
        project=config["logger"]["project"],
    )


def select_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available here; use device=cpu.")
    return torch.device(name)
