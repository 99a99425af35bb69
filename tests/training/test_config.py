"""The configuration resolved once with the env's facts."""

import pytest

from recipes import compose_config
from tests.training.helpers import toy_config
from torchrl_scvar.training.config import RECIPES, validate_config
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
