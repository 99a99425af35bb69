"""A recipe's configuration: checked before any work (every problem listed at once, with the accepted values), then
resolved once, with the environment's facts, into the :class:`Settings` everything downstream reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from torchrl_scvar.envs import ENVS, EnvInfo
from torchrl_scvar.modules import POSITIVE_MAPS
from torchrl_scvar.objectives import (
    ALGORITHMS,
    DUAL_SIGNALS,
    DUALS,
    PPO_ALGORITHMS,
    REGRESSIONS,
    Algorithm,
    ConstraintOptions,
    discounted_threshold,
)
from torchrl_scvar.training.factories import COLLECTORS, LOGGERS, STORAGES

__all__ = ["RECIPES", "ConfigError", "Number", "Recipe", "Settings", "resolve_settings", "validate_config"]


class ConfigError(ValueError):
    """A configuration that cannot run; the message lists every problem found."""


class Number:
    """An accepted range: ``low`` (exclusive with ``open_low``) to ``high``, optionally integer or None."""

    def __init__(self, low=None, high=None, *, integer=False, open_low=False, allow_none=False):
        self.low, self.high, self.integer, self.open_low, self.allow_none = low, high, integer, open_low, allow_none

    def problem(self, key: str, value) -> str | None:
        if value is None and self.allow_none:
            return None
        kind = int if self.integer else (int, float)
        if isinstance(value, bool) or not isinstance(value, kind):
            return f"{key}={value!r} must be {'an integer' if self.integer else 'a number'}"
        if self.low is not None and (value <= self.low if self.open_low else value < self.low):
            return f"{key}={value!r} must be {'>' if self.open_low else '>='} {self.low}"
        if self.high is not None and value > self.high:
            return f"{key}={value!r} must be <= {self.high}"
        return None


COMMON_NUMBERS = {
    "gamma": Number(0, 1, open_low=True),
    "seed": Number(0, integer=True),
    "threads": Number(1, integer=True, allow_none=True),
    "cost_limit": Number(0, allow_none=True),
    "horizon": Number(1, integer=True, allow_none=True),
    "threshold": Number(0, allow_none=True),
    "collector.num_workers": Number(1, integer=True),
    "collector.frames_per_batch": Number(1, integer=True),
    "collector.total_frames": Number(1, integer=True),
    "collector.num_envs": Number(1, integer=True),
    "eval.interval_frames": Number(1, integer=True),
    "eval.episodes": Number(1, integer=True),
    "checkpoint.interval_frames": Number(1, integer=True),
    "checkpoint.keep": Number(1, integer=True),
    "loss.alpha": Number(0, 1, open_low=True, allow_none=True),
    "loss.num_components": Number(1, integer=True),
    "loss.blend": Number(0, 1),
    "loss.num_samples": Number(1, integer=True),
    "network.hidden_size": Number(1, integer=True),
    "network.hidden_layers": Number(1, integer=True),
}
# Named choices whose null means the preset's value (or, for compile.mode, torch's default).
NULLABLE_CHOICES = ("loss.regression", "loss.dual", "loss.positive_map", "compile.mode")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
SWITCHES = ("progress_bar", "compile.compile", "compile.cudagraphs", "compile.bellman_em")
# Switches whose null means the preset's value.
NULLABLE_SWITCHES = ("loss.reseed_dead", "loss.nonnegative_loc", "loss.scvar_excess", "loss.nonnegative_coefficient")
COMMON_CHOICES = {
    "env": ENVS,
    "collector.kind": COLLECTORS,
    "collector.backend": ("gloo", "nccl"),
    "collector.launcher": ("mp", "submitit"),
    "logger.backend": LOGGERS,
    "loss.regression": REGRESSIONS,
    "loss.positive_map": POSITIVE_MAPS,
    "compile.mode": COMPILE_MODES,
}


@dataclass(frozen=True)
class Recipe:
    """What one recipe accepts beyond the common keys: its presets, numeric ranges and named choices."""

    algorithms: Mapping[str, Algorithm]
    numbers: Mapping[str, Number] = field(default_factory=dict)
    choices: Mapping[str, object] = field(default_factory=dict)


RECIPES = {
    "sac_scvar": Recipe(
        ALGORITHMS,
        {
            "collector.init_random_frames": Number(0, integer=True),
            "replay_buffer.size": Number(1, integer=True),
            "optim.batch_size": Number(1, integer=True),
            "optim.utd_ratio": Number(0, open_low=True),
            "optim.target_update_tau": Number(0, 1, open_low=True),
            "loss.dual_cap": Number(0, open_low=True),
            "loss.dual_warmup": Number(0, integer=True),
        },
        {"replay_buffer.storage": STORAGES, "loss.dual": DUALS},
    ),
    "ppo_scvar": Recipe(
        PPO_ALGORITHMS,
        {
            "loss.clip_epsilon": Number(0, 1, open_low=True),
            "loss.gae_lambda": Number(0, 1),
            "loss.entropy_coeff": Number(0),
            "loss.critic_coeff": Number(0),
            "optim.num_epochs": Number(1, integer=True),
            "optim.minibatch_size": Number(1, integer=True),
            "optim.max_grad_norm": Number(0, open_low=True),
            "optim.target_update_tau": Number(0, 1, open_low=True),
            "loss.dual_cap": Number(0, open_low=True),
            "loss.dual_warmup": Number(0, integer=True),
        },
        {"loss.dual_signal": DUAL_SIGNALS, "loss.dual": ("batch", "statewise")},
    ),
}


def _get(config: Mapping, dotted: str):
    value = config
    for part in dotted.split("."):
        if not isinstance(value, Mapping) or part not in value:
            raise ConfigError(f"invalid configuration: missing key {dotted!r}")
        value = value[part]
    return value


def validate_config(config: Mapping, recipe: Recipe) -> None:
    """Raise :class:`ConfigError` listing every problem of a recipe configuration (a mapping, e.g. an OmegaConf
    ``DictConfig``)."""
    problems = []
    for key, accepted in {"algorithm": recipe.algorithms, **COMMON_CHOICES, **recipe.choices}.items():
        value = _get(config, key)
        if value is None and key in NULLABLE_CHOICES:
            continue
        if value not in accepted:
            problems.append(f"{key}={value!r} is not one of {sorted(accepted)}")
    for key in ("device", "env_device"):
        problem = _device_problem(key, _get(config, key))
        problems += [problem] if problem else []
    for key in SWITCHES:
        if not isinstance(_get(config, key), bool):
            problems.append(f"{key}={_get(config, key)!r} must be true or false")
    for key in NULLABLE_SWITCHES:
        if _get(config, key) is not None and not isinstance(_get(config, key), bool):
            problems.append(f"{key}={_get(config, key)!r} must be true, false or null (the preset's)")
    loss = _get(config, "loss")
    if loss.get("dual") == "statewise" and loss.get("dual_signal", "states") != "states":
        problems.append(f"loss.dual=statewise needs loss.dual_signal=states (got {loss['dual_signal']!r})")
    if _get(config, "compile.cudagraphs") is True and not str(_get(config, "device")).startswith("cuda"):
        problems.append("compile.cudagraphs=true needs device=cuda (CUDA graphs capture GPU work)")
    preset = recipe.algorithms.get(_get(config, "algorithm"))
    gmm_critic = preset is not None and preset.cost_critic == "gmm"
    if gmm_critic and _get(config, "compile.bellman_em") is True and not str(_get(config, "device")).startswith("cuda"):
        problems += [problem] if (problem := _cpp_compiler_problem()) else []
    for key in _get(config, "optim.lr"):
        problem = Number(0, open_low=True).problem(f"optim.lr.{key}", _get(config, f"optim.lr.{key}"))
        problems += [problem] if problem else []
    for key, rule in {**COMMON_NUMBERS, **recipe.numbers}.items():
        problem = rule.problem(key, _get(config, key))
        problems += [problem] if problem else []
    if not problems:
        frames, batch = _get(config, "collector.total_frames"), _get(config, "collector.frames_per_batch")
        envs, workers, kind = (
            _get(config, key) for key in ("collector.num_envs", "collector.num_workers", "collector.kind")
        )
        if frames < batch:
            problems.append(f"collector.total_frames={frames} is smaller than collector.frames_per_batch={batch}")
        elif frames % batch:
            problems.append(f"collector.total_frames={frames} must be a multiple of collector.frames_per_batch={batch}")
        if ENVS[_get(config, "env")].family == "safety_gymnasium" and envs != 1:
            problems.append(
                "collector.num_envs > 1 is not available for the Safety-Gymnasium tasks; use collector.num_workers"
            )
        per_worker = batch // (1 if kind == "single" else workers)
        if per_worker % envs or (kind != "single" and batch % workers):
            problems.append(
                f"collector.frames_per_batch={batch} must split evenly over {1 if kind == 'single' else workers} "
                f"worker(s) and collector.num_envs={envs} batched copies"
            )
    if problems:
        raise ConfigError("invalid configuration:\n  - " + "\n  - ".join(problems))


def _device_problem(key: str, value) -> str | None:
    import torch

    if not isinstance(value, str) or value.split(":")[0] not in ("cpu", "cuda"):
        return f"{key}={value!r} is not one of ['cpu', 'cuda', 'cuda:<index>']"
    if value.startswith("cuda") and not torch.cuda.is_available():
        return f"{key}={value!r} but CUDA is not available here; use {key}=cpu"
    return None


@dataclass(frozen=True)
class Settings:
    """A run's configuration resolved with its environment's facts: what every part of a run reads."""

    config: Mapping
    """The recipe configuration as stored in the run directory."""
    algorithm: Algorithm
    env: EnvInfo
    cost_limit: float
    """D: ``cost_limit``, else the env's."""
    horizon: int
    """T: ``horizon``, else the env's."""
    threshold: float
    """d: ``threshold``, else Eq. 19 from D, T and gamma."""
    hidden: tuple[int, ...]
    """The hidden layer sizes of every network."""
    constraint: ConstraintOptions
    """The preset's constraint settings from the ``loss`` section (the GMM head's ``loc_range`` defaults to the
    env's range of discounted cost returns)."""


