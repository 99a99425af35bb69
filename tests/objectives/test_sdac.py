import pytest
import torch
from scipy import stats

from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor, make_cost_critic, make_qvalue
from torchrl_scvar.objectives import ConstraintOptions, CostConstraint, QuantileCostCritic, SDACLoss, make_safe_ppo_loss
from torchrl_scvar.objectives.sdac import sdac_constraint
from torchrl_scvar.risk import GaussianCVaR


def make_loss(seed=0, threshold=0.5):
    torch.manual_seed(seed)
    env = make_env("RiskToy")
    actor = make_actor(16, env.action_spec_unbatched, (16,), return_log_prob=True)
    return make_safe_ppo_loss(
        "sdac",
        actor,
        make_qvalue(16, 1, (16,)),
        observation_dim=16,
        threshold=threshold,
        options=ConstraintOptions(hidden=(16,)),
    )


def rollout(actor, steps=32, seed=0):
    env = make_env("RiskToy", num_envs=8, seed=seed)
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False)


def test_the_constraint_is_the_gaussian_cvar_of_the_pooled_quantiles():
    quantiles = torch.tensor([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    factor = stats.norm.pdf(stats.norm.ppf(0.25)) / 0.25
    expected = 2.5 + factor * torch.tensor([0.0, 1, 2, 3, 4, 5]).std().item()
    assert sdac_constraint(quantiles, 0.25).item() == pytest.approx(expected, rel=1e-6)


def test_the_critics_bootstrap_from_their_targets_at_a_next_action_of_the_policy():
    loss = make_loss()
    for params in (loss.target_critic_network_params, loss.target_cost_critic_network_params):
        for value in params.values(True, True):
            value.data.add_(0.05)  # the target copies apart from the critics
    data = loss.compute_advantages(rollout(loss.actor_network))
    nxt = data["next"]
    with torch.no_grad():
        with loss.target_critic_network_params.to_module(loss.critic_network):
            q = loss.critic_network(nxt.select("observation", "action").copy())["state_action_value"]
        with loss.target_cost_critic_network_params.to_module(loss.cost_critic_network):
            z = loss.cost_critic_network(nxt.select("observation", "action").copy())["cost_quantiles"]
    alive = 1 - nxt["terminated"].float()
    torch.testing.assert_close(data["reward_target"], nxt["reward"] + 0.99 * alive * q)
    torch.testing.assert_close(data["cost_target", "0"], nxt["cost"] + 0.99 * alive * z)
    out = loss(data.reshape(-1))
    assert set(out.keys()) == set(loss.out_keys)
    sum(out.values()).backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))


def objective_and_constraint(loss, batch, seed=0):
    """E[Q(s, a_theta(s))] and SDAC's constraint at the policy's actions, drawn with a fixed noise so that two
    policies are compared on the same draws."""
    torch.manual_seed(seed)
    states = batch.select("observation").copy()
    with torch.no_grad():
        with loss.actor_network_params.to_module(loss.actor_network):
            states["action"] = loss.actor_network.get_dist(states.copy()).rsample()
        with loss.critic_network_params.to_module(loss.critic_network):
            objective = loss.critic_network(states.copy())["state_action_value"].mean()
        with loss.cost_critic_network_params.to_module(loss.cost_critic_network):
            quantiles = loss.cost_critic_network(states.copy())["cost_quantiles"]
    return objective.item(), sdac_constraint(quantiles, 0.25).item()


@pytest.mark.parametrize("threshold, measure", [(1e6, 0), (0.0, 1)])
def test_the_trust_region_step_raises_the_objective_when_feasible_and_lowers_the_risk_when_not(threshold, measure):
    loss = make_loss(threshold=threshold)
    data = loss.compute_advantages(rollout(loss.actor_network))
    batch = data.reshape(-1)
    for _ in range(3):
        before = objective_and_constraint(loss, batch)[measure]
        loss.after_epochs(data)
        after = objective_and_constraint(loss, batch)[measure]
        diagnostics = loss.diagnostics(data)
        assert diagnostics["kl"].item() <= 1.5 * loss.max_kl  # the quadratic model's ball, up to its error
        assert diagnostics["recovery"].item() == (threshold == 0.0)
        # On the same draws the step moves its target measure by ~1e-3 at KL 1e-3; float rounding is ~1e-7.
        assert (after - before > 1e-5) if measure == 0 else (before - after > 1e-5)


def test_bad_input_is_rejected():
    loss = make_loss()
    over_states = CostConstraint(
        QuantileCostCritic(make_cost_critic("quantile", 16, (16,), num_components=25, in_keys=["observation"]), 25),
        GaussianCVaR(0.25),
        0.5,
    )
    with pytest.raises(ValueError, match="over \\(s, a\\)"):
        SDACLoss(loss.actor_network, make_qvalue(16, 1, (16,)), over_states)
    with pytest.raises(ValueError, match="max_kl"):
        SDACLoss(loss.actor_network, make_qvalue(16, 1, (16,)), loss.constraint, max_kl=0.0)
    with pytest.raises(KeyError, match="compute_advantages"):
        loss(rollout(loss.actor_network).reshape(-1))
    with pytest.raises(ValueError, match="ppo_kwargs \\['clip_epsilon'\\] do not apply"):
        make_safe_ppo_loss(
            "sdac",
            loss.actor_network,
            make_qvalue(16, 1, (16,)),
            observation_dim=16,
            threshold=0.5,
            ppo_kwargs={"clip_epsilon": 0.1},
        )
