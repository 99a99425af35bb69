"""The dual weight (Lagrange multiplier) kappa >= 0 of a risk constraint ``Risk <= d``."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_scvar._validation import check_choice

__all__ = ["LagrangeMultiplier", "StatewiseLagrange"]

PARAMETERIZATIONS = ("softplus", "exp")


class LagrangeMultiplier(nn.Module):
    """A non-negative dual weight ``kappa`` learned by gradient descent on ``kappa * (d - Risk)`` (Eq. 22).

    The loss lowers kappa while the risk is below the threshold and raises it while above, and kappa stays >= 0
    by construction:

    - ``"softplus"``: ``kappa = softplus(p)`` (WC-SAC's official code; p = 0 gives ln 2);
    - ``"exp"``: ``kappa = exp(p)`` (CAL's official code, ``log_lam``).

    Args:
        initial_value: kappa at the start, > 0 (default ln 2 = 0.6931, both official codes' start).
        parameterization: ``"softplus"`` (default) or ``"exp"``.
        fixed: keep kappa at ``initial_value`` (a buffer; the loss is then constant and 0 also allowed).
    """

    def __init__(
        self, initial_value: float = math.log(2.0), parameterization: str = "softplus", fixed: bool = False
    ) -> None:
        super().__init__()
        check_choice(parameterization, "parameterization", PARAMETERIZATIONS)
        if not (initial_value > 0 or (fixed and initial_value == 0)):
            raise ValueError(f"initial_value must be > 0 (or 0 with fixed=True); got {initial_value}.")
        self.parameterization, self.fixed = parameterization, fixed
        if fixed:
            self.register_buffer("fixed_value", torch.tensor(float(initial_value)))
            return
        if parameterization == "softplus":
            raw = initial_value + math.log(-math.expm1(-initial_value))
        else:
            raw = math.log(initial_value)
        self.raw = nn.Parameter(torch.tensor(raw))

    def forward(self) -> Tensor:
        """kappa, a scalar tensor (differentiable in the raw parameter)."""
        if self.fixed:
            return self.fixed_value
        if self.parameterization == "softplus":
            return nn.functional.softplus(self.raw)
        return self.raw.exp()

    def loss(self, risk: Tensor, threshold: float) -> Tensor:
        """Eq. 22: ``mean(kappa * (d - Risk))``, with the risk detached so that only kappa learns from it."""
        return (self() * (threshold - risk.detach())).mean()

    def extra_repr(self) -> str:
        return f"parameterization={self.parameterization!r}, fixed={self.fixed}"


class StatewiseLagrange(nn.Module):
    """A dual weight per state, ``kappa(s) >= 0`` from a small network, learned by gradient descent on
    ``kappa(s) * (d - Risk(s, pi(s)))`` state by state (the "for all t" of Eq. 18; Feasible Actor-Critic, Ma et
    al. 2021), instead of one weight on the batch's mean risk (Eq. 22).

    ``kappa(s) = exp(f(s))`` kept in ``[floor, cap]``, and the dual step moves ``f(s) = log kappa(s)`` by the
    violation ``Risk(s) - d`` whatever kappa(s) is (the loss is ``mean_s f(s) (d - Risk(s))``): a multiplicative step,
    from 0.01 to 1 as fast as from 1 to 100. A state at a bound takes no step beyond it, so it leaves the bound as soon
    as its constraint turns the other way. Why not a step on kappa itself (``softplus``, FAC's choice): its slope
    vanishes near 0, and on RiskToy a junction whose kappa had decayed to 0.014 while the policy was safe stayed there
    after the policy took the shortcut (Risk 1.31 > d); and why the floor: a step on ``f`` without one sent every
    state's f below -100 within 1000 updates (the slack states pull the shared network down), and kappa = 0 for
    good. A cap that passes the gradient (f winding up above it while a state stays infeasible) was measured too and
    did no better: 4 of 5 seeds safe on RiskToy against 5 of 5 (docs/toy_demo.md, this version). No dual step is
    taken during the first ``warmup`` calls of :meth:`loss` (the critic's broad initial components would drive every
    state to the cap).

    Args:
        observation_dim: the observation's size.
        hidden: the network's hidden sizes.
        initial_value: kappa(s) at the start for every s, in (floor, cap) (the output layer starts at zero weights).
        cap: the largest kappa(s).
        floor: the smallest kappa(s), > 0.
        warmup: calls of :meth:`loss` without a dual step.
    """

    def __init__(
        self,
        observation_dim: int,
        hidden: tuple[int, ...] = (64, 64),
        *,
        initial_value: float = math.log(2.0),
        cap: float = 100.0,
        floor: float = 1e-3,
        warmup: int = 128,
    ) -> None:
        super().__init__()
        if not 0 < floor < initial_value < cap:
            raise ValueError(
                f"need 0 < floor < initial_value < cap; got floor={floor}, initial_value={initial_value}, cap={cap}."
            )
        if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
            raise ValueError(f"warmup must be an integer >= 0; got {warmup!r}.")
        from torchrl.modules import MLP

        self.network = MLP(in_features=observation_dim, out_features=1, num_cells=list(hidden))
        last = self.network[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(math.log(initial_value))
        self.cap, self.floor, self.warmup = float(cap), float(floor), warmup
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))

    def forward(self, observation: Tensor) -> Tensor:
        """kappa(s) ``[*batch]`` for observations ``[*batch, observation_dim]``."""
        return self.network(observation).squeeze(-1).exp().clamp(self.floor, self.cap)

    def loss(self, risk: Tensor, threshold: float, observation: Tensor) -> Tensor:
        """``mean_s f(s) (d - Risk(s))`` (see the class docstring), the risk detached, no step beyond a bound; zero
        (with no gradient step) during the warm-up."""
        if self.training:
            self.steps += 1
        active = (self.steps > self.warmup).to(risk.dtype)
        log_kappa = self.network(observation).squeeze(-1)
        slack = threshold - risk.detach()
        beyond = ((log_kappa.detach() >= math.log(self.cap)) & (slack < 0)) | (
            (log_kappa.detach() <= math.log(self.floor)) & (slack > 0)
        )
        log_kappa = torch.where(beyond, log_kappa.detach(), log_kappa)
        return active * (log_kappa * slack).mean()

    def extra_repr(self) -> str:
        return f"cap={self.cap}, floor={self.floor}, warmup={self.warmup}"
