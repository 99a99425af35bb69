import pytest
import torch
from torchrl.objectives.value.functional import generalized_advantage_estimate

from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor, make_cost_critic, make_value
from torchrl_scvar.objectives import (
    ConstraintOptions,
    CostConstraint,
    CVaRCPOLoss,
    QuantileCostCritic,
    make_safe_ppo_loss,
)
from torchrl_scvar.objectives.cppo import cppo_dual_step
from torchrl_scvar.objectives.cvar_cpo import remaining_budget, shortfall_value
from torchrl_scvar.risk import MixtureCVaR


def make_loss(seed=0, threshold=0.5):
    torch.manual_seed(seed)
    env = make_env("RiskToy")
    actor = make_actor(16, env.action_spec_unbatched, (16,), return_log_prob=True)
    return make_safe_ppo_loss(
        "cvar_cpo",
        actor,
        make_value(16, (16,)),
        observation_dim=16,
        threshold=threshold,
        options=ConstraintOptions(hidden=(16,)),
    )


def rollout(actor, steps=24, seed=0, gamma=0.99, num_envs=4):
    env = make_env("RiskToy", num_envs=num_envs, seed=seed, cost_discount=gamma)
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False)


def test_the_budget_is_spent_as_the_references_recursion():
    data = rollout(make_loss().actor_network, gamma=0.9)
    var, gamma = 0.7, 0.9
    budget = remaining_budget(torch.tensor(var), data["discounted_episode_cost"], data["episode_steps"], gamma)
    expected, current = torch.empty_like(budget), torch.full_like(budget[:, 0], var)
    for t in range(budget.shape[1]):
        if t > 0:  # b_{t+1} = (b_t - c_t) / gamma within an episode, b_0 = VaR at its first step
            current = torch.where(data["is_init"][:, t], var, (current - data["next", "cost"][:, t - 1]) / gamma)
        expected[:, t] = current
    torch.testing.assert_close(budget, expected)


def test_the_shortfall_of_equal_weight_quantiles():
    quantiles = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
    torch.testing.assert_close(shortfall_value(quantiles, torch.tensor([[1.5]])), torch.tensor([[0.5]]))


def test_the_policy_sees_a_cost_gae_over_the_shortfall_with_no_per_step_cost():
    loss = make_loss()
    loss.multiplier.var.fill_(0.2)
    loss.multiplier.lagrange.fill_(1.5)
    data = rollout(loss.actor_network)
    reward_advantage = loss.value_estimator(
        data.clone(), params=loss.critic_network_params.detach(), target_params=loss.target_critic_network_params
    )["advantage"]
    batch = loss.compute_advantages(data.clone())
    network = loss.constraint.cost_critic.network

    def shortfall(part):
        budget = remaining_budget(torch.tensor(0.2), part["discounted_episode_cost"], part["episode_steps"], 0.99)
        return shortfall_value(network(part.select("observation"))["cost_quantiles"], budget)

    with torch.no_grad():
        expected_cost, _ = generalized_advantage_estimate(
            0.99,
            0.95,
            shortfall(data),
            shortfall(data["next"]),
            torch.zeros_like(data["next", "cost"]),
            data["next", "done"],
            data["next", "terminated"],
        )
    torch.testing.assert_close(batch["cost_advantage"], expected_cost)
    expected = reward_advantage - 1.5 * expected_cost
    torch.testing.assert_close(batch["advantage"], (expected - expected.mean()) / (expected.std() + 1e-8))


def test_a_terminal_cost_counts_as_paid_at_every_later_step():
    loss = make_loss()
    data = loss.compute_advantages(rollout(loss.actor_network, steps=40, num_envs=16))
    terminated = data["next", "terminated"].squeeze(-1)
    assert terminated.any()
    cost = data["next", "cost"][terminated]
    assert (cost > 0).any()  # the toy's catastrophe ends the episode with its cost
    torch.testing.assert_close(data["cost_target", "0"][terminated], (cost / 0.01).expand(-1, 25))


@pytest.mark.parametrize("threshold, rises", [(0.0, True), (1e6, False)])
def test_lambda_and_var_step_on_the_critics_quantiles(threshold, rises):
    loss = make_loss(threshold=threshold)
    data = loss.compute_advantages(rollout(loss.actor_network))
    loss(data.reshape(-1))["loss_cost_critic"].backward()
    with torch.no_grad():
        quantiles = loss.constraint.cost_critic.network(data.reshape(-1).select("observation"))["cost_quantiles"]
    expected = cppo_dual_step(
        quantiles.reshape(-1),
        torch.tensor(0.0),
        torch.tensor(0.0),
        alpha=0.25,
        threshold=threshold,
        var_lr=0.01,
        lagrange_lr=0.01,
        lagrange_max=1000.0,
        var_max=100.0,
    )
    loss.after_epochs(data)
    torch.testing.assert_close(
        torch.stack([loss.multiplier.risk, loss.multiplier.var, loss.multiplier.lagrange]), torch.stack(expected)
    )
    assert (loss.multiplier.lagrange.item() > 0) == rises


def test_bad_input_is_rejected():
    loss = make_loss()
    over_actions = CostConstraint(
        QuantileCostCritic(make_cost_critic("quantile", 17, (16,), num_components=25), 25), MixtureCVaR(0.25), 0.5
    )
    with pytest.raises(ValueError, match="over states"):
        CVaRCPOLoss(loss.actor_network, make_value(16, (16,)), over_actions)
    with pytest.raises(ValueError, match="gamma must be < 1"):
        make = make_cost_critic("quantile", 16, (16,), num_components=25, in_keys=["observation"])
        CVaRCPOLoss(
            loss.actor_network,
            make_value(16, (16,)),
            CostConstraint(QuantileCostCritic(make, 25), MixtureCVaR(0.25), 0.5, gamma=1.0),
        )
    with pytest.raises(KeyError, match="cost_discount=gamma"):
        loss.compute_advantages(make_env("RiskToy", num_envs=2).rollout(4, loss.actor_network))
