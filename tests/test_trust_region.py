"""The constrained trust-region step against closed forms (conjugate gradients, the Fisher matrix of a Gaussian
policy, TRPO's step, the recovery step) and against scipy solving the same quadratic program on the step itself."""

import math

import numpy as np
import pytest
import torch
from scipy import optimize

from torchrl_scvar.trust_region import (
    conjugate_gradient,
    constrained_trust_region_step,
    fisher_vector_product,
    multi_target_trust_region_step,
)

f64 = torch.float64


def random_spd(size, seed=0):
    generator = torch.Generator().manual_seed(seed)
    root = torch.randn(size, size, generator=generator, dtype=f64)
    return root @ root.T + 0.5 * torch.eye(size, dtype=f64)


def test_conjugate_gradients_solve_a_positive_definite_system():
    matrix = random_spd(12)
    b = torch.randn(12, generator=torch.Generator().manual_seed(1), dtype=f64)
    x = conjugate_gradient(lambda v: matrix @ v, b, iterations=40)
    torch.testing.assert_close(x, torch.linalg.solve(matrix, b))
    with pytest.raises(ValueError, match="not positive definite"):
        conjugate_gradient(lambda v: -v, b)


def test_the_fisher_vector_product_is_the_kl_hessian_of_a_gaussian_policy():
    """A linear Gaussian policy, mean W s and log-std l: at the old parameters the KL's Hessian is the Fisher matrix,
    sum over states of W's block s s^T / sigma^2 and 2 on each log-std."""
    generator = torch.Generator().manual_seed(0)
    states = torch.randn(16, 3, generator=generator, dtype=f64)
    weight = torch.randn(2, 3, generator=generator, dtype=f64, requires_grad=True)
    log_std = torch.tensor([0.1, -0.3], dtype=f64, requires_grad=True)
    old = torch.distributions.Normal((states @ weight.T).detach(), log_std.exp().detach())
    new = torch.distributions.Normal(states @ weight.T, log_std.exp())
    kl = torch.distributions.kl_divergence(old, new).sum(-1).mean()
    product = fisher_vector_product(kl, [weight, log_std], damping=0.1)
    second_moment = states.T @ states / len(states)
    fisher = torch.block_diag(
        *(second_moment / math.exp(2 * value) for value in (0.1, -0.3)), 2 * torch.eye(2, dtype=f64)
    )
    vector = torch.randn(8, generator=generator, dtype=f64)
    torch.testing.assert_close(product(vector), fisher @ vector + 0.1 * vector)


def brute_force(g, h, constraints, max_kl):
    """maximise g^T x s.t. x^T H x / 2 <= max_kl, b^T x + c <= 0 for each (b, c), by scipy's trust-constr on x."""
    g, h = g.numpy(), h.numpy()
    ball = optimize.NonlinearConstraint(
        lambda x: 0.5 * x @ h @ x, -np.inf, max_kl, jac=lambda x: h @ x, hess=lambda x, v: v[0] * h
    )
    rows = np.stack([b.numpy() for b, _ in constraints])
    linear = optimize.LinearConstraint(rows, -np.inf, -np.array([c for _, c in constraints]))
    result = optimize.minimize(
        lambda x: -g @ x,
        np.zeros_like(g),
        jac=lambda x: -g,
        hess=lambda x: np.zeros((len(g), len(g))),
        constraints=[ball, linear],
        method="trust-constr",
        options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 5000},
    )
    assert result.status in (1, 2)  # first-order optimal, or the step fell below xtol
    return torch.tensor(result.x, dtype=f64)


def setup(seed=0, size=5):
    generator = torch.Generator().manual_seed(seed)
    h = random_spd(size, seed)
    g = torch.randn(size, generator=generator, dtype=f64)
    # Constraints that the objective's ascent raises, so that they bind.
    b1 = g + 0.5 * torch.randn(size, generator=generator, dtype=f64)
    b2 = 0.5 * g + torch.randn(size, generator=generator, dtype=f64)
    return h, g, b1, b2


