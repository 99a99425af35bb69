"""The constraint attached to TorchRL's own TD3 loss."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_scvar.modules import make_qvalue
from torchrl_scvar.objectives import ConstrainedLoss, ConstraintOptions, constrained, make_constraint

SPEC = Bounded(-torch.ones(1), torch.ones(1), (1,))
THRESHOLD = 0.25


def make_td3(with_constraint, seed=0):
    torch.manual_seed(seed)
    actor = TensorDictModule(
        nn.Sequential(MLP(in_features=1, out_features=1, num_cells=[32, 32]), nn.Tanh()),
        in_keys=["observation"],
        out_keys=["action"],
    )
    qvalue = make_qvalue(1, 1, (32, 32))
    if not with_constraint:
        loss = TD3Loss(actor, qvalue, action_spec=SPEC)
    else:
        options = ConstraintOptions(hidden=(32, 32), num_samples=64, loc_range=(0.0, 1.0))
        constraint = make_constraint("gmm_ssac", 2, THRESHOLD, options=options)
        loss = constrained(TD3Loss)(actor, qvalue, action_spec=SPEC, constraint=constraint)
    loss.make_value_estimator(gamma=0.99)
    return loss, actor


def bandit_batch(size=256, actor=None):
    """One-step episodes: reward -(a - 0.8)^2 (best at a = 0.8), cost (a + 1) / 2 (at most d = 0.25 needs
    a <= -0.5). The actions
    are the policy's plus exploration noise, as a collector would gather them: the dual weight reads the risk of
    the batch's own actions."""
    action = torch.rand(size, 1) * 2 - 1
    if actor is not None:
        with torch.no_grad():
            policy = actor(TensorDict({"observation": torch.zeros(size, 1)}, [size]))["action"]
        action = (policy + 0.2 * torch.randn(size, 1)).clamp(-1, 1)
    zeros = torch.zeros(size, 1)
    ones = torch.ones(size, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": zeros,
            "action": action,
            "next": {
                "observation": zeros,
                "reward": -(action - 0.8).square(),
                "cost": (action + 1) / 2,
                "done": ones,
                "terminated": ones,
            },
        },
        [size],
    )


def train(loss, actor, updates=600):
    """Returns the policy's mean action over the last third of the updates (primal-dual iterates oscillate)."""
    optimizer = torch.optim.Adam(
        [
            {"params": actor.parameters(), "lr": 1e-3},
            {
                "params": [p for name, p in loss.named_parameters() if "actor" not in name and "lagrange" not in name],
                "lr": 3e-3,
            },
            {"params": [p for name, p in loss.named_parameters() if "lagrange" in name], "lr": 2e-2},
        ]
    )
    updater = SoftUpdate(loss, tau=0.05)
    actions = []
    for _ in range(updates):
        batch = bandit_batch(actor=actor)
        out = loss(batch)
        optimizer.zero_grad()
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimizer.step()
        updater.step()
        with torch.no_grad():
            actions.append(actor(TensorDict({"observation": torch.zeros(1, 1)}, [1]))["action"].item())
    late = actions[2 * updates // 3 :]
    diagnostics = loss.diagnostics(batch) if isinstance(loss, ConstrainedLoss) else {}  # plain TD3 has none
    return sum(late) / len(late), out.update(diagnostics)


@pytest.mark.slow
def test_td3_with_the_scvar_constraint_learns_to_respect_the_cost_limit():
    unconstrained_action, _ = train(*make_td3(with_constraint=False))
    constrained_action, out = train(*make_td3(with_constraint=True))
    assert unconstrained_action == pytest.approx(0.8, abs=0.1)
    # Cost (a + 1) / 2 <= 0.25 means a <= -0.5; the dual keeps the policy near that boundary (measured: -0.36).
    assert -0.7 < constrained_action < -0.1
    assert out["kappa"].item() > 1.0
    assert {"loss_actor", "loss_qvalue", "loss_cost_critic", "loss_lagrange", "risk", "kappa"} <= set(out.keys())


def test_constrained_loss_adds_the_penalty_to_the_base_actor_loss_and_updates_every_target():
    loss, actor = make_td3(with_constraint=True)
    batch = bandit_batch(64)
    torch.manual_seed(1)
    base = TD3Loss.forward(loss, batch.clone())
    torch.manual_seed(1)
    out = loss(batch.clone())
    policy = batch.clone()
    policy.set("action", actor(batch.select("observation").copy())["action"])
    coefficient = loss.constraint.actor_risk_weight(loss.risk_of(batch))
    expected = base["loss_actor"] + coefficient * loss.risk_of(policy).mean()
    torch.testing.assert_close(out["loss_actor"], expected)
    updater = SoftUpdate(loss, tau=1.0)
    assert set(updater._target_names) >= {
        "target_cost_critic_network_params",
        "target_qvalue_network_params",
        "target_actor_network_params",
    }
    for params in loss.cost_critic_network_params.values(True, True):
        params.data.add_(1.0)
    updater.step()
    for new, target in zip(
        loss.cost_critic_network_params.values(True, True),
        loss.target_cost_critic_network_params.values(True, True),
        strict=True,
    ):
        torch.testing.assert_close(new.data, target.data)


def test_constrained_loss_divides_the_actor_loss_by_one_plus_its_coefficient_when_asked():
    loss, actor = make_td3(with_constraint=True)
    batch = bandit_batch(64)
    torch.manual_seed(1)
    plain = loss(batch.clone())["loss_actor"]
    loss.constraint.normalize_actor = True
    torch.manual_seed(1)
    normalized = loss(batch.clone())["loss_actor"]
    coefficient = loss.constraint.actor_risk_weight(loss.risk_of(batch))
    torch.testing.assert_close(normalized, plain / (1 + coefficient))


def test_constrained_loss_rejects_mismatched_action_keys():
    loss, actor = make_td3(with_constraint=True)
    with pytest.raises(ValueError, match="the constraint reads the action at 'act'"):
        loss.set_keys(action="act")
