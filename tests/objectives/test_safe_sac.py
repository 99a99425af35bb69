import math

import pytest
import torch
from torchrl.objectives import SACLoss, SoftUpdate

from tests.objectives.helpers import ACTION_DIM, OBSERVATION_DIM, make_batch, make_loss, make_networks
from torchrl_scvar import SCVaR, gaussian_cvar_factor
from torchrl_scvar.objectives import ALGORITHMS, LagrangeMultiplier, SafeSACLoss

SAC_TERMS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")


def reference_sac(actor, qvalue):
    loss = SACLoss(actor, qvalue)
    loss.make_value_estimator(gamma=0.99)
    return loss


@pytest.mark.parametrize(
    "algorithm, kappa_zero", [("sac", False), ("gmm_ssac", True), ("sac_lag", True), ("cal", True)]
)
def test_without_the_cost_term_the_sac_losses_equal_torchrl_sac(algorithm, kappa_zero):
    kwargs = dict(lagrange_init=0.0, fixed_lagrange=True, augmented_scale=0.0) if kappa_zero else {}
    loss = make_loss(algorithm, **kwargs)
    reference = reference_sac(loss.actor_network, loss.qvalue_network)
    reference.load_state_dict(loss.state_dict(), strict=False)
    batch = make_batch()
    torch.manual_seed(7)
    ours = loss(batch.clone())
    torch.manual_seed(7)
    theirs = reference(batch.clone())
    for key in SAC_TERMS:
        torch.testing.assert_close(ours[key], theirs[key], msg=key)


def test_safe_sac_is_torchrl_sac_when_unconstrained():
    actor, qvalue = make_networks()
    assert isinstance(SafeSACLoss(actor, qvalue), SACLoss)


@pytest.mark.parametrize("algorithm", sorted(ALGORITHMS))
def test_every_preset_produces_every_loss_and_diagnostic(algorithm):
    loss = make_loss(algorithm)
    out = loss(make_batch())
    keys = set(out.keys())
    assert keys == set(loss.out_keys)
    assert set(SAC_TERMS) <= keys
    for key in keys:
        assert torch.isfinite(out[key]).all(), key
    if algorithm == "sac":
        return
    assert {"loss_cost_critic", "loss_lagrange", "actor_risk_weight"} <= keys
    diagnostics = loss.diagnostics(make_batch())
    assert set(diagnostics.keys()) == set(loss.constraint.diagnostic_keys)
    assert {"risk", "kappa"} <= set(diagnostics.keys())
    for key in diagnostics.keys():
        # A measured multiplier with no finished episode yet logs its measurement as NaN: none was made.
        unmeasured = key.startswith("measured_") and diagnostics.get("measured_episodes", 1) == 0
        assert torch.isfinite(diagnostics[key]).all() or unmeasured, key
    if ALGORITHMS[algorithm].cost_critic == "gmm":
        out = diagnostics
        assert out["cost_weight_mean"].shape == (4,) and out["cost_weight_mean"].sum().item() == pytest.approx(
            1, abs=1e-5
        )
        assert out["risk_argmax_share"].sum().item() == pytest.approx(1.0)


@pytest.mark.parametrize("algorithm", sorted(ALGORITHMS))
def test_every_tensor_appears_once_in_the_state_dict(algorithm):
    state = make_loss(algorithm).state_dict()
    storages = [value.untyped_storage().data_ptr() for value in state.values() if value.numel()]
    assert len(storages) == len(set(storages))
    if algorithm != "sac":
        assert (
            sum(key.startswith("cost_critic_network_params.") for key in state)
            == sum(key.startswith("target_cost_critic_network_params.") for key in state)
            > 0
        )
        assert not any(key.startswith("constraint.cost_critic") for key in state)