def _cpp_compiler_problem() -> str | None:
    """Why torch.compile cannot build CPU kernels here (it needs a C++ compiler), or None."""
    from torch._inductor.cpp_builder import get_cpp_compiler

    try:
        get_cpp_compiler()
    except Exception as error:  # inductor raises its own exception types, which vary between torch versions
        return f"compile.bellman_em=true on a CPU needs a C++ compiler for torch.compile ({error}); set it false"
    return None


def resolve_settings(config: Mapping) -> Settings:
    """The :class:`Settings` of a validated recipe configuration."""
    info = ENVS[config["env"]]
    gamma = config["gamma"]
    cost_limit = info.cost_limit if config["cost_limit"] is None else float(config["cost_limit"])
    horizon = info.horizon if config["horizon"] is None else int(config["horizon"])
    threshold = (
        discounted_threshold(cost_limit, gamma, horizon) if config["threshold"] is None else float(config["threshold"])
    )
    hidden = (config["network"]["hidden_size"],) * config["network"]["hidden_layers"]
    loss = config["loss"]
    options = ConstraintOptions(
        alpha=loss["alpha"],
        hidden=hidden,
        num_components=loss["num_components"],
        regression=loss["regression"],
        blend=loss["blend"],
        num_samples=loss["num_samples"],
        weight_floor=loss["weight_floor"],
        scvar_excess=loss.get("scvar_excess"),  # absent from runs stored before the option
        reseed_dead=loss["reseed_dead"],
        nonnegative_loc=loss["nonnegative_loc"],
        positive_map=loss.get("positive_map"),  # absent from runs stored before the option
        augmented_scale=loss["augmented_scale"],
        nonnegative_coefficient=loss["nonnegative_coefficient"],
        **{key: loss[key] for key in ("dual", "dual_cap", "dual_warmup") if key in loss},
        loc_range=tuple(loss["loc_range"] or (0.0, info.max_cost_return(gamma))),
    )
    algorithm = {**ALGORITHMS, **PPO_ALGORITHMS}[config["algorithm"]]
    return Settings(config, algorithm, info, cost_limit, horizon, threshold, hidden, options)
