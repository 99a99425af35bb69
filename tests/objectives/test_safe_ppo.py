import pytest
import torch
from torchrl.collectors import Collector
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import generalized_advantage_estimate

from tests.objectives.helpers import split_options
from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor, make_cost_critic, make_value
from torchrl_scvar.objectives import (
    PPO_ALGORITHMS,
    ConstraintOptions,
    LagrangeMultiplier,
    SafePPOLoss,
    make_safe_ppo_loss,
)

# The presets of SafePPOLoss (CPPO and SDPO have their own losses: tests/objectives/test_cppo.py, test_sdpo.py).
PENALTY_PRESETS = sorted(name for name, preset in PPO_ALGORITHMS.items() if preset.policy_step == "penalty")
PPO_TERMS = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction")


def collected_batch(actor, frames=64, seed=0):
    collector = Collector(
        lambda: make_env("RiskToy", num_envs=4, seed=seed), actor, frames_per_batch=frames, total_frames=frames
    )
    data = next(iter(collector))
    collector.shutdown()
    return data


def make_loss(algorithm, seed=0, **kwargs):
    torch.manual_seed(seed)
    env = make_env("RiskToy")
    actor = make_actor(16, env.action_spec_unbatched, (16,), return_log_prob=True)
    # dual_signal here is SafePPOLoss's (states, initial, episode_cost), not the SAC presets' option.
    ppo_signal = {key: kwargs.pop(key) for key in ("dual_signal",) if key in kwargs}
    options, rest = split_options({"hidden": (16,), "num_samples": 32, "loc_range": (0.0, 1.3), **kwargs})
    rest.update(ppo_signal)
    rest = {"threshold": 0.95, **rest}
    return make_safe_ppo_loss(algorithm, actor, make_value(16, (16,)), observation_dim=16, options=options, **rest)


def reference_ppo(loss):
    reference = ClipPPOLoss(loss.actor_network, loss.critic_network)
    reference.load_state_dict(loss.state_dict(), strict=False)
    reference.make_value_estimator(
        gamma=0.99, lmbda=0.95, value_type=__import__("torchrl").objectives.ValueEstimators.GAE
    )
    return reference


@pytest.mark.parametrize(
    "algorithm, kappa_zero", [("ppo", False), ("gmm_sppo", True), ("ppo_lag", True), ("cvar_ppo", True)]
)
def test_without_the_cost_term_the_loss_equals_clip_ppo(algorithm, kappa_zero):
    loss = make_loss(algorithm, **({"lagrange_init": 0.0, "fixed_lagrange": True} if kappa_zero else {}))
    reference = reference_ppo(loss)
    data = collected_batch(loss.actor_network)
    ours = loss.compute_advantages(data.clone()).reshape(-1)
    theirs = reference.value_estimator(
        data.clone(),
        params=reference.critic_network_params.detach(),
        target_params=reference.target_critic_network_params,
    ).reshape(-1)
    torch.manual_seed(1)
    out = loss(ours)
    torch.manual_seed(1)
    expected = reference(theirs)
    for key in PPO_TERMS:
        torch.testing.assert_close(out[key], expected[key], msg=key)


def test_the_policy_sees_the_lagrangian_advantage():
    loss = make_loss("gmm_sppo", lagrange_init=2.0, fixed_lagrange=True)
    reference = reference_ppo(loss)
    data = loss.compute_advantages(collected_batch(loss.actor_network)).reshape(-1)
    penalised = data.clone()
    penalised["advantage"] = (data["advantage"] - 2.0 * data["cost_advantage"]) / 3.0
    torch.manual_seed(1)
    out = loss(data)
    torch.manual_seed(1)
    torch.testing.assert_close(out["loss_objective"], reference(penalised)["loss_objective"])


def test_cost_advantage_is_gae_over_the_cost_with_the_risk_value():
    loss = make_loss("gmm_sppo")
    data = loss.compute_advantages(collected_batch(loss.actor_network))
    with torch.no_grad():
        risk = loss.risk_of(data).unsqueeze(-1)
        next_risk = loss.risk_of(data["next"]).unsqueeze(-1)
    expected, _ = generalized_advantage_estimate(
        0.99,
        0.95,
        risk,
        next_risk,
        data["next", "cost"],
        data["next", "done"],
        data["next", "terminated"],
        time_dim=data.ndim - 1,
    )
    torch.testing.assert_close(data["cost_advantage"], expected)


@pytest.mark.parametrize("algorithm", ["ppo_lag", "gmm_sppo"])
def test_the_cost_critic_regresses_on_targets_fixed_once_per_batch(algorithm):
    loss = make_loss(algorithm)
    data = collected_batch(loss.actor_network)
    torch.manual_seed(3)
    data = loss.compute_advantages(data)
    with torch.no_grad():
        prediction = loss.cost_critic_prediction(data)
        torch.manual_seed(3)
        expected = loss.cost_critic_target(data, prediction)
    stored = data["cost_target"]
    assert len(stored.keys()) == len(expected)
    for index, part in enumerate(expected):
        torch.testing.assert_close(stored[str(index)], part)
    if algorithm == "ppo_lag":  # TD(0) from the target critic at s'
        with torch.no_grad():
            next_value = loss._cost_critic_output(data["next"], loss.target_cost_critic_network_params)
        live = (~data["next", "terminated"]).float()
        torch.testing.assert_close(stored["0"], data["next", "cost"] + 0.99 * live * next_value.get("cost_value"))
    # The epochs move the critic; each minibatch regresses on the stored targets, not on fresh ones.
    minibatch = data.reshape(-1)[:32]
    with torch.no_grad():
        for parameter in loss.cost_critic_network_params.values(True, True):
            parameter.add_(0.1)
    stored_target = tuple(minibatch["cost_target"][str(index)] for index in range(len(expected)))
    torch.testing.assert_close(
        loss(minibatch)["loss_cost_critic"], loss.cost_critic_loss(minibatch, target=stored_target).mean()
    )