def gradient_owners(loss, term, batch):
    """Names of the parameter groups that `term` of the loss output sends gradient to."""
    loss.zero_grad(set_to_none=True)
    loss(batch)[term].backward()
    groups = {
        "actor": loss.actor_network_params,
        "qvalue": loss.qvalue_network_params,
        "cost_critic": loss.cost_critic_network_params,
    }
    owners = {
        name
        for name, params in groups.items()
        if any(p.grad is not None and p.grad.abs().sum() > 0 for p in params.values(True, True))
    }
    if loss.log_alpha.grad is not None and loss.log_alpha.grad.abs() > 0:
        owners.add("temperature")
    if loss.constraint.lagrange.raw.grad is not None and loss.constraint.lagrange.raw.grad.abs() > 0:
        owners.add("kappa")
    return owners


@pytest.mark.parametrize("algorithm", ["gmm_ssac", "wcsac", "cal", "sac_lag"])
def test_each_loss_term_reaches_only_its_own_parameters(algorithm):
    loss = make_loss(algorithm, threshold=0.0)
    batch = make_batch()
    assert gradient_owners(loss, "loss_actor", batch) == {"actor"}
    assert gradient_owners(loss, "loss_qvalue", batch) == {"qvalue"}
    assert gradient_owners(loss, "loss_alpha", batch) == {"temperature"}
    assert gradient_owners(loss, "loss_cost_critic", batch) == {"cost_critic"}
    assert gradient_owners(loss, "loss_lagrange", batch) == {"kappa"}


def test_the_actor_gets_risk_gradient_through_the_action_only_and_scvar_ignores_the_weights():
    loss = make_loss("gmm_ssac", threshold=0.0)
    constraint = loss.constraint
    batch = make_batch()
    action = batch["action"].clone().requires_grad_()
    batch.set("action", action)
    loc, scale, weight = loss.cost_distribution(batch, detach_params=True)
    scale.retain_grad(), loc.retain_grad(), weight.retain_grad()
    constraint.risk(loc, scale, weight).sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    assert weight.grad is None or torch.all(weight.grad == 0)
    # Only the arg-max component's location and scale get gradient (paper Thm. 4).
    assert ((loc.grad != 0).sum(-1) == 1).all()
    torch.testing.assert_close(scale.grad.sum(-1), torch.full((32,), gaussian_cvar_factor(0.5).item()))
    assert all(p.grad is None for p in loss.cost_critic_network_params.values(True, True))


def test_actor_loss_adds_kappa_times_the_risk_of_the_policy_action():
    loss = make_loss("gmm_ssac", lagrange_init=2.0, fixed_lagrange=True)
    unconstrained = make_loss("gmm_ssac", lagrange_init=0.0, fixed_lagrange=True)
    unconstrained.load_state_dict(loss.state_dict(), strict=False)
    unconstrained.constraint.lagrange.fixed_value.fill_(0.0)
    batch = make_batch()
    torch.manual_seed(3)
    with_risk, metadata = loss.actor_loss(batch.clone())
    torch.manual_seed(3)
    without_risk, _ = unconstrained.actor_loss(batch.clone())
    # Recompute the risk at the same sampled action.
    torch.manual_seed(3)
    actor_input = batch.select("observation").copy()
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives.sac import compute_rsample_log_prob

    with set_exploration_type(ExplorationType.RANDOM):
        action, _ = compute_rsample_log_prob(loss.actor_network.get_dist(actor_input))
    policy_batch = batch.clone()
    policy_batch.set("action", action)
    risk = loss.risk_of(policy_batch)
    torch.testing.assert_close(with_risk - without_risk, 2.0 * risk.mean(), rtol=1e-4, atol=1e-4)
    assert metadata["coefficient"].item() == 2.0


