"""A recipe's configuration checked before any work: every problem listed at once, with the accepted values. The
checked configuration is then resolved once into :class:`~torchrl_scvar.training.settings.Settings`.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from torchrl_scvar.bellman_em import compiled_em_problem
from torchrl_scvar.envs import ENVS
from torchrl_scvar.modules import POSITIVE_MAPS
from torchrl_scvar.objectives import (
    ALGORITHMS,
    DUAL_SIGNALS,
    DUALS,
    MEASURED_SIGNALS,
    PPO_ALGORITHMS,
    REGRESSIONS,
    Algorithm,
)
from torchrl_scvar.objectives.presets import ACTOR_RISKS, TAIL_RISKS
from torchrl_scvar.training.factories import COLLECTORS, LOGGERS, STORAGES

__all__ = ["RECIPES", "ConfigError", "Number", "Recipe", "validate_config"]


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
NULLABLE_CHOICES = (
    "loss.regression",
    "loss.dual",
    "loss.positive_map",
    "compile.mode",
    "loss.dual_signal",
    "loss.actor_risk",
)
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
SWITCHES = ("progress_bar", "compile.compile", "compile.cudagraphs")
# Switches whose null means the preset's value (for compile.bellman_em: on where torch can compile it).
NULLABLE_SWITCHES = (
    "loss.reseed_dead",
    "loss.nonnegative_loc",
    "loss.scvar_excess",
    "loss.nonnegative_coefficient",
    "compile.bellman_em",
)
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
    """What one recipe accepts beyond the common keys: its script, presets, numeric ranges and named choices."""

    script: str
    algorithms: Mapping[str, Algorithm]
    numbers: Mapping[str, Number] = field(default_factory=dict)
    choices: Mapping[str, object] = field(default_factory=dict)
    nullable_switches: tuple[str, ...] = ()


RECIPES = {
    "sac_scvar": Recipe(
        "recipes/sac_scvar.py",
        ALGORITHMS,
        {
            "collector.init_random_frames": Number(0, integer=True),
            "replay_buffer.size": Number(1, integer=True),
            "optim.batch_size": Number(1, integer=True),
            "optim.utd_ratio": Number(0, open_low=True),
            "optim.target_update_tau": Number(0, 1, open_low=True),
            "loss.dual_cap": Number(0, open_low=True),
            "loss.dual_warmup": Number(0, integer=True),
            "loss.dual_window": Number(1, integer=True),
            "loss.dual_warmup_frames": Number(0, integer=True),
        },
        {
            "replay_buffer.storage": STORAGES,
            "loss.dual": DUALS,
            "loss.dual_signal": ("critic", *MEASURED_SIGNALS),
            "loss.actor_risk": ACTOR_RISKS,
        },
        ("loss.normalize_actor",),
    ),
    "ppo_scvar": Recipe(
        "recipes/ppo_scvar.py",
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


def validate_config(config: Mapping, recipe: Recipe, overrides: Sequence[str] = ()) -> None:
    """Raise :class:`ConfigError` listing every problem of a recipe configuration (a mapping, e.g. an OmegaConf
    ``DictConfig``); ``overrides``, the command line's ``key=value`` items, are refused where they add a key
    (``+key=...``) or set an option the preset does not use (:func:`ignored_option`)."""
    problems = []
    algorithm = _get(config, "algorithm")
    elsewhere = [other.script for other in RECIPES.values() if algorithm in other.algorithms]
    if algorithm not in recipe.algorithms and elsewhere:
        problems.append(f"algorithm={algorithm!r} is a preset of {elsewhere[0]}: run it there")
    for key, accepted in {**COMMON_CHOICES, **recipe.choices}.items():
        value = _get(config, key)
        if value is None and key in NULLABLE_CHOICES:
            continue
        if value not in accepted:
            problems.append(f"{key}={value!r} is not one of {sorted(accepted)}")
    if algorithm not in recipe.algorithms and not elsewhere:
        problems.append(f"algorithm={algorithm!r} is not one of {sorted(recipe.algorithms)}")
    problems += _override_problems(config, recipe, overrides)
    for key in ("device", "env_device"):
        problem = _device_problem(key, _get(config, key))
        problems += [problem] if problem else []
    for key in SWITCHES:
        if not isinstance(_get(config, key), bool):
            problems.append(f"{key}={_get(config, key)!r} must be true or false")
    for key in (*NULLABLE_SWITCHES, *recipe.nullable_switches):
        if _get(config, key) is not None and not isinstance(_get(config, key), bool):
            problems.append(f"{key}={_get(config, key)!r} must be true, false or null (the preset's)")
    loss = _get(config, "loss")
    if loss.get("dual") == "statewise" and loss.get("dual_signal", "states") != "states":
        problems.append(f"loss.dual=statewise needs loss.dual_signal=states (got {loss['dual_signal']!r})")
    if _get(config, "compile.cudagraphs") is True and not str(_get(config, "device")).startswith("cuda"):
        problems.append("compile.cudagraphs=true needs device=cuda (CUDA graphs capture GPU work)")
    preset = recipe.algorithms.get(algorithm)
    gmm_critic = preset is not None and preset.cost_critic == "gmm"
    if gmm_critic and _get(config, "compile.bellman_em") is True and not str(_get(config, "device")).startswith("cuda"):
        if problem := compiled_em_problem("cpu"):
            problems.append(f"compile.bellman_em=true on a CPU: {problem}; set it false, or null to fall back")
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
        warmup = config["collector"].get("init_random_frames", 0)
        if frames < batch:
            problems.append(f"collector.total_frames={frames} is smaller than collector.frames_per_batch={batch}")
        elif frames < warmup:
            problems.append(
                f"collector.total_frames={frames} ends inside the warm-up (collector.init_random_frames={warmup}): "
                "no update would run; lower init_random_frames or raise total_frames"
            )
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


def _override_key(override: str) -> tuple[str, str]:
    """``(prefix, key)`` of a Hydra command-line override: ``+``, ``++``, ``~`` or ``""``, and the dotted key."""
    key = override.split("=", 1)[0]
    prefix = key[: len(key) - len(key.lstrip("+~"))]
    return prefix, key[len(prefix) :]


def _override_problems(config: Mapping, recipe: Recipe, overrides: Sequence[str]) -> list[str]:
    problems = []
    for override in overrides:
        prefix, key = _override_key(override)
        if key in ("resume", "hydra") or key.startswith("hydra."):
            continue
        if prefix in ("+", "++", "~"):
            known = [name for name in _dotted_keys(config) if name != key]
            close = difflib.get_close_matches(key, known, n=1)
            hint = f"; did you mean {close[0]}?" if close else ""
            problems.append(f"{override!r}: this recipe reads no {key!r} ({prefix}key adds or removes a key){hint}")
            continue
        preset = recipe.algorithms.get(config["algorithm"])
        if preset is not None and (reason := ignored_option(key, config["algorithm"], preset, config)):
            problems.append(f"{key}: no effect for algorithm={config['algorithm']} ({reason})")
    return problems


def _dotted_keys(config: Mapping, prefix: str = "") -> list[str]:
    keys = []
    for name, value in config.items():
        if name == "hydra":
            continue
        keys += _dotted_keys(value, f"{prefix}{name}.") if isinstance(value, Mapping) else [f"{prefix}{name}"]
    return keys


GMM_OPTIONS = (
    "loss.num_components",
    "loss.blend",
    "loss.num_samples",
    "loss.regression",
    "loss.reseed_dead",
    "loss.nonnegative_loc",
    "loss.positive_map",
    "loss.loc_range",
    "compile.bellman_em",
)
CONSTRAINT_OPTIONS = (
    "loss.dual",
    "loss.dual_signal",
    "loss.nonnegative_coefficient",
    "threshold",
    "optim.lr.cost_critic",
    "optim.lr.lagrange",
)


def ignored_option(key: str, name: str, algorithm: Algorithm, config: Mapping) -> str | None:
    """Why the option ``key`` has no effect for the preset ``name`` (``algorithm``) of ``config``, or None."""
    if not algorithm.constrained and (key in CONSTRAINT_OPTIONS + GMM_OPTIONS or key.startswith("loss.dual")):
        return "it has no cost constraint"
    if key == "loss.alpha" and algorithm.risk not in TAIL_RISKS:
        return f"its risk, {algorithm.risk}, has no tail level"
    if key in GMM_OPTIONS and algorithm.cost_critic != "gmm":
        return f"its cost critic is {algorithm.cost_critic}, not a GMM"
    if key == "loss.weight_floor" and algorithm.risk not in ("scvar", "max_scvar_mixture_cvar"):
        return "it is a weight floor of SCVaR's components"
    if key == "loss.scvar_excess" and algorithm.risk != "scvar":
        return "it is an excess of SCVaR's components"
    if key == "loss.actor_risk" and algorithm.cost_critic not in ("gmm", "gaussian"):
        return f"it reads a distribution, and its cost critic, {algorithm.cost_critic}, gives none"
    dual = config["loss"].get("dual") or dict(algorithm.options).get("dual", "batch")
    if key == "loss.augmented_scale" and dual != "batch":
        return f"the augmented term applies to loss.dual=batch, not {dual}"
    if key in ("loss.dual_cap", "loss.dual_warmup") and dual != "statewise":
        return f"it is the state-wise multiplier's, and loss.dual is {dual}"
    if config["algorithm"] in ALGORITHMS:
        signal = config["loss"].get("dual_signal") or dict(algorithm.options).get("dual_signal", "critic")
        if key in ("loss.dual_window", "loss.dual_warmup_frames") and signal == "critic":
            return "it is a measured multiplier's, and loss.dual_signal is critic"
        if key == "loss.dual_signal" and signal == "episode_risk" and algorithm.risk not in TAIL_RISKS:
            return f"episode_risk reads the preset's risk level, and its risk, {algorithm.risk}, has none"
    return None


def _device_problem(key: str, value) -> str | None:
    import torch

    if not isinstance(value, str) or value.split(":")[0] not in ("cpu", "cuda"):
        return f"{key}={value!r} is not one of ['cpu', 'cuda', 'cuda:<index>']"
    if value.startswith("cuda") and not torch.cuda.is_available():
        return f"{key}={value!r} but CUDA is not available here; use {key}=cpu"
    return None
