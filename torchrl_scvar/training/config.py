"""Checks of a recipe configuration, all before any work starts: a bad name or an impossible number is reported at
once, with the accepted values, not as a stack trace ten minutes into a run."""

from __future__ import annotations

from collections.abc import Mapping

from torchrl_scvar.envs import ENVS

__all__ = ["COLLECTORS", "LOGGERS", "ConfigError", "Number", "validate_config"]

COLLECTORS = ("single", "multi_sync", "multi_async", "distributed", "ray")
LOGGERS = ("csv", "tensorboard", "wandb")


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
    "loss.alpha": Number(0, 1, open_low=True, allow_none=True),
    "loss.num_components": Number(1, integer=True),
    "loss.blend": Number(0, 1),
    "loss.num_samples": Number(1, integer=True),
    "network.hidden_size": Number(1, integer=True),
    "network.hidden_layers": Number(1, integer=True),
}


def _get(config: Mapping, dotted: str):
    value = config
    for part in dotted.split("."):
        if not isinstance(value, Mapping) or part not in value:
            raise ConfigError(f"invalid configuration: missing key {dotted!r}")
        value = value[part]
    return value


def validate_config(config: Mapping, algorithms: Mapping, numbers: Mapping[str, Number]) -> None:
    """Raise :class:`ConfigError` listing every problem of a recipe configuration.

    Args:
        config: the recipe's configuration (a mapping, e.g. an OmegaConf ``DictConfig``).
        algorithms: the presets the recipe accepts.
        numbers: the recipe's own numeric keys and ranges, on top of the common ones.
    """
    problems = []
    for key, accepted in (
        ("algorithm", algorithms),
        ("env", ENVS),
        ("collector.kind", COLLECTORS),
        ("logger.backend", LOGGERS),
        ("loss.regression", ("parameters", "moments")),
    ):
        value = _get(config, key)
        if value not in accepted:
            problems.append(f"{key}={value!r} is not one of {sorted(accepted)}")
    for key in _get(config, "optim.lr"):
        problem = Number(0, open_low=True).problem(f"optim.lr.{key}", _get(config, f"optim.lr.{key}"))
        problems += [problem] if problem else []
    for key, rule in {**COMMON_NUMBERS, **numbers}.items():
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
