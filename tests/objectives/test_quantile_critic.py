"""The quantile cost critic (QR-DQN) of the distributional PPO-family baselines: its loss against a direct
evaluation of the formula, its minimiser against the quantiles of a known law, and its Bellman target and risks
inside a constraint."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from tests.objectives.helpers import ACTION_DIM, OBSERVATION_DIM, make_batch, make_networks
from torchrl_scvar.modules import make_cost_critic
from torchrl_scvar.objectives import CostConstraint, QuantileCostCritic, SafeSACLoss
from torchrl_scvar.objectives.cost_critics import quantile_huber_loss, quantile_levels
from torchrl_scvar.risk import GaussianCVaR, MixtureCVaR, mixture_cvar


def reference_loss(prediction, target, kappa):
    """The quantile Huber loss written out term by term."""
    count = len(prediction)
    total = 0.0
    for i, theta in enumerate(prediction):
        tau = (2 * i + 1) / (2 * count)
        terms = []
        for sample in target:
            u = sample - theta
            huber = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
            terms.append(abs(tau - (1.0 if u < 0 else 0.0)) * huber / kappa)
        total += sum(terms) / len(terms)
    return total


@pytest.mark.parametrize("kappa", [1.0, 0.3])
def test_the_quantile_huber_loss_is_the_formula(kappa):
    generator = torch.Generator().manual_seed(0)
    prediction = torch.randn(3, 5, generator=generator, dtype=torch.float64)
    target = 2 * torch.randn(3, 7, generator=generator, dtype=torch.float64)
    loss = quantile_huber_loss(prediction, target, kappa)
    expected = [reference_loss(p.tolist(), t.tolist(), kappa) for p, t in zip(prediction, target, strict=True)]
    torch.testing.assert_close(loss, torch.tensor(expected, dtype=torch.float64))


def test_its_minimiser_is_the_target_laws_quantiles_at_the_midpoint_levels():
    """Exponential(1), as 4000 points at its own stratified levels: the quantile at tau is -log(1 - tau); a small
    kappa makes the Huber quantile the quantile itself."""
    samples = -torch.log(1 - (torch.arange(4000, dtype=torch.float64) + 0.5) / 4000).unsqueeze(0)
    theta = torch.zeros(1, 8, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.Adam([theta], lr=0.02)
    for _ in range(800):
        optimizer.zero_grad()
        quantile_huber_loss(theta, samples, kappa=1e-3).sum().backward()
        optimizer.step()
    expected = -torch.log(1 - quantile_levels(8, dtype=torch.float64))
    torch.testing.assert_close(theta.detach()[0], expected, atol=0.02, rtol=0.01)


def test_the_critic_reads_its_quantiles_as_equal_weight_points_and_regresses_on_the_bellman_image():
    network = make_cost_critic("quantile", 3, (8,), num_components=4, in_keys=["observation"])
    critic = QuantileCostCritic(network, num_quantiles=4)
    quantiles = torch.tensor([[0.0, 1.0, 2.0, 9.0]])
    output = TensorDict({"cost_quantiles": quantiles}, [1])
    loc, scale, weight = critic.mixture(output)
    assert torch.equal(loc, quantiles) and not scale.any() and torch.allclose(weight, torch.full((1, 4), 0.25))
    # CVaR_0.25 of four equal points is the largest, 9; CVaR_0.5 the mean of the two largest.
    assert mixture_cvar(loc, scale, weight, 0.25).item() == pytest.approx(9.0, abs=1e-4)
    assert mixture_cvar(loc, scale, weight, 0.5).item() == pytest.approx(5.5, abs=1e-4)
    mean, std = 3.0, math.sqrt(((quantiles - 3.0) ** 2).mean().item())
    phi = math.exp(-0.5 * 0.6744897501960817**2) / math.sqrt(2 * math.pi)  # at Phi^-1(0.75)
    assert GaussianCVaR(0.25)(loc, scale, weight).item() == pytest.approx(mean + std * phi / 0.25, rel=1e-4)
    cost, terminated = torch.tensor([[0.5]]), torch.tensor([[False]])
    (target,) = critic.regression_target(output, output, cost, terminated, gamma=0.9)
    torch.testing.assert_close(target, 0.5 + 0.9 * quantiles)
    (terminal,) = critic.regression_target(output, output, cost, torch.tensor([[True]]), gamma=0.9)
    torch.testing.assert_close(terminal, torch.full((1, 4), 0.5))


def test_a_network_of_another_size_is_refused_where_it_is_read():
    network = make_cost_critic("quantile", 3, (8,), num_components=5, in_keys=["observation"])
    critic = QuantileCostCritic(network, num_quantiles=4)
    with pytest.raises(ValueError, match="outputs 5 values; num_quantiles is 4"):
        critic.mixture(TensorDict({"cost_quantiles": torch.zeros(2, 5)}, [2]))
    with pytest.raises(ValueError, match="kappa must be > 0"):
        QuantileCostCritic(network, 5, kappa=0.0)


def test_inside_a_safe_sac_loss_its_regression_fits_the_quantiles_of_a_constant_cost():
    """Each pair loops onto itself with a cost of 1 per step, never terminal, at gamma 0.5: every quantile of the
    discounted return is 1 / (1 - 0.5) = 2, which the critic reaches through its own bootstrap."""
    actor, qvalue = make_networks()
    network = make_cost_critic("quantile", OBSERVATION_DIM + ACTION_DIM, (16,), num_components=5)
    constraint = CostConstraint(QuantileCostCritic(network, 5), MixtureCVaR(0.25), threshold=1.0, gamma=0.5)
    loss = SafeSACLoss(actor, qvalue, constraint)
    updater = SoftUpdate(loss, tau=0.2)
    batch = make_batch()
    batch.set(("next", "cost"), torch.ones_like(batch["next", "cost"]))
    batch.set(("next", "observation"), batch["observation"])
    batch.set(("next", "action"), batch["action"])  # the bootstrap's a' (the loss's forward draws it from pi)
    optimizer = torch.optim.Adam(loss.cost_critic_network_params.parameters(), lr=1e-2)
    for _ in range(400):
        optimizer.zero_grad()
        loss.cost_critic_loss(batch).mean().backward()
        optimizer.step()
        updater.step()
    quantiles = loss.cost_distribution(batch)[0].detach()
    torch.testing.assert_close(quantiles, torch.full_like(quantiles, 2.0), atol=0.1, rtol=0.0)
