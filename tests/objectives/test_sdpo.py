import math

import pytest
import torch

from torchrl_scvar.envs import make_env
from torchrl_scvar.modules import make_actor, make_cost_critic, make_value
from torchrl_scvar.objectives import ConstraintOptions, CostConstraint, QuantileCostCritic, SDPOLoss, make_safe_ppo_loss
from torchrl_scvar.objectives.sdpo import sdpo_actor_loss
from torchrl_scvar.risk import MixtureCVaR


def make_loss(seed=0, threshold=0.5, **kwargs):
    torch.manual_seed(seed)
    env = make_env("RiskToy")
    actor = make_actor(16, env.action_spec_unbatched, (16,), return_log_prob=True)
    options = ConstraintOptions(hidden=(16,))
    return make_safe_ppo_loss(
        "sdpo", actor, make_value(16, (16,)), observation_dim=16, threshold=threshold, options=options, **kwargs
    )


def rollout(actor, steps=16, seed=0):
    env = make_env("RiskToy", num_envs=4, seed=seed)
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False)


def reference_cvar(quantiles, alpha):
    """The SRCPO repository's: VaR the sorted quantile at int((1 - alpha) N), CVaR = VaR + mean((q - VaR)+) / alpha."""
    ordered = quantiles.sort(-1).values
    index = min(max(int((1 - alpha) * quantiles.shape[-1]), 0), quantiles.shape[-1] - 1)
    var = ordered[..., index : index + 1]
    return (var + (quantiles - var).clamp(min=0) / alpha).mean(-1)


def test_the_switch_minimises_the_risk_alone_above_d_and_adds_the_barrier_below():
    surrogate = torch.tensor(0.3, requires_grad=True)
    risk = torch.tensor(2.0, requires_grad=True)
    loss, violated = sdpo_actor_loss(surrogate, risk, threshold=1.0, barrier_scale=5.0)
    loss.backward()
    assert violated and loss.item() == 2.0
    assert (surrogate.grad.item(), risk.grad.item()) == (0.0, 1.0)
    surrogate.grad, risk.grad = None, None
    risk = torch.tensor(0.6, requires_grad=True)
    loss, violated = sdpo_actor_loss(surrogate, risk, threshold=1.0, barrier_scale=5.0)
    loss.backward()
    assert not violated
    assert loss.item() == pytest.approx(0.3 - math.log(0.4 + 1e-8) / 5)
    assert risk.grad.item() == pytest.approx(1 / (5 * 0.4), rel=1e-5)
    assert surrogate.grad.item() == 1.0


def test_the_constraint_is_the_references_cvar_of_the_quantiles_at_the_policys_parameters():
    loss = make_loss()
    data = loss.compute_advantages(rollout(loss.actor_network)).reshape(-1)
    risk = loss.policy_risk(data)
    inputs = data.select("observation", "loc", "scale")  # written by compute_advantages at the current policy
    quantiles = loss.constraint.cost_critic.network(inputs)["cost_quantiles"]
    torch.testing.assert_close(risk, reference_cvar(quantiles, 0.25).mean(), rtol=1e-5, atol=1e-6)
    # Its gradient reaches the actor through loc and scale, not the critic.
    risk.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.actor_network.parameters())
    assert all(p.grad is None for p in loss.constraint.cost_critic.network.parameters())


def test_the_critic_bootstraps_from_its_target_at_the_next_states_policy_parameters():
    loss = make_loss()
    for value in loss.target_cost_critic_network_params.values(True, True):
        value.data.add_(0.05)  # the target copy apart from the critic
    data = loss.compute_advantages(rollout(loss.actor_network))
    with torch.no_grad():
        params = loss.actor_network.get_dist_params(data["next"].select("observation").copy())
        with loss.target_cost_critic_network_params.to_module(loss.cost_critic_network):
            bootstrap = loss.cost_critic_network(params)["cost_quantiles"]
    terminated = data["next", "terminated"].float()
    expected = data["next", "cost"] + 0.99 * (1 - terminated) * bootstrap
    torch.testing.assert_close(data["cost_target", "0"], expected)
    torch.testing.assert_close(data["next", "loc"], params["loc"])


@pytest.mark.parametrize("threshold, violated", [(0.0, True), (1e6, False)])
def test_forward_takes_the_switchs_branch(threshold, violated):
    loss = make_loss(threshold=threshold)
    data = loss.compute_advantages(rollout(loss.actor_network)).reshape(-1)
    out = loss(data)
    assert bool(out["violated"]) == violated
    if violated:
        torch.testing.assert_close(out["loss_objective"], out["risk"])
    assert out["loss_cost_critic"].requires_grad and torch.isfinite(out["loss_cost_critic"])
    written = set(out.keys())
    assert set(loss.out_keys) <= written and written - set(loss.out_keys) <= {"explained_variance"}
    storages = [value.untyped_storage().data_ptr() for value in loss.state_dict().values() if value.numel()]
    assert len(storages) == len(set(storages))
    sum(value for key, value in out.items() if key.startswith("loss_")).backward()


def test_bad_input_is_rejected():
    loss = make_loss()
    over_states = CostConstraint(
        QuantileCostCritic(make_cost_critic("quantile", 16, (16,), num_components=25, in_keys=["observation"]), 25),
        MixtureCVaR(0.25),
        0.5,
    )
    with pytest.raises(ValueError, match="reads the state and the policy's parameters"):
        SDPOLoss(loss.actor_network, make_value(16, (16,)), over_states)
    with pytest.raises(ValueError, match="QuantileCostCritic"):
        SDPOLoss(loss.actor_network, make_value(16, (16,)), None)
    with pytest.raises(KeyError, match="compute_advantages"):
        loss(rollout(loss.actor_network).reshape(-1))
