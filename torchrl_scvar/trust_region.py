"""Trust-region policy steps with constraints, the piece TorchRL lacks that SDAC and SRCPO (the SRCPO repository's
trust-region baselines) build on: conjugate gradients on Fisher-vector products, and the step that maximises a
linearised objective within a KL ball while keeping linearised constraints, with a recovery step where no such
step exists (CPO, Achiam et al. 2017; SDAC, Kim, Lee and Oh 2023).

Flat vectors ``[P]`` throughout: ``P`` the number of policy parameters.

The constrained step solves, for the objective's gradient ``g``, the constraints' gradients ``b_i`` and their
violations ``c_i`` (value minus threshold, positive where violated), with ``H`` the Fisher matrix (the KL's Hessian):

    maximise g^T x   subject to   x^T H x / 2 <= max_kl,   b_i^T x + c_i <= 0 for every i,

through its dual in (lambda >= 0, nu > 0), ``x = H^-1 (g - B lambda) / nu``; where the constraints cannot all be met
inside the ball (the minimal-KL step that meets them, ``-H^-1 B lambda_0`` with ``lambda_0`` of the QP ``min
lambda^T S lambda / 2 - c^T lambda``, ``S = B^T H^-1 B``, leaves it), the recovery step goes along that step to the
ball's edge and ignores the objective, as SDAC does.

SRCPO's step (:func:`multi_target_trust_region_step`) asks instead for targets: the linearised objective raised by
the most the ball allows along its own gradient, ``sqrt(2 max_kl g^T H^-1 g)`` (TRPO's gain), and each active
constraint kept, ``b_i^T x + c_i <= 0``; the least-KL step that meets them, ``x = H^-1 (lambda_0 g - B lambda)`` with
``lambda >= 0`` of the QP ``min lambda^T S lambda / 2 - t^T lambda`` over the active rows (``S`` the Gram matrix
of ``(-g, b_i)`` in ``H^-1``, ``t`` the targets), is then shrunk into the ball where it leaves it. A constraint is
active where the ball reaches it, ``c_i + sqrt(2 max_kl b_i^T H^-1 b_i) >= 0``. Where one is violated the
objective is dropped: each violated constraint asks for the largest decrease the ball allows, the active ones to
stay met.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy import optimize
from torch import Tensor

from torchrl_scvar._validation import check_positive_int

__all__ = [
    "TrustRegionStep",
    "conjugate_gradient",
    "constrained_trust_region_step",
    "fisher_vector_product",
    "multi_target_trust_region_step",
]


def conjugate_gradient(
    matrix_vector: Callable[[Tensor], Tensor], b: Tensor, iterations: int = 10, tolerance: float = 1e-10
) -> Tensor:
    """An approximate solution of ``A x = b`` ``[P]`` for a symmetric positive-definite ``A`` known through
    ``matrix_vector(v) = A v``: ``iterations`` conjugate-gradient steps from 0, fewer once the squared residual
    falls below ``tolerance``."""
    check_positive_int(iterations, "iterations")
    x = torch.zeros_like(b)
    residual = b.clone()
    direction = b.clone()
    squared = residual.dot(residual)
    for _ in range(iterations):
        if squared <= tolerance:
            break
        product = matrix_vector(direction)
        curvature = direction.dot(product)
        if not curvature > 0:
            raise ValueError(f"the matrix is not positive definite along a search direction (curvature {curvature}).")
        step = squared / curvature
        x = x + step * direction
        residual = residual - step * product
        previous, squared = squared, residual.dot(residual)
        direction = residual + (squared / previous) * direction
    return x


def fisher_vector_product(kl: Tensor, parameters: Sequence[Tensor], damping: float = 0.0) -> Callable[[Tensor], Tensor]:
    """``v -> (H + damping I) v`` ``[P]``, with ``H`` the Hessian of the scalar ``kl`` (the mean KL from the old policy,
    zero with zero gradient at the old parameters, where its Hessian is the Fisher matrix) in ``parameters``, by
    double backward; the graph of ``kl`` is kept for repeated products."""
    if damping < 0:
        raise ValueError(f"damping must be >= 0; got {damping}.")
    parameters = list(parameters)
    gradient = torch.cat([g.reshape(-1) for g in torch.autograd.grad(kl, parameters, create_graph=True)])

    def product(vector: Tensor) -> Tensor:
        directional = gradient.dot(vector.detach())
        second = torch.autograd.grad(directional, parameters, retain_graph=True)
        return torch.cat([g.reshape(-1) for g in second]) + damping * vector

    return product


@dataclass(frozen=True)
class TrustRegionStep:
    """A constrained trust-region step and how it was found."""

    step: Tensor
    """The parameter change ``[P]``."""
    recovery: bool
    """Whether no step could keep every linearised constraint inside the ball: the step then only reduces the
    constraints."""
    predicted_kl: float
    """``step^T H step / 2`` in the quadratic model."""


def constrained_trust_region_step(
    gradient: Tensor,
    constraint_gradients: Sequence[Tensor],
    violations: Sequence[float],
    fisher_product: Callable[[Tensor], Tensor],
    max_kl: float,
    *,
    cg_iterations: int = 10,
    recovery_margin: float = 0.0,
) -> TrustRegionStep:
    """The step of the module docstring.

    Args:
        gradient: ``g`` ``[P]``, of the objective to maximise.
        constraint_gradients: ``b_i`` ``[P]`` each, of the constraints' values.
        violations: ``c_i``, each constraint's value minus its threshold (SDAC clips it at the largest decrease the
            ball allows along ``b_i``, ``sqrt(2 max_kl b_i^T H^-1 b_i)``, which keeps the dual bounded; so is it here).
        fisher_product: ``v -> H v`` (:func:`fisher_vector_product`, with damping).
        max_kl: the KL radius, > 0.
        cg_iterations: conjugate-gradient steps per solve.
        recovery_margin: SDAC's ``zeta``: added to the violations of a recovery step.
    """
    _check_step_inputs(constraint_gradients, violations, max_kl)

    def solve(vector: Tensor) -> Tensor:
        return conjugate_gradient(fisher_product, vector, cg_iterations)

    inverse_g = solve(gradient)
    inverse_b = torch.stack([solve(b) for b in constraint_gradients], dim=-1)  # [P, m]
    q = float(fisher_product(inverse_g).dot(inverse_g))
    r = (torch.stack(list(constraint_gradients), dim=-1).T @ inverse_g).double().numpy()  # b_i^T H^-1 g
    s = (torch.stack(list(constraint_gradients), dim=-1).T @ inverse_b).double().numpy()
    # S is a Gram matrix, positive semi-definite up to the conjugate gradients' error: lift it to definite.
    s = 0.5 * (s + s.T)
    s += np.eye(len(violations)) * (max(0.0, -float(np.linalg.eigvalsh(s).min())) + 1e-12)
    reach = np.sqrt(np.clip(2 * max_kl * np.diag(s), 0.0, None))
    c = np.minimum(np.asarray(violations, dtype=np.float64), reach)

    least_kl_lambda = _nonnegative_qp(s, c)
    least_kl = 0.5 * float(least_kl_lambda @ s @ least_kl_lambda)
    dual = None if least_kl >= max_kl * (1 - 1e-3) else _dual(q, r, s, c, max_kl)
    if dual is None:  # no step meets every constraint inside the ball, or the dual found none: recover
        c = np.minimum(np.asarray(violations, dtype=np.float64) + recovery_margin, reach)
        least_kl_lambda = _nonnegative_qp(s, c)
        least_kl = 0.5 * float(least_kl_lambda @ s @ least_kl_lambda)
        scale = math.sqrt(max_kl / least_kl) if least_kl > 0 else 0.0
        step = -scale * (inverse_b @ torch.as_tensor(least_kl_lambda, dtype=inverse_b.dtype))
        return TrustRegionStep(step, True, scale**2 * least_kl)
    lam, nu = dual
    step = (inverse_g - inverse_b @ torch.as_tensor(lam, dtype=inverse_b.dtype)) / nu
    return TrustRegionStep(step, False, 0.5 * float(fisher_product(step).dot(step)))


def multi_target_trust_region_step(
    gradient: Tensor,
    constraint_gradients: Sequence[Tensor],
    violations: Sequence[float],
    fisher_product: Callable[[Tensor], Tensor],
    max_kl: float,
    *,
    cg_iterations: int = 10,
) -> TrustRegionStep:
    """SRCPO's step of the module docstring (its ``MultiTROptimizer``); ``recovery`` where a constraint is violated.

    Args:
        gradient: ``g`` ``[P]``, of the objective to maximise.
        constraint_gradients: ``b_i`` ``[P]`` each, of the constraints' values.
        violations: ``c_i``, each constraint's value minus its threshold (positive where violated).
        fisher_product: ``v -> H v`` (:func:`fisher_vector_product`, with damping).
        max_kl: the KL radius, > 0.
        cg_iterations: conjugate-gradient steps per solve.
    """
    _check_step_inputs(constraint_gradients, violations, max_kl)
    rows = torch.stack([-gradient, *constraint_gradients], dim=-1)  # [P, 1 + m]: the objective's row is -g
    inverse_rows = torch.stack([conjugate_gradient(fisher_product, row, cg_iterations) for row in rows.T], dim=-1)
    s = (rows.T @ inverse_rows).double().numpy()
    s = 0.5 * (s + s.T)
    s += np.eye(len(s)) * (max(0.0, -float(np.linalg.eigvalsh(s).min())) + 1e-12)
    reach = np.sqrt(np.clip(2 * max_kl * np.diag(s), 0.0, None))
    c = np.asarray(violations, dtype=np.float64)
    recovery = bool((c > 0).any())
    active = c + reach[1:] >= 0
    if recovery:  # the objective dropped: a violated constraint asks for the ball's largest decrease
        indices = 1 + np.flatnonzero(active)
        targets = np.where(c > 0, reach[1:], np.minimum(c, reach[1:]))[active]
    else:
        indices = np.concatenate([[0], 1 + np.flatnonzero(active)])
        targets = np.concatenate([[reach[0]], c[active]])
    lam = _nonnegative_qp(s[np.ix_(indices, indices)], targets)
    least_kl = 0.5 * float(lam @ s[np.ix_(indices, indices)] @ lam)
    scale = min(math.sqrt(max_kl / least_kl), 1.0) if least_kl > 0 else 0.0
    step = -scale * (inverse_rows[:, indices] @ torch.as_tensor(lam, dtype=inverse_rows.dtype))
    return TrustRegionStep(step, recovery, scale**2 * least_kl)


def _check_step_inputs(constraint_gradients: Sequence[Tensor], violations: Sequence[float], max_kl: float) -> None:
    if not max_kl > 0:
        raise ValueError(f"max_kl must be > 0; got {max_kl}.")
    if len(constraint_gradients) != len(violations) or not constraint_gradients:
        raise ValueError(
            f"constraint_gradients and violations must list the same constraints, at least one; got "
            f"{len(constraint_gradients)} and {len(violations)}."
        )


def _nonnegative_qp(s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``argmin_{lambda >= 0} lambda^T S lambda / 2 - c^T lambda``."""
    result = optimize.minimize(
        lambda x: 0.5 * x @ s @ x - c @ x,
        np.zeros_like(c),
        jac=lambda x: s @ x - c,
        bounds=[(0.0, None)] * len(c),
        method="L-BFGS-B",
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 500},
    )
    return result.x


def _dual(q: float, r: np.ndarray, s: np.ndarray, c: np.ndarray, max_kl: float) -> tuple[np.ndarray, float] | None:
    """``argmin_{lambda >= 0, nu > 0} (q - 2 r^T lambda + lambda^T S lambda) / (2 nu) - c^T lambda + nu max_kl``;
    None where the solver fails."""

    def objective(x):
        lam, nu = x[:-1], x[-1]
        quadratic = q - 2 * r @ lam + lam @ s @ lam
        value = quadratic / (2 * nu) - c @ lam + nu * max_kl
        jacobian = np.append((s @ lam - r) / nu - c, max_kl - quadratic / (2 * nu**2))
        return value, jacobian

    start = np.append(np.zeros_like(c), math.sqrt(max(q, 1e-12) / (2 * max_kl)))
    result = optimize.minimize(
        objective,
        start,
        jac=True,
        bounds=[(0.0, None)] * len(c) + [(1e-12, None)],
        method="L-BFGS-B",
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 1000},
    )
    if not result.success or not np.isfinite(result.x).all():
        return None
    return result.x[:-1], float(result.x[-1])
