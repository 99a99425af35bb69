"""docs/paper_errata.md §6 through the real loss and network: the one-state crash chain (each step crashes with
probability 0.2, cost 4, terminal; else cost 0 and the chain goes on; gamma 0.8, true mean return 2.2222; K = 4,
M = 200, 512 transitions a batch). The return law has atoms at 4 * 0.8^n with probabilities 0.2 * 0.8^n."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from torchrl_scvar import mixture_moments, wasserstein1_to_samples
from torchrl_scvar.modules import make_actor, make_qvalue
from torchrl_scvar.objectives import ConstraintOptions, make_safe_sac_loss

GAMMA, BATCH, TRUE_MEAN = 0.8, 512, 0.8 / 0.36


def train_on_the_crash_chain(regression, blend, updates, seed):
    torch.manual_seed(seed)
    spec = Bounded(-torch.ones(1), torch.ones(1), (1,))
    loss = make_safe_sac_loss(
        "gmm_ssac",
        make_actor(1, spec, (8,)),
        make_qvalue(1, 1, (8,)),
        observation_dim=1,
        action_dim=1,
        threshold=1.0,
        gamma=GAMMA,
        options=ConstraintOptions(
            hidden=(64, 64), num_samples=200, blend=blend, regression=regression, loc_range=(0.0, 4.0)
        ),
    )
    optimizer = torch.optim.Adam(loss.cost_critic_network_params.values(True, True), lr=1e-3)
    updater = SoftUpdate(loss, tau=0.05)
    observation = torch.ones(BATCH, 1)
    # The last third at a fifth of the learning rate: the targets are noisy, and the fixed point is what is measured.
    schedule = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=[2 * updates // 3], gamma=0.2)
    for _ in range(updates):
        crash = torch.rand(BATCH, 1) < 0.2
        action = spec.rand((BATCH,))
        batch = TensorDict(
            {
                "observation": observation,
                "action": action,
                "next": {
                    "observation": observation,
                    "action": spec.rand((BATCH,)),
                    "cost": 4.0 * crash,
                    "terminated": crash,
                },
            },
            [BATCH],
        )
        optimizer.zero_grad()
        loss.cost_critic_loss(batch).mean().backward()
        optimizer.step()
        schedule.step()
        updater.step()
    # Read from the target critic: its Polyak average is steadier than the online critic's last step.
    with torch.no_grad():
        query = TensorDict({"observation": torch.ones(1, 1), "action": torch.zeros(1, 1)}, [1])
        mixture = loss.constraint.cost_critic.mixture(
            loss._cost_critic_output(query, loss.target_cost_critic_network_params)
        )
    returns = 4 * GAMMA ** torch.distributions.Geometric(probs=torch.tensor(0.2)).sample((100000,))
    return mixture, mixture_moments(*mixture)[0].item(), wasserstein1_to_samples(*mixture, returns[None]).item()


@pytest.mark.slow
@pytest.mark.parametrize("blend, seed", [(0.6, 0), (1.0, 4)])
def test_moments_regression_recovers_the_mean_and_finds_the_crash_component(blend, seed):
    (loc, scale, weight), mean, distance = train_on_the_crash_chain("moments", blend, 900, seed)
    # Measured (docs/losses.md): within 4% at beta = 0.6 (seeds 0-3) and 1.4% at beta = 1.0 (seeds 4-7), against
    # -9% to -31% for the paper's regression at beta = 1.0; W1 0.11 to 0.15.
    assert mean == pytest.approx(TRUE_MEAN, rel=0.05)
    crash = (loc - 4.0).abs().argmin()
    assert abs(loc[0, crash].item() - 4.0) < 0.1
    assert weight[0, crash].item() == pytest.approx(0.2, abs=0.05)
    assert distance < 0.17


@pytest.mark.slow
def test_parameters_regression_underestimates_at_high_blend_as_measured():
    """Pins the paper's regression (Alg. 2 step 11) as measured, so that nobody mistakes it for a bug.

    At beta = 1.0 after 300 updates, seeds 4-7 (docs/losses.md): learned means 1.718, 1.582, 1.544, 2.021 against
    the true 2.222 (-23%, -29%, -31%, -9%), W1 0.65 to 0.85. Averaging each parameter over transitions loses the
    covariance of a component's weight and location; at beta = 1 nothing of the current mixture steadies the
    targets. The moments regression on the same protocol stays within 1% (the test above).
    """
    for seed in range(4, 8):
        _, mean, distance = train_on_the_crash_chain("parameters", 1.0, 300, seed)
        assert mean < 0.92 * TRUE_MEAN
        assert distance > 0.5


@pytest.mark.parametrize("regression, revives", [("moments", True), ("parameters", False)])
def test_a_dead_component_gets_a_gradient_toward_its_target_weight_only_under_the_moments_regression(
    regression, revives
):
    from tensordict.nn import TensorDictModule

    from torchrl_scvar.objectives.cost_critics import GMMCostCritic

    network = TensorDictModule(torch.nn.Identity(), ["observation"], ["loc", "scale", "weight"])
    critic = GMMCostCritic(network, num_components=2, regression=regression)
    logits = torch.tensor([[0.0, -34.5]], requires_grad=True)  # weights 1 - 1e-15 and 1e-15: dead
    prediction = TensorDict(
        {"loc": torch.tensor([[0.0, 1.0]]), "scale": torch.ones(1, 2), "weight": torch.softmax(logits, -1)}, [1]
    )
    target = (torch.tensor([[0.0, 1.0]]), torch.ones(1, 2), torch.tensor([[0.5, 0.5]]))  # reseeded: revive it
    critic.regression_loss(prediction, target).sum().backward()
    # Cross-entropy: the logits' gradient is w - w* = -0.5 at the dead component; squared error: ~ -1e-15.
    assert (logits.grad[0, 1].item() < -0.4) == revives


def test_parameters_regression_is_the_papers_sum_of_squared_parameter_errors():
    from tensordict.nn import TensorDictModule

    from torchrl_scvar.objectives.cost_critics import GMMCostCritic

    network = TensorDictModule(torch.nn.Identity(), ["observation"], ["loc", "scale", "weight"])
    critic = GMMCostCritic(network, num_components=2, regression="parameters")
    prediction = TensorDict(
        {
            "loc": torch.tensor([[0.0, 1.0], [2.0, 3.0]]),
            "scale": torch.tensor([[1.0, 2.0], [0.5, 0.5]]),
            "weight": torch.tensor([[0.5, 0.5], [0.9, 0.1]]),
        },
        [2],
    )
    target = (
        torch.tensor([[1.0, 1.0], [2.0, 1.0]]),
        torch.tensor([[1.0, 1.0], [0.5, 1.5]]),
        torch.tensor([[0.2, 0.8], [0.9, 0.1]]),
    )
    # Alg. 2 step 11: sum_k (mu_k - mu*_k)^2 + (sigma_k - sigma*_k)^2 + (w_k - w*_k)^2, per state-action pair.
    expected = [1.0 + 1.0 + 0.09 + 0.09, 4.0 + 1.0]
    assert critic.regression_loss(prediction, target).tolist() == pytest.approx(expected)
