"""The presets as a library user builds them: the task's settings required or taken from the env, never another
task's; compiled Bellman-EM on by default with an eager fallback; each factory refuses the other family's presets;
numbers of any real type; a non-finite cost refused where it enters the loss."""

import math
import warnings

import numpy as np
import pytest
import torch

import torchrl_scvar.bellman_em as bellman_em_module
from tests.objectives.helpers import ACTION_DIM, OBSERVATION_DIM, make_batch, make_loss, make_networks
from tests.training.helpers import toy_config
from torchrl_scvar.envs import ENVS
from torchrl_scvar.modules import make_value
from torchrl_scvar.objectives import (
    ConstraintOptions,
    discounted_threshold,
    make_safe_ppo_loss,
    make_safe_sac_loss,
    task_constraint,
)
from torchrl_scvar.training.settings import resolve_settings

SIZES = dict(observation_dim=OBSERVATION_DIM, action_dim=ACTION_DIM)


def gmm_loss(threshold=1.0, **options):
    actor, qvalue = make_networks()
    options = ConstraintOptions(hidden=(16,), num_samples=32, **{"loc_range": (0.0, 100.0), **options})
    return make_safe_sac_loss("gmm_ssac", actor, qvalue, threshold=threshold, options=options, **SIZES)


@pytest.mark.parametrize("env", sorted(ENVS))
def test_task_constraint_is_eq_19_and_the_range_of_discounted_cost_returns(env, tmp_path):
    info, gamma = ENVS[env], 0.99
    task = task_constraint(env, gamma)
    assert task.threshold == pytest.approx(info.cost_limit * (1 - gamma**info.horizon) / ((1 - gamma) * info.horizon))
    largest = info.max_step_cost * (1 - gamma**info.horizon) / (1 - gamma)
    assert task.loc_range == (0.0, pytest.approx(min(largest, info.max_episode_cost or math.inf)))
    # The recipes read the same helper: a library user who calls it builds what the recipe builds.
    settings = resolve_settings(toy_config(tmp_path, f"env={env}"))
    assert (settings.threshold, settings.constraint.loc_range) == (task.threshold, task.loc_range)


def test_task_constraint_takes_a_users_limit_horizon_or_threshold():
    assert task_constraint("HopperVelocity", 0.99, cost_limit=10).threshold == pytest.approx(1.0, abs=1e-4)
    assert task_constraint("HopperVelocity", 0.99, horizon=500).threshold == discounted_threshold(25, 0.99, 500)
    assert task_constraint("HopperVelocity", threshold=np.float32(0.5)).threshold == 0.5
    with pytest.raises(ValueError, match="unknown environment 'Hopper'"):
        task_constraint("Hopper")


def test_a_gmm_preset_needs_the_tasks_cost_return_range():
    actor, qvalue = make_networks()
    with pytest.raises(ValueError, match="'gmm_ssac' needs options.loc_range, the range of the task's discounted"):
        make_safe_sac_loss("gmm_ssac", actor, qvalue, threshold=1.0, options=ConstraintOptions(hidden=(16,)), **SIZES)
    # A critic without a GMM head has no range to spread.
    make_safe_sac_loss("sac_lag", actor, qvalue, threshold=1.0, options=ConstraintOptions(hidden=(16,)), **SIZES)


def test_a_constrained_preset_needs_its_threshold():
    actor, qvalue = make_networks()
    with pytest.raises(ValueError, match="'sac_lag' needs threshold, the per-step threshold d"):
        make_safe_sac_loss("sac_lag", actor, qvalue, options=ConstraintOptions(hidden=(16,)), **SIZES)
    assert make_safe_sac_loss("sac", actor, qvalue, **SIZES).constraint is None


def test_each_factory_refuses_the_other_familys_presets():
    actor, qvalue = make_networks()
    with pytest.raises(ValueError, match="'gmm_sppo' is not a preset of make_safe_sac_loss: build it with make_safe_"):
        make_safe_sac_loss("gmm_sppo", actor, qvalue, threshold=1.0, **SIZES)
    with pytest.raises(ValueError, match="'sac_lag' is not a preset of make_safe_ppo_loss: build it with make_safe_s"):
        make_safe_ppo_loss("sac_lag", actor, make_value(OBSERVATION_DIM, (8,)), observation_dim=5, threshold=1.0)


@pytest.mark.parametrize("threshold", [np.float32(1.5), np.float64(1.5), np.int64(1), 1])
def test_numpy_scalars_are_numbers(threshold):
    loss = gmm_loss(threshold=threshold)
    assert loss.constraint.threshold == float(threshold) and isinstance(loss.constraint.threshold, float)


@pytest.mark.parametrize("threshold", [-1.0, float("nan"), "1.0", True])
def test_a_threshold_that_is_not_a_number_at_least_0_is_refused(threshold):
    with pytest.raises(ValueError, match="threshold must be a number >= 0"):
        gmm_loss(threshold=threshold)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_cost_is_refused_where_it_enters_the_loss(bad):
    batch = make_batch()
    batch["next", "cost"][3] = bad
    with pytest.raises(ValueError, match=r"the cost at \('next', 'cost'\) has NaN or infinite values"):
        gmm_loss()(batch)


def test_compiled_bellman_em_is_on_by_default_where_torch_can_compile_it():
    critic = gmm_loss().constraint.cost_critic
    assert critic.compiled_em is None
    assert critic._compiled_em_on("cpu") == (bellman_em_module.compiled_em_problem("cpu") is None)
    assert critic._compiled_em_on("cuda")
    assert not gmm_loss(compiled_em=False).constraint.cost_critic._compiled_em_on("cpu")


