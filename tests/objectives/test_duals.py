"""The dual weight's three modes: Eq. 22 on the batch (the paper), kappa(s) per state, one kappa on initial states."""

import math

import pytest
import torch

from tests.objectives.helpers import make_batch, make_loss
from torchrl_scvar.objectives import StatewiseLagrange


def test_statewise_kappa_rises_where_the_risk_is_above_d_and_falls_where_it_is_below():
    lagrange = StatewiseLagrange(2, (16,), warmup=0)
    observation = torch.tensor([[1.0, 0.0]] * 32 + [[0.0, 1.0]] * 32)
    risk = torch.tensor([3.0] * 32 + [0.0] * 32)  # d = 1: violated at the first state, slack at the second
    optimizer = torch.optim.Adam(lagrange.parameters(), lr=0.05)
    start = lagrange(observation).detach()
    for _ in range(100):
        optimizer.zero_grad()
        lagrange.loss(risk, 1.0, observation).backward()
        optimizer.step()
    kappa = lagrange(observation).detach()
    assert torch.allclose(start, torch.full_like(start, math.log(2.0)))
    assert kappa[:32].min() > 2 * start[0] and kappa[32:].max() < 0.5 * start[0]


def test_the_cap_holds_the_value_takes_no_step_up_but_a_step_down_and_the_warm_up_takes_no_step():
    lagrange = StatewiseLagrange(1, (4,), cap=1.0, warmup=2)
    with torch.no_grad():
        lagrange.network[-1].bias.fill_(5.0)  # exp(5) > cap
    observation = torch.ones(3, 1)
    assert torch.allclose(lagrange(observation), torch.ones(3))
    for step in range(3):
        lagrange.zero_grad()
        lagrange.loss(torch.zeros(3), 1.0, observation).backward()  # slack: kappa should come down
        grad = lagrange.network[-1].bias.grad.item()
        assert (grad == 0) if step < 2 else (grad > 0)
    lagrange.zero_grad()
    lagrange.loss(torch.full((3,), 2.0), 1.0, observation).backward()  # violated at the cap: no wind-up
    assert lagrange.network[-1].bias.grad.item() == 0


def test_the_dual_step_on_log_kappa_is_the_violation_whatever_kappa_is_and_stops_at_the_floor():
    """A small kappa climbs as fast, in log, as a large one (a step on kappa itself, scaled by softplus's vanishing
    slope, froze RiskToy's junction at 0.014 under a violated constraint); at the floor a slack state takes no step
    down (without it the slack states pulled every f(s) below -100)."""
    grads = []
    for kappa in (0.01, 10.0):
        lagrange = StatewiseLagrange(1, (4,), cap=100.0, warmup=0)
        with torch.no_grad():
            lagrange.network[-1].bias.fill_(math.log(kappa))
        lagrange.loss(torch.full((3,), 1.5), 1.0, torch.ones(3, 1)).backward()
        grads.append(lagrange.network[-1].bias.grad.item())
    assert grads[0] == pytest.approx(-0.5) and grads[1] == pytest.approx(-0.5)
    lagrange = StatewiseLagrange(1, (4,), floor=1e-3, warmup=0)
    with torch.no_grad():
        lagrange.network[-1].bias.fill_(-10.0)
    assert torch.allclose(lagrange(torch.ones(3, 1)), torch.full((3,), 1e-3))
    lagrange.loss(torch.zeros(3), 1.0, torch.ones(3, 1)).backward()  # slack at the floor: no step down
    assert lagrange.network[-1].bias.grad.item() == 0


def test_a_statewise_actor_penalty_weighs_each_state_with_its_own_kappa():
    loss = make_loss("gmm_ssac", dual="statewise")
    network = loss.constraint.lagrange.network
    with torch.no_grad():
        network[-1].weight.normal_()  # kappa(s) now differs from state to state
    batch = make_batch()
    torch.manual_seed(3)
    _, metadata = loss.actor_loss(batch.clone())
    kappa = loss.constraint.kappa(batch["observation"]).detach()
    assert kappa.std() > 0
    torch.testing.assert_close(metadata["coefficient"], kappa)
    out = loss(batch)
    assert set(out.keys()) == set(loss.out_keys)
    diagnostics = loss.diagnostics(batch)
    assert {"kappa", "kappa_max"} <= set(diagnostics.keys())
    torch.testing.assert_close(diagnostics["kappa"], kappa.mean())
    loss.zero_grad(set_to_none=True)
    out["loss_lagrange"].backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in loss.cost_critic_network_params.values(True, True))
    assert loss.actor_network_params["module", "0", "module", "trunk", "head", "weight"].grad is None


@pytest.mark.parametrize("first", [0, 5])
def test_the_initial_dual_learns_from_the_initial_states_alone(first):
    loss = make_loss("sac_lag", dual="initial", threshold=0.0)
    batch = make_batch()
    batch["is_init"] = torch.zeros(32, 1, dtype=torch.bool)
    batch["is_init"][:first] = True
    loss.zero_grad(set_to_none=True)
    loss(batch)["loss_lagrange"].backward()
    grad = loss.constraint.lagrange.raw.grad
    if first == 0:
        assert grad is None or grad.item() == 0
    else:
        assert grad.item() < 0  # d = 0 < risk: kappa must rise


def test_ppo_keeps_its_own_dual_signal():
    from tests.objectives.test_safe_ppo import make_loss as make_ppo_loss

    with pytest.raises(ValueError, match="dual_signal"):
        make_ppo_loss("gmm_sppo", dual="initial")


def test_the_fixed_preset_takes_its_own_options_and_a_users_explicit_value_wins():
    from torchrl_scvar.objectives import StatewiseLagrange

    plus = make_loss("gmm_ssac_plus")
    critic = plus.constraint.cost_critic
    assert isinstance(plus.constraint.lagrange, StatewiseLagrange) and plus.constraint.dual == "statewise"
    assert critic.regression == "moments" and critic.reseed_dead and plus.constraint.risk.weight_floor == 0.02
    head = plus.cost_critic_network.module.head
    assert head.nonnegative_loc and head.positive_map == "abs"
    assert plus.constraint.risk.excess_over == plus.constraint.threshold
    override = make_loss("gmm_ssac_plus", regression="parameters", dual="batch", scvar_excess=False)
    assert override.constraint.cost_critic.regression == "parameters" and override.constraint.dual == "batch"
    assert override.constraint.risk.excess_over is None
    paper = make_loss("gmm_ssac")
    assert paper.constraint.dual == "batch" and paper.constraint.cost_critic.regression == "parameters"
    assert not paper.constraint.cost_critic.reseed_dead and paper.constraint.risk.weight_floor == 0.0
    assert paper.cost_critic_network.module.head.positive_map == "softplus"
    assert paper.constraint.risk.excess_over is None


def test_states_whose_kappa_sits_at_the_cap_are_logged_as_infeasible():
    loss = make_loss("gmm_ssac", dual="statewise", dual_cap=2.0)
    network = loss.constraint.lagrange.network
    observation = make_batch()["observation"]
    with torch.no_grad():
        network[-1].weight.zero_()
        network[-1].weight[0, 0] = 100.0  # kappa(s) at the cap where the first hidden unit is active
    kappa = loss.constraint.kappa(observation)
    out = loss.constraint.diagnostics(loss.cost_distribution(make_batch()), torch.zeros(32), kappa=kappa)
    expected = (kappa >= 2.0 * (1 - 1e-6)).float().mean()
    assert 0 < expected < 1
    torch.testing.assert_close(out["infeasible_states"], expected)
