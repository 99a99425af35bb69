"""A checked recipe configuration resolved once, with the environment's facts (D, T, d, the cost-return range), into
the :class:`Settings` everything downstream reads."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from torchrl_scvar.envs import ENVS, EnvInfo
from torchrl_scvar.objectives import (
    ALGORITHMS,
    PPO_ALGORITHMS,
    Algorithm,
    ConstraintOptions,
    constraint_threshold,
    task_constraint,
)
from torchrl_scvar.objectives.options import option_keys

__all__ = ["Settings", "resolve_settings"]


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

    @property
    def constraint_threshold(self) -> tuple[str, float]:
        """What the constraint holds the critic's risk to, named: ``("D", D)`` for a state-wise kappa(s) held to the
        episodic limit (``statewise_threshold="cost_limit"``, ``gmm_ssac_measured``), else ``("d", d)``."""
        options = self.constraint.for_preset(self.algorithm)
        value = constraint_threshold(options, self.threshold, self.cost_limit)
        return ("D" if options.statewise_threshold == "cost_limit" else "d"), value

    def target_entropy(self, action_dim: int) -> float | str:
        """SAC's entropy target: ``loss.target_entropy``, else the preset's per action dimension times
        ``action_dim``, else TorchRL's ``"auto"`` (``-action_dim``). A run stored before the key existed reads the
        preset's."""
        value = self.config["loss"].get("target_entropy")
        if value is not None:
            return value
        per_dim = self.algorithm.target_entropy_per_dim
        return "auto" if per_dim is None else per_dim * action_dim

    def resolved(self) -> dict[str, object]:
        """The values a run uses where its configuration says null (the preset's, the env's, Eq. 19's), flat:
        what the run directory and the loggers' hyperparameters record."""
        algorithm = self.algorithm
        options = self.constraint.for_preset(algorithm)
        values = {
            "algorithm": self.config["algorithm"],
            "env": self.config["env"],
            "seed": self.config["seed"],
            "gamma": self.config["gamma"],
            "cost_limit": self.cost_limit,
            "horizon": self.horizon,
            "threshold": self.threshold,
            "total_frames": self.config["collector"]["total_frames"],
        }
        if "target_entropy" in self.config["loss"]:  # the SAC recipe's
            per_dim = self.algorithm.target_entropy_per_dim
            preset = "auto" if per_dim is None else f"{per_dim:g} x dim(A)"
            chosen = self.config["loss"]["target_entropy"]
            values["target_entropy"] = preset if chosen is None else chosen
        if not algorithm.constrained:
            return values
        values.update(
            cost_critic=algorithm.cost_critic,
            risk=algorithm.risk,
            alpha=algorithm.alpha if options.alpha is None else options.alpha,
            dual=options.dual,
            dual_signal=options.dual_signal,
            dual_window=options.dual_window if options.dual_signal != "critic" else None,
            normalize_actor=options.normalize_actor,
            actor_risk=options.actor_risk,
            measured_actor_risk=options.measured_actor_risk,
            statewise_threshold=options.statewise_threshold if options.dual == "statewise" else None,
            nonnegative_target=options.nonnegative_target if algorithm.cost_critic != "gmm" else None,
            augmented_scale=algorithm.augmented_scale if options.augmented_scale is None else options.augmented_scale,
            nonnegative_coefficient=(
                algorithm.nonnegative_coefficient
                if options.nonnegative_coefficient is None
                else options.nonnegative_coefficient
            ),
        )
        if algorithm.cost_critic == "gmm":
            values.update(
                {name: getattr(options, name) for name in ("num_components", "blend", "num_samples", "loc_range")},
                regression=options.regression,
                weight_floor=options.weight_floor,
                scvar_excess=options.scvar_excess,
                reseed_dead=options.reseed_dead,
                nonnegative_loc=options.nonnegative_loc,
                positive_map=options.positive_map,
            )
        return {key: list(value) if isinstance(value, tuple) else value for key, value in values.items()}


def resolve_settings(config: Mapping) -> Settings:
    """The :class:`Settings` of a validated recipe configuration."""
    info = ENVS[config["env"]]
    gamma = config["gamma"]
    task = task_constraint(
        info, gamma, cost_limit=config["cost_limit"], horizon=config["horizon"], threshold=config["threshold"]
    )
    hidden = (config["network"]["hidden_size"],) * config["network"]["hidden_layers"]
    # A run stored before an option existed lacks its key, and gets the default; the PPO recipe's
    # loss.dual_signal is SafePPOLoss's own (states, initial, episode_cost).
    own_keys = ("loss.dual_signal",) if config["algorithm"] in PPO_ALGORITHMS else ()
    values = {}
    for key, option in option_keys().items():
        section, name = key.split(".")
        if name in config.get(section, {}) and key not in own_keys:
            values[option.name] = config[section][name]
    values["loc_range"] = tuple(values.get("loc_range") or task.loc_range)
    options = ConstraintOptions(hidden=hidden, **values)
    algorithm = {**ALGORITHMS, **PPO_ALGORITHMS}[config["algorithm"]]
    return Settings(config, algorithm, info, task.cost_limit, task.horizon, task.threshold, hidden, options)
