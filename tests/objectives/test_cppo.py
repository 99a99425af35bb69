import pytest
import torch
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor, make_value
from torchrl_scvar.objectives import CPPOLoss, make_safe_ppo_loss
from torchrl_scvar.objectives.cppo import cppo_dual_step, value_at_episode_end


def make_loss(seed=0, **kwargs):
    torch.manual_seed(seed)
    env = make_env("RiskToy")
    actor = make_actor(16, env.action_spec_unbatched, (16,), return_log_prob=True)
    return make_safe_ppo_loss("cppo", actor, make_value(16, (16,)), observation_dim=16, **{"threshold": 0.5, **kwargs})


def rollout(actor, steps=24, seed=0):
    env = make_env("RiskToy", num_envs=4, seed=seed, cost_discount=0.99)
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False)


def test_value_at_episode_end_is_each_steps_value_at_its_episodes_last_step():
    torch.manual_seed(0)
    value, done = torch.randn(3, 9, 1), torch.rand(3, 9, 1) < 0.3
    expected = torch.empty_like(value)
    for row in range(3):
        last = value[row, -1]
        for t in reversed(range(9)):
            last = value[row, t] if done[row, t] or t == 8 else last
            expected[row, t] = last
    torch.testing.assert_close(value_at_episode_end(value, done), expected)


def test_the_dual_step_on_a_small_sample():
    costs = torch.tensor([1.0, 2.0, 3.0, 4.0])
    cvar, var, lagrange = cppo_dual_step(
        costs,
        torch.tensor(2.0),
        torch.tensor(1.0),
        alpha=0.5,
        threshold=2.0,
        var_lr=0.1,
        lagrange_lr=0.1,
        lagrange_max=1000.0,
        var_max=100.0,
    )
    # CVaR = 2 + mean(0, 0, 1, 2) / 0.5; lambda = 1 + 0.1 (3.5 - 2); VaR = 2 - 0.1 (0.5 - P(C >= 2) = 0.75).
    torch.testing.assert_close(torch.stack([cvar, lagrange, var]), torch.tensor([3.5, 1.15, 2.025]))
    _, var, lagrange = cppo_dual_step(
        costs,
        torch.tensor(0.0),
        torch.tensor(0.0),
        **dict(alpha=0.5, threshold=1e3, var_lr=10.0, lagrange_lr=1.0),
        lagrange_max=1000.0,
        var_max=3.0,
    )
    assert lagrange.item() == 0.0 and var.item() == 3.0  # both clipped to their ranges


def test_repeated_steps_find_the_samples_var_and_cvar():
    costs = torch.arange(100.0) / 10  # 0.0 ... 9.9: VaR_0.25 in [7.4, 7.5], CVaR_0.25 = mean of the top 25 = 8.7
    var, lagrange = torch.tensor(0.0), torch.tensor(0.0)
    for _ in range(20000):  # VaR's step shrinks with P(C >= VaR) - alpha near the quantile
        cvar, var, lagrange = cppo_dual_step(
            costs,
            var,
            lagrange,
            alpha=0.25,
            threshold=0.0,
            var_lr=0.01,
            lagrange_lr=0.0,
            lagrange_max=1.0,
            var_max=100.0,
        )
    assert 7.4 <= var.item() <= 7.5 + 1e-3
    assert cvar.item() == pytest.approx(8.7, abs=0.02)


def test_the_policy_sees_the_normalised_penalised_advantage_and_at_lambda_zero_clip_ppo():
    loss = make_loss()
    reference = ClipPPOLoss(loss.actor_network, loss.critic_network)
    reference.load_state_dict(loss.state_dict(), strict=False)
    reference.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    data = rollout(loss.actor_network)
    gae = reference.value_estimator(
        data.clone(),
        params=reference.critic_network_params.detach(),
        target_params=reference.target_critic_network_params,
    )["advantage"]
    loss.multiplier.var.fill_(0.3)
    loss.multiplier.lagrange.fill_(2.0)
    batch = loss.compute_advantages(data.clone())
    cost = value_at_episode_end(data["next", "discounted_episode_cost"], data["next", "done"])
    expected = gae - 2.0 * (cost - 0.3).clamp(min=0)
    torch.testing.assert_close(batch["advantage"], (expected - expected.mean()) / (expected.std() + 1e-8))
    torch.testing.assert_close(batch["cost_return"], cost)
    loss.multiplier.lagrange.fill_(0.0)
    batch = loss.compute_advantages(data.clone())
    theirs = batch.clone()
    theirs["advantage"] = (gae - gae.mean()) / (gae.std() + 1e-8)
    torch.manual_seed(1)
    out = loss(batch.reshape(-1))
    torch.manual_seed(1)
    expected = reference(theirs.reshape(-1))
    for key in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(out[key], expected[key], msg=key)


@pytest.mark.parametrize("threshold, direction", [(0.0, +1), (1e6, 0)])
def test_lambda_rises_while_the_cvar_exceeds_d_and_stays_at_zero_below(threshold, direction):
    loss = make_loss(threshold=threshold)
    data = loss.compute_advantages(rollout(loss.actor_network))
    for _ in range(5):
        loss.after_epochs(data)
    assert loss.multiplier.risk.item() > 0
    assert (loss.multiplier.lagrange.item() > 0) == (direction > 0)
    assert loss.diagnostics(data)["lambda"] == loss.multiplier.lagrange


def test_the_dual_state_is_in_the_state_dict():
    loss = make_loss()
    loss.multiplier.lagrange.fill_(3.0)
    loss.multiplier.var.fill_(0.7)
    restored = make_loss(seed=1)
    restored.load_state_dict(loss.state_dict())
    assert (restored.multiplier.lagrange.item(), restored.multiplier.var.item()) == (3.0, pytest.approx(0.7))


def test_bad_input_is_rejected():
    with pytest.raises(KeyError, match="cost_discount=gamma"):
        loss = make_loss()
        loss.compute_advantages(make_env("RiskToy", num_envs=2).rollout(4, loss.actor_network))
    with pytest.raises(ValueError, match="alpha"):
        CPPOLoss(make_loss().actor_network, make_value(16, (16,)), threshold=0.5, alpha=1.5)
    with pytest.raises(ValueError, match="threshold"):
        CPPOLoss(make_loss().actor_network, make_value(16, (16,)), threshold=-1.0)
