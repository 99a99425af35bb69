"""A recipe's configuration checked before any work: every problem listed at once, with the accepted values. The
checked configuration is then resolved once into :class:`~torchrl_scvar.training.settings.Settings`.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from torchrl_scvar._validation import Choice, Number, Switch
from torchrl_scvar.bellman_em import compiled_em_problem
from torchrl_scvar.envs import ENVS
from torchrl_scvar.objectives import ALGORITHMS, DUAL_SIGNALS, PPO_ALGORITHMS, Algorithm
from torchrl_scvar.objectives.options import ignored_by_preset, option_keys, risk_signal_problem
from torchrl_scvar.training.factories import COLLECTORS, LOGGERS, STORAGES

__all__ = ["RECIPES", "ConfigError", "Recipe", "validate_config"]


class ConfigError(ValueError):
    """A configuration that cannot run; the message lists every problem found."""


COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
COMMON_RULES = {
    "env": Choice(ENVS),
    "gamma": Number(0, 1, open_low=True),
    "seed": Number(0, integer=True),
    "threads": Number(1, integer=True, allow_none=True),
    "cost_limit": Number(0, allow_none=True),
    "horizon": Number(1, integer=True, allow_none=True),
    "threshold": Number(0, allow_none=True),
    "progress_bar": Switch(),
    "collector.kind": Choice(COLLECTORS),
    "collector.backend": Choice(("gloo", "nccl")),
    "collector.launcher": Choice(("mp", "submitit")),
    "collector.num_workers": Number(1, integer=True),
    "collector.frames_per_batch": Number(1, integer=True),
    "collector.total_frames": Number(1, integer=True),
    "collector.num_envs": Number(1, integer=True),
    "eval.interval_frames": Number(1, integer=True),
    "eval.episodes": Number(1, integer=True),
    "checkpoint.interval_frames": Number(1, integer=True),
    "checkpoint.keep": Number(1, integer=True),
    "logger.backend": Choice(LOGGERS),
    "network.hidden_size": Number(1, integer=True),
    "network.hidden_layers": Number(1, integer=True),
    "compile.compile": Switch(),
    "compile.cudagraphs": Switch(),
    "compile.mode": Choice(COMPILE_MODES, allow_none=True),
}
"""The keys every recipe reads, beside the constraint's options (:func:`~torchrl_scvar.objectives.options.option_keys`,
declared once with :class:`~torchrl_scvar.objectives.ConstraintOptions`)."""


@dataclass(frozen=True)
class Recipe:
    """What one recipe accepts beyond the common keys and the constraint's options: its script, presets and rules."""

    script: str
    algorithms: Mapping[str, Algorithm]
    rules: Mapping[str, Number | Choice | Switch] = field(default_factory=dict)
    """The recipe's own keys, and its narrower rule for an option's key where it accepts less."""


RECIPES = {
    "sac_scvar": Recipe(
        "recipes/sac_scvar.py",
        ALGORITHMS,
        {
            "collector.init_random_frames": Number(0, integer=True),
            "replay_buffer.size": Number(1, integer=True),
            "replay_buffer.storage": Choice(STORAGES),
            "optim.batch_size": Number(1, integer=True),
            "optim.utd_ratio": Number(0, open_low=True),
            "optim.target_update_tau": Number(0, 1, open_low=True),
            "loss.entropy_init": Number(0, open_low=True),
            "loss.target_entropy": Number(names=("auto",), allow_none=True),
        },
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
            # SafePPOLoss's own signal (a state-value critic's), and its duals
            "loss.dual_signal": Choice(DUAL_SIGNALS),
            "loss.dual": Choice(("batch", "statewise"), allow_none=True),
        },
    ),
}


def _has(config: Mapping, dotted: str) -> bool:
    value = config
    for part in dotted.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return False
        value = value[part]
    return True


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
    if algorithm not in recipe.algorithms and not elsewhere:
        problems.append(f"algorithm={algorithm!r} is not one of {sorted(recipe.algorithms)}")
    problems += _override_problems(config, recipe, overrides)
    for key in ("device", "env_device"):
        problem = _device_problem(key, _get(config, key))
        problems += [problem] if problem else []
    loss = _get(config, "loss")
    if algorithm in PPO_ALGORITHMS and loss.get("dual") == "statewise" and loss.get("dual_signal") != "states":
        problems.append(f"loss.dual=statewise needs loss.dual_signal=states (got {loss['dual_signal']!r})")
    if algorithm in PPO_ALGORITHMS and PPO_ALGORITHMS[algorithm].policy_step == "spectral_trust_region":
        if loss.get("alpha") is not None and not 0 < loss["alpha"] < 1:
            problems.append(
                f"loss.alpha={loss['alpha']} must be in (0, 1) for {algorithm} (its spectrum is CVaR_alpha)"
            )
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
    options = {key: option.metadata["accepted"] for key, option in option_keys().items()}
    for key, rule in {**COMMON_RULES, **options, **recipe.rules}.items():
        if key in COMMON_RULES or _has(config, key):  # a recipe's config holds the options it reads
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


# Keys outside the options of ConstraintOptions that only a constrained preset reads.
CONSTRAINT_KEYS = ("threshold", "optim.lr.cost_critic", "optim.lr.lagrange")
# The keys of a learned multiplier (SafePPOLoss's), and of a cost critic: CPPO has neither, SDPO no multiplier.
MULTIPLIER_KEYS = ("loss.dual_signal", "loss.dual", "loss.dual_cap", "loss.dual_warmup", "optim.lr.lagrange")
CRITIC_KEYS = ("optim.lr.cost_critic", "optim.target_update_tau")
PPO_CLIP_KEYS = ("loss.clip_epsilon", "loss.entropy_coeff", "loss.critic_coeff", "loss.gae_lambda")


def ignored_option(key: str, name: str, algorithm: Algorithm, config: Mapping) -> str | None:
    """Why the option ``key`` has no effect for the preset ``name`` (``algorithm``) of ``config``, or None."""
    if key in CONSTRAINT_KEYS and not algorithm.constrained:
        return "it has no cost constraint"
    if algorithm.policy_step != "penalty" and key in MULTIPLIER_KEYS + (() if algorithm.cost_critic else CRITIC_KEYS):
        return f"its policy step, {algorithm.policy_step}, learns no multiplier by gradient and no other critic"
    if algorithm.trust_region and key in PPO_CLIP_KEYS:
        return "its policy step is a trust-region step, not PPO's clipped surrogate"
    option = option_keys().get(key)
    if option is None or (name in PPO_ALGORITHMS and key == "loss.dual_signal"):  # SafePPOLoss's own signal
        return None
    preset = dict(algorithm.options)
    dual = config["loss"].get("dual") or preset.get("dual", "batch")
    signal = config["loss"].get("dual_signal") or preset.get("dual_signal", "critic")
    if reason := ignored_by_preset(option.name, algorithm, dual, signal):
        return reason
    return risk_signal_problem(signal, algorithm) if key == "loss.dual_signal" else None


def _device_problem(key: str, value) -> str | None:
    import torch

    if not isinstance(value, str) or value.split(":")[0] not in ("cpu", "cuda"):
        return f"{key}={value!r} is not one of ['cpu', 'cuda', 'cuda:<index>']"
    if value.startswith("cuda") and not torch.cuda.is_available():
        return f"{key}={value!r} but CUDA is not available here; use {key}=cpu"
    return None
