"""The dual weight (Lagrange multiplier) kappa >= 0 of a risk constraint ``Risk <= d``."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_scvar._validation import check_choice

__all__ = ["LagrangeMultiplier"]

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