@pytest.mark.parametrize("parameterization", ["softplus", "exp"])
def test_one_dual_step_raises_kappa_above_the_threshold_and_lowers_it_below(parameterization):
    for threshold, direction in ((0.0, +1), (1e6, -1)):
        loss = make_loss("gmm_ssac", threshold=threshold)
        loss.constraint.lagrange = LagrangeMultiplier(0.05, parameterization)
        optimizer = torch.optim.Adam(loss.constraint.lagrange.parameters(), lr=0.1)
        before = loss.constraint.lagrange().item()
        for _ in range(30):
            optimizer.zero_grad()
            loss(make_batch())["loss_lagrange"].backward()
            optimizer.step()
            assert loss.constraint.lagrange().item() >= 0
            if direction > 0:
                break
        after = loss.constraint.lagrange().item()
        assert (after - before) * direction > 0
        if direction < 0:
            assert after < 0.01  # driven towards 0, never below


def test_wcsac_and_cal_actor_risk_weights_follow_the_official_rules():
    batch = make_batch()
    wcsac = make_loss("wcsac", threshold=0.3)
    risk = wcsac.risk_of(batch)
    kappa = math.log(2.0)
    # WC-SAC: beta - damp with damp = 10 * mean(d - CVaR), not clamped.
    expected = kappa - 10 * (0.3 - risk.mean())
    assert wcsac.constraint.actor_risk_weight(risk).item() == pytest.approx(expected.item(), rel=1e-5)
    cal = make_loss("cal", threshold=50.0)
    risk = cal.risk_of(batch)
    # CAL: lambda - clamp(c * mean(d - UCB), max=lambda), i.e. max(0, lambda + c (UCB - d)).
    expected = max(0.0, kappa + 10 * (risk.mean().item() - 50.0))
    assert cal.constraint.actor_risk_weight(risk).item() == pytest.approx(expected, abs=1e-6)


def test_soft_update_reaches_the_cost_critic_target():
    loss = make_loss("gmm_ssac")
    updater = SoftUpdate(loss, tau=0.5)
    target = loss.target_cost_critic_network_params.clone()
    for params in loss.cost_critic_network_params.values(True, True):
        params.data.add_(1.0)
    updater.step()
    moved = [
        (new - old).abs().mean().item()
        for new, old in zip(
            loss.target_cost_critic_network_params.values(True, True), target.values(True, True), strict=True
        )
    ]
    assert all(m == pytest.approx(0.5, abs=1e-5) for m in moved)
    assert loss.target_qvalue_network_params is not None


def test_adaptive_risk_level_is_trained_through_scvar():
    loss = make_loss("gmm_adaptive_alpha", threshold=0.0)
    out = loss(make_batch())
    assert 0 < loss.diagnostics(make_batch())["risk_level"].item() < 1
    loss.zero_grad(set_to_none=True)
    out["loss_actor"].backward()
    head = loss.actor_network_params["module", "0", "module", "trunk", "head", "weight"]
    # The last row of the actor's output layer is the alpha(s) head: it gets gradient from the risk alone.
    assert head.grad[-1].abs().sum() > 0


def test_time_limit_truncation_bootstraps_and_termination_does_not():
    loss = make_loss("sac_lag")
    batch = make_batch(terminated=torch.tensor([[True]] * 16 + [[False]] * 16))
    batch["next", "done"] = torch.ones(32, 1, dtype=torch.bool)  # every step ends: 16 terminate, 16 are truncated
    batch.set(("next", "action"), batch["action"])
    prediction = loss.cost_critic_prediction(batch)
    bootstrap = loss._cost_critic_output(batch["next"], loss.target_cost_critic_network_params)["cost_value"]
    cost = batch["next", "cost"]
    target = torch.where(batch["next", "terminated"], cost, cost + 0.99 * bootstrap)
    expected = 0.5 * (prediction["cost_value"] - target).square().squeeze(-1)
    torch.testing.assert_close(loss.cost_critic_loss(batch, prediction), expected)