@pytest.mark.parametrize("signal", ["states", "initial", "episode_cost"])
def test_kappa_rises_above_the_limit_and_falls_below_it(signal):
    for threshold, direction in ((0.0, +1), (1e6, -1)):
        kwargs = {"threshold": threshold, "dual_signal": signal, "cost_limit": threshold}
        loss = make_loss("gmm_sppo", **kwargs)
        loss.constraint.lagrange = LagrangeMultiplier(0.05)
        data = loss.compute_advantages(collected_batch(loss.actor_network, frames=128)).reshape(-1)
        if signal == "episode_cost" and direction > 0:
            data["next", "episode_cost"] = data["next", "episode_cost"] + 1.0  # every ending episode costs > 0
        optimizer = torch.optim.Adam(loss.constraint.lagrange.parameters(), lr=0.1)
        before = loss.constraint.lagrange().item()
        for _ in range(20):
            optimizer.zero_grad()
            loss(data)["loss_lagrange"].backward()
            optimizer.step()
            assert loss.constraint.lagrange().item() >= 0
        assert (loss.constraint.lagrange().item() - before) * direction > 0


def test_bad_input_is_rejected():
    env = make_env("RiskToy")
    actor = make_actor(16, env.action_spec_unbatched, (8,), return_log_prob=True)
    with pytest.raises(ValueError, match="dual_signal"):
        make_safe_ppo_loss(
            "gmm_sppo",
            actor,
            make_value(16, (8,)),
            observation_dim=16,
            threshold=0.95,
            dual_signal="final",
            options=ConstraintOptions(hidden=(8,), loc_range=(0.0, 1.3)),
        )
    with pytest.raises(ValueError, match="needs the episodic cost_limit"):
        SafePPOLoss(actor, make_value(16, (8,)), dual_signal="episode_cost")
    with pytest.raises(
        ValueError, match="'gmm_ssac' is not a preset of make_safe_ppo_loss: build it with make_safe_sac"
    ):
        make_safe_ppo_loss("gmm_ssac", actor, make_value(16, (8,)), observation_dim=16)
    from torchrl_scvar import SCVaR
    from torchrl_scvar.objectives import CostConstraint, GMMCostCritic

    over_actions = CostConstraint(
        GMMCostCritic(make_cost_critic("gmm", 17, (8,), loc_range=(0.0, 1.3))), SCVaR(0.5), 1.0
    )
    with pytest.raises(ValueError, match="over states"):
        SafePPOLoss(actor, make_value(16, (8,)), over_actions)
    loss = make_loss("gmm_sppo")
    with pytest.raises(KeyError, match="compute_advantages"):
        loss(collected_batch(loss.actor_network).reshape(-1))
    assert set(PENALTY_PRESETS) == {"ppo", "ppo_lag", "cvar_ppo", "gmm_sppo"}


@pytest.mark.parametrize("algorithm", PENALTY_PRESETS)
def test_every_ppo_preset_writes_its_out_keys_and_stores_each_tensor_once(algorithm):
    loss = make_loss(algorithm)
    data = loss.compute_advantages(collected_batch(loss.actor_network)).reshape(-1)
    written = set(loss(data).keys())
    # ClipPPOLoss itself (TorchRL 0.15) writes explained_variance without listing it in its out_keys.
    assert set(loss.out_keys) <= written and written - set(loss.out_keys) <= {"explained_variance"}
    diagnostics = loss.diagnostics(data)
    assert set(diagnostics.keys()) == set(loss.constraint.diagnostic_keys if loss.constraint is not None else ())
    assert all(torch.isfinite(value).all() for value in diagnostics.values())
    storages = [value.untyped_storage().data_ptr() for value in loss.state_dict().values() if value.numel()]
    assert len(storages) == len(set(storages))


def test_a_statewise_dual_weighs_each_cost_advantage_with_its_own_kappa_and_learns_state_by_state():
    loss = make_loss("gmm_sppo", dual="statewise", dual_warmup=0, threshold=0.0)
    network = loss.constraint.lagrange.network
    with torch.no_grad():
        network[-1].weight.normal_()  # kappa(s) now differs from state to state
    reference = reference_ppo(loss)
    data = loss.compute_advantages(collected_batch(loss.actor_network)).reshape(-1)
    kappa = loss.constraint.kappa(data["observation"]).detach().unsqueeze(-1)
    assert kappa.std() > 0
    penalised = data.clone()
    penalised["advantage"] = (data["advantage"] - kappa * data["cost_advantage"]) / (1 + kappa)
    torch.manual_seed(1)
    out = loss(data)
    torch.manual_seed(1)
    torch.testing.assert_close(out["loss_objective"], reference(penalised)["loss_objective"])
    # Every state's risk is above d = 0: each kappa(s) rises, and only the multiplier network gets gradient.
    loss.zero_grad(set_to_none=True)
    out["loss_lagrange"].backward()
    assert {name for name, p in loss.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0} == {
        f"constraint.lagrange.{name}" for name, _ in loss.constraint.lagrange.named_parameters()
    }
    optimizer = torch.optim.Adam(loss.constraint.lagrange.parameters(), lr=0.05)
    for _ in range(20):
        optimizer.zero_grad()
        loss(data)["loss_lagrange"].backward()
        optimizer.step()
    assert (loss.constraint.kappa(data["observation"]).detach().unsqueeze(-1) > kappa).all()


def test_a_statewise_dual_needs_the_states_signal():
    with pytest.raises(ValueError, match="needs dual_signal='states'"):
        make_loss("gmm_sppo", dual="statewise", dual_signal="initial")
