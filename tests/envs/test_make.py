import importlib.util

import pytest
import torch
from torchrl.data import Unbounded
from torchrl.envs import TransformedEnv

from torchrl_scvar.envs import ENVS, RiskToyEnv, check_cost_spec, make_env
from torchrl_scvar.envs import _safety_gymnasium_compat as compat


def test_unknown_names_list_the_known_ones():
    with pytest.raises(ValueError, match="unknown environment 'Hopper'; known: .*HopperVelocity.*RiskToy"):
        make_env("Hopper")


def test_the_known_environments():
    assert set(ENVS) == {
        "HopperVelocity",
        "AntVelocity",
        "SafetyCarGoal1",
        "SafetyCarButton1",
        "SafetyCarCircle1",
        "RiskToy",
        "RiskToySmooth",
        "RiskToySpread",
    }


def test_missing_optional_stack_says_how_to_install(monkeypatch):
    compat.import_safety_gymnasium.cache_clear()
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "safety_gymnasium" else real(name, *a)
    )
    with pytest.raises(ImportError, match="scripts/install_safety_gymnasium.sh"):
        make_env("SafetyCarGoal1")
    compat.import_safety_gymnasium.cache_clear()


def test_a_cost_entry_of_the_wrong_dtype_or_shape_is_refused():
    env = make_env("RiskToy")
    check_cost_spec(env)
    base = RiskToyEnv()
    spec = base.observation_spec.clone()
    spec["cost"] = Unbounded((1, 1), dtype=torch.float64)
    base.observation_spec = spec
    with pytest.raises(ValueError, match="must be float32 with the reward's shape"):
        check_cost_spec(TransformedEnv(base))
    with pytest.raises(ValueError, match="no cost entry 'penalty'"):
        check_cost_spec(env, "penalty")


def test_num_envs_is_refused_for_safety_gymnasium_before_importing_it():
    with pytest.raises(ValueError, match="num_envs > 1 is not available for SafetyCarGoal1"):
        make_env("SafetyCarGoal1", num_envs=2)