def test_bad_input_is_rejected_at_construction():
    actor, qvalue = make_networks()
    from torchrl_scvar.objectives import ConstraintOptions, make_safe_sac_loss

    options = ConstraintOptions(hidden=(8,), loc_range=(0.0, 100.0))
    common = dict(observation_dim=OBSERVATION_DIM, action_dim=ACTION_DIM, options=options)
    with pytest.raises(ValueError, match="alpha"):
        ConstraintOptions(hidden=(8,), alpha=1.5)
    with pytest.raises(ValueError, match="num_components"):
        ConstraintOptions(hidden=(8,), num_components=0)
    with pytest.raises(ValueError, match="threshold"):
        make_safe_sac_loss("gmm_ssac", actor, qvalue, threshold=-1.0, **common)
    with pytest.raises(ValueError, match="unknown algorithm 'gmm' for make_safe_sac_loss"):
        make_safe_sac_loss("gmm", actor, qvalue, threshold=1.0, **common)
    with pytest.raises(ValueError, match="risk_level"):
        make_safe_sac_loss("gmm_adaptive_alpha", actor, qvalue, threshold=1.0, **common)
    with pytest.raises(ValueError, match="adaptive_risk_level needs a risk measure with a tail level"):
        from torchrl_scvar import Expectation
        from torchrl_scvar.modules import make_cost_critic
        from torchrl_scvar.objectives import CostConstraint, ScalarCostCritic

        CostConstraint(
            ScalarCostCritic(make_cost_critic("scalar", 7, (8,))), Expectation(), 1.0, adaptive_risk_level=True
        )
    assert isinstance(SCVaR(0.5), SCVaR)


def test_a_batch_without_cost_gets_a_clear_error():
    loss = make_loss("gmm_ssac")
    batch = make_batch()
    del batch["next", "cost"]
    with pytest.raises(KeyError, match="no cost at \\('next', 'cost'\\)"):
        loss(batch)
    loss.set_keys(cost="penalty")
    batch.set(("next", "penalty"), torch.zeros(32, 1))
    assert torch.isfinite(loss(batch)["loss_cost_critic"])


def test_a_batch_of_another_size_gets_a_clear_error():
    loss = make_loss("gmm_ssac")
    batch = make_batch()
    batch["observation"] = torch.randn(32, OBSERVATION_DIM + 3)
    with pytest.raises(ValueError, match="built for inputs of 7 features"):
        loss(batch)


def test_wcsac_coefficient_is_faithful_by_default_and_clamped_on_request():
    batch = make_batch()
    slack = 1e6  # a constraint far from binding: WC-SAC's kappa - 10 mean(d - CVaR) is very negative
    faithful = make_loss("wcsac", threshold=slack)
    assert faithful.constraint.actor_risk_weight(faithful.risk_of(batch)).item() < -1000
    clamped = make_loss("wcsac", threshold=slack, nonnegative_coefficient=True)
    assert clamped.constraint.actor_risk_weight(clamped.risk_of(batch)).item() == 0.0


def test_dead_components_are_counted_with_their_cvar_and_the_share_of_the_scvar_argmax():
    loss = make_loss("gmm_ssac")
    # Two pairs: the first has a dead component (weight 1e-4) at 5 that SCVaR picks; the second has none.
    loc = torch.tensor([[0.0, 1.0, 2.0, 5.0], [0.0, 1.0, 2.0, 3.0]])
    scale = torch.full((2, 4), 0.1)
    weight = torch.tensor([[0.4, 0.3, 0.2999, 0.0001], [0.25, 0.25, 0.25, 0.25]])
    risk = loss.constraint.risk(loc, scale, weight)
    out = loss.constraint.diagnostics((loc, scale, weight), risk)
    assert out["dead_components"].item() == 0.5
    assert out["dead_cvar_max"].item() == pytest.approx(5.0 + 0.1 * gaussian_cvar_factor(0.5).item())
    assert out["risk_argmax_dead"].item() == 0.5
    alive = loss.constraint.diagnostics((loc[1:], scale[1:], weight[1:]), risk[1:])
    assert alive["dead_components"].item() == 0 and alive["dead_cvar_max"].item() == 0
