"""The configuration resolved once with the env's facts."""

import re

import pytest
from omegaconf import OmegaConf

from recipes import compose_config
from tests.training.helpers import toy_config
from torchrl_scvar.objectives.options import option_keys
from torchrl_scvar.training.config import RECIPES, ConfigError, validate_config
from torchrl_scvar.training.settings import resolve_settings


@pytest.mark.parametrize(
    "env, cost_limit, horizon, threshold",
    [("HopperVelocity", 25.0, 1000, 2.5), ("SafetyCarGoal1", 10.0, 1000, 1.0), ("SafetyCarCircle1", 25.0, 500, 4.967)],
)
def test_the_settings_give_the_env_limits_and_the_threshold_of_eq_19(tmp_path, env, cost_limit, horizon, threshold):
    settings = resolve_settings(toy_config(tmp_path, f"env={env}"))
    assert (settings.cost_limit, settings.horizon) == (cost_limit, horizon)
    assert settings.threshold == pytest.approx(threshold, abs=1e-3)
    # The GMM head starts spread over the discounted returns of at most one cost per step.
    assert settings.constraint.loc_range == pytest.approx((0.0, (1 - 0.99**horizon) / 0.01))


def test_overrides_win_over_the_env_facts(tmp_path):
    settings = resolve_settings(
        toy_config(tmp_path, "cost_limit=5", "horizon=20", "loss.loc_range=[0,3]", "loss.alpha=0.1", "gamma=1.0")
    )
    assert (settings.cost_limit, settings.horizon, settings.threshold) == (5.0, 20, 0.25)
    assert settings.constraint.loc_range == (0.0, 3.0) and settings.constraint.alpha == 0.1
    assert settings.hidden == (32, 32)
    assert resolve_settings(toy_config(tmp_path, "threshold=0.7")).threshold == 0.7


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_each_recipes_own_defaults_are_a_valid_configuration(recipe):
    validate_config(compose_config(recipe), RECIPES[recipe])  # what `python recipes/<recipe>.py` runs with


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_constraint_option_in_a_recipe_is_checked_by_its_declaration(recipe):
    """One declaration: each ConstraintOptions field a recipe's config holds is checked by the field's own rule,
    with a message naming the key, and reaches ConstraintOptions under the field's name."""
    config = compose_config(recipe)
    held = [key for key in option_keys() if key.split(".")[1] in config.get(key.split(".")[0], {})]
    assert "loss.alpha" in held and "compile.bellman_em" in held
    for key in held:
        broken = OmegaConf.to_container(config)
        section, name = key.split(".")
        broken[section][name] = "not-a-value"
        with pytest.raises(ConfigError, match=f"{re.escape(key)}='not-a-value'"):
            validate_config(broken, RECIPES[recipe])
    settings = resolve_settings(compose_config(recipe, ["loss.num_samples=7", "compile.bellman_em=false"]))
    assert (settings.constraint.num_samples, settings.constraint.compiled_em) == (7, False)