def test_a_compile_that_fails_warns_once_and_runs_the_same_code_eagerly(monkeypatch):
    def failing(function):
        def compile_error(*args):
            raise RuntimeError("C++ compile error\ng++: not found")

        return compile_error

    monkeypatch.setattr(bellman_em_module, "_compiled", failing)
    monkeypatch.setattr(bellman_em_module, "_COMPILE_FAILURE", [])
    loss, batch = gmm_loss(compiled_em=True), make_batch()
    with pytest.warns(RuntimeWarning, match=r"compiled Bellman-EM is not available here \(C\+\+ compile error\)"):
        torch.manual_seed(0)
        fallback = loss(batch.clone())
    with warnings.catch_warnings(record=True) as later:
        warnings.simplefilter("always")
        loss(batch.clone())
    assert not [w for w in later if "Bellman-EM" in str(w.message)]  # it warns once
    loss.constraint.cost_critic.compiled_em = False
    torch.manual_seed(0)
    eager = loss(batch.clone())
    torch.testing.assert_close(fallback["loss_cost_critic"], eager["loss_cost_critic"])


def test_actor_risk_steers_the_actor_and_leaves_the_value_the_dual_reads():
    from torchrl_scvar import MixtureCVaR, SCVaR, SteeredRisk

    plain, steered = gmm_loss(), gmm_loss(actor_risk="mixture_cvar")
    assert isinstance(steered.constraint.risk, SteeredRisk)
    assert isinstance(steered.constraint.risk.value, SCVaR) and isinstance(
        steered.constraint.risk.direction, MixtureCVaR
    )
    steered.load_state_dict(plain.state_dict())
    batch = make_batch()
    torch.manual_seed(0)
    loss_plain, _ = plain.actor_loss(batch.clone())
    torch.manual_seed(0)
    loss_steered, _ = steered.actor_loss(batch.clone())
    torch.testing.assert_close(loss_steered, loss_plain)  # the same value: the penalty reads SCVaR

    def actor_gradient(loss, value):
        loss.zero_grad()
        value.backward()
        return torch.cat([p.grad.flatten() for p in loss.actor_network_params.values(True, True) if p.grad is not None])

    assert not torch.allclose(actor_gradient(plain, loss_plain), actor_gradient(steered, loss_steered))


def test_actor_risk_is_checked_where_it_enters():
    with pytest.raises(ValueError, match="actor_risk=.cvar. is not one of"):
        ConstraintOptions(actor_risk="cvar")
    actor, qvalue = make_networks()
    with pytest.raises(ValueError, match="actor_risk='mixture_cvar' reads a distribution"):
        make_safe_sac_loss(
            "sac_lag", actor, qvalue, threshold=1.0, options=ConstraintOptions(actor_risk="mixture_cvar"), **SIZES
        )
    measured = {"dual": "statewise", "dual_signal": "episode_cost", "alpha": 0.5}
    for algorithm in ("sac_lag", "cal"):  # no distribution to read a tail from; their own risk and the mean are fine
        with pytest.raises(ValueError, match="measured_actor_risk='cvar_bound' reads a distribution; .* use"):
            make_loss(algorithm, **measured, measured_actor_risk="cvar_bound")
        make_loss(algorithm, **measured, measured_actor_risk="expectation")


def test_gmm_ssac_measured_steers_its_actor_by_the_cvar_bound_at_the_cost_limit(tmp_path):
    settings = resolve_settings(toy_config(tmp_path, "algorithm=gmm_ssac_measured"))
    assert settings.resolved()["actor_risk"] == "cvar_bound"
    assert settings.resolved()["statewise_threshold"] == "cost_limit"
    from torchrl_scvar.envs import make_env
    from torchrl_scvar.risk import CVaRBound
    from torchrl_scvar.training.factories import make_sac_loss

    loss, _ = make_sac_loss(settings, make_env("RiskToy"))
    direction = loss.constraint.risk.direction
    assert isinstance(direction, CVaRBound) and direction.threshold == settings.cost_limit
    assert loss.constraint.threshold == settings.cost_limit
    # What the report and the plots compare the critic's risk with is the threshold the built loss holds it to.
    assert settings.constraint_threshold == ("D", loss.constraint.threshold)
    paper = resolve_settings(toy_config(tmp_path, "algorithm=gmm_ssac"))
    assert paper.resolved()["actor_risk"] == "constraint"
    assert paper.constraint_threshold == ("d", make_sac_loss(paper, make_env("RiskToy"))[0].constraint.threshold)
    assert paper.constraint_threshold[1] == pytest.approx(paper.threshold) and paper.threshold < paper.cost_limit


def test_gmm_ssac_measured_reads_a_window_of_5_episodes_and_a_users_window_wins(tmp_path):
    from torchrl_scvar.envs import make_env
    from torchrl_scvar.training.factories import make_sac_loss

    def measured(*overrides):
        settings = resolve_settings(toy_config(tmp_path, *overrides))
        return make_sac_loss(settings, make_env("RiskToy"))[0].constraint.measured

    assert resolve_settings(toy_config(tmp_path, "algorithm=gmm_ssac_measured")).resolved()["dual_window"] == 5
    preset = measured("algorithm=gmm_ssac_measured")
    assert (preset.signal, preset.costs.numel()) == ("episode_risk", 5)
    assert measured("algorithm=gmm_ssac_measured", "loss.dual_window=7").costs.numel() == 7
    assert measured("algorithm=sac_pid").costs.numel() == 10  # OmniSafe's window