def test_a_slack_constraint_leaves_trpos_step():
    h, g, b1, _ = setup()
    max_kl = 0.01
    step = constrained_trust_region_step(g, [b1], [-10.0], lambda v: h @ v, max_kl, cg_iterations=40)
    inverse_g = torch.linalg.solve(h, g)
    trpo = math.sqrt(2 * max_kl / float(g @ inverse_g)) * inverse_g
    assert not step.recovery
    torch.testing.assert_close(step.step, trpo, rtol=1e-4, atol=1e-7)
    assert step.predicted_kl == pytest.approx(max_kl, rel=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("violations", [[0.02], [-0.01], [0.01, 0.005], [-0.002, 0.01]])
def test_active_constraints_give_the_quadratic_programs_solution(seed, violations):
    h, g, b1, b2 = setup(seed)
    gradients = [b1, b2][: len(violations)]
    max_kl = 0.01
    step = constrained_trust_region_step(g, gradients, violations, lambda v: h @ v, max_kl, cg_iterations=40)
    if step.recovery:  # no step meets the constraints inside the ball: SLSQP would find none either
        pytest.skip("infeasible draw")
    expected = brute_force(g, h, list(zip(gradients, violations, strict=True)), max_kl)
    torch.testing.assert_close(step.step, expected, rtol=2e-3, atol=2e-5)


def test_where_no_step_meets_the_constraint_it_recovers_along_the_constraint_gradient():
    h, g, b1, _ = setup()
    max_kl = 0.01
    step = constrained_trust_region_step(g, [b1], [5.0], lambda v: h @ v, max_kl, cg_iterations=40)
    inverse_b = torch.linalg.solve(h, b1)
    expected = -math.sqrt(2 * max_kl / float(b1 @ inverse_b)) * inverse_b  # the largest decrease in the ball
    assert step.recovery
    torch.testing.assert_close(step.step, expected, rtol=1e-4, atol=1e-7)
    assert step.predicted_kl == pytest.approx(max_kl, rel=1e-4)


def least_kl_step(h, g, constraints, max_kl):
    """SRCPO's step written on x: the least x^T H x / 2 with g^T x >= sqrt(2 max_kl g^T H^-1 g) (unless a
    constraint is violated: then no objective row, and each violated constraint asks for b^T x <= -sqrt(2 max_kl
    b^T H^-1 b)) and b^T x + c <= 0 for each other constraint the ball reaches, by scipy's SLSQP; then shrunk into
    the ball."""
    h_np = h.numpy()

    def reach(vector):
        return math.sqrt(2 * max_kl * float(vector @ torch.linalg.solve(h, vector)))

    violated = any(c > 0 for _, c in constraints)
    rows, bounds = ([] if violated else [-g.numpy()]), ([] if violated else [-reach(g)])
    for b, c in constraints:
        if c > 0:
            rows.append(b.numpy()), bounds.append(-reach(b))
        elif c + reach(b) >= 0:
            rows.append(b.numpy()), bounds.append(-c)
    result = optimize.minimize(
        lambda x: 0.5 * x @ h_np @ x,
        np.zeros(len(g)),
        jac=lambda x: h_np @ x,
        constraints=[optimize.LinearConstraint(np.stack(rows), -np.inf, np.array(bounds))],
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    assert result.success
    x = torch.tensor(result.x, dtype=f64)
    return x * min(1.0, math.sqrt(max_kl / (0.5 * float(x @ h @ x))))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("violations", [[-10.0], [-0.01], [-0.002, -0.03], [0.02], [0.01, -0.005]])
def test_srcpos_step_is_the_least_kl_step_that_meets_its_targets(seed, violations):
    h, g, b1, b2 = setup(seed)
    gradients = [b1, b2][: len(violations)]
    max_kl = 0.01
    step = multi_target_trust_region_step(g, gradients, violations, lambda v: h @ v, max_kl, cg_iterations=40)
    assert step.recovery == any(c > 0 for c in violations)
    expected = least_kl_step(h, g, list(zip(gradients, violations, strict=True)), max_kl)
    torch.testing.assert_close(step.step, expected, rtol=2e-3, atol=2e-5)
    assert step.predicted_kl <= max_kl * (1 + 1e-6)


def test_srcpos_step_with_slack_constraints_is_trpos_and_a_violated_one_descends_it():
    h, g, b1, _ = setup()
    max_kl = 0.01
    inverse_g, inverse_b = torch.linalg.solve(h, g), torch.linalg.solve(h, b1)
    free = multi_target_trust_region_step(g, [b1], [-10.0], lambda v: h @ v, max_kl, cg_iterations=40)
    trpo = math.sqrt(2 * max_kl / float(g @ inverse_g)) * inverse_g
    torch.testing.assert_close(free.step, trpo, rtol=1e-4, atol=1e-7)
    violated = multi_target_trust_region_step(g, [b1], [5.0], lambda v: h @ v, max_kl, cg_iterations=40)
    expected = -math.sqrt(2 * max_kl / float(b1 @ inverse_b)) * inverse_b
    torch.testing.assert_close(violated.step, expected, rtol=1e-4, atol=1e-7)
    assert violated.recovery and violated.predicted_kl == pytest.approx(max_kl, rel=1e-4)


@pytest.mark.parametrize("step_function", [constrained_trust_region_step, multi_target_trust_region_step])
def test_bad_input_is_refused(step_function):
    h, g, b1, _ = setup()
    with pytest.raises(ValueError, match="max_kl must be > 0"):
        step_function(g, [b1], [0.0], lambda v: h @ v, 0.0)
    with pytest.raises(ValueError, match="same constraints, at least one"):
        step_function(g, [b1], [0.0, 1.0], lambda v: h @ v, 0.01)
