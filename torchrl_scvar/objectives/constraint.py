"""The risk constraint ``Risk(s, a) <= d``.

- :func:`discounted_threshold`: the per-step budget d of a cost limit D over a horizon T (Eq. 19).
- :class:`CostConstraint`: the math of the constraint, a plain ``nn.Module`` with no networks: the cost-critic kind
  (how to read and train a cost distribution), the risk measure, the dual weight, d and the cost discount. A loss
  hosts it through :class:`~torchrl_scvar.objectives.host.ConstraintHost`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_scvar._validation import (
    check_choice,
    check_nonnegative_number,
    check_positive_int,
    check_probability,
)
from torchrl_scvar.mixture import DEAD_WEIGHT
from torchrl_scvar.objectives.cost_critics import CostCritic, GMMCostCritic
from torchrl_scvar.objectives.lagrange import LagrangeMultiplier, MeasuredMultiplier, StatewiseLagrange
from torchrl_scvar.risk import RiskMeasure, gaussian_cvar

__all__ = ["DUALS", "STATEWISE_THRESHOLDS", "CostConstraint", "discounted_threshold"]

DUALS = ("batch", "statewise", "initial")
STATEWISE_THRESHOLDS = ("per_step", "cost_limit")
"""What a state-wise kappa(s) holds Risk(s, a) to: the per-step threshold d (Eq. 19) or the episodic limit D."""


def discounted_threshold(cost_limit: float, gamma: float, horizon: int) -> float:
    """Per-step threshold of Eq. 19: ``d = D (1 - gamma^T) / ((1 - gamma) T)`` (``D / T`` when gamma = 1).

    With gamma 0.99: D = 10, T = 1000 gives 1.0; D = 25, T = 1000 gives 2.5; D = 25, T = 500 gives 4.967.
    """
    cost_limit = check_nonnegative_number(cost_limit, "cost_limit")
    check_probability(gamma, "gamma")
    check_positive_int(horizon, "horizon")
    if gamma == 1:
        return cost_limit / horizon
    return cost_limit * (1 - gamma**horizon) / ((1 - gamma) * horizon)


class CostConstraint(nn.Module):
    """The constraint ``Risk(s, a) <= d``: a cost-critic kind, a risk measure, a dual weight, d and gamma.

    It holds no network: the loss that hosts it (:class:`ConstraintHost`) owns the cost critic's parameters and
    their target copy. The actor's penalty is ``coefficient * Risk(s, pi(s))`` with ``coefficient = kappa +
    augmented_scale * mean(Risk(s, a) - d)``, detached: plain kappa for GMM-SSAC and SAC-Lag, WC-SAC's ``beta -
    damp`` with ``augmented_scale = damp_scale``, and CAL's augmented-Lagrangian coefficient with
    ``nonnegative_coefficient=True`` (``max(0, lambda + c * mean(UCB - d))``). The dual weight learns from
    ``kappa * mean(d - Risk(s, a))`` on the batch's own actions (Eq. 22).

    Args:
        cost_critic: a cost-critic kind wrapping its network (the host converts the network to functional form).
        risk: the risk measure, e.g. :class:`~torchrl_scvar.SCVaR`.
        threshold: the per-step threshold d >= 0 (Eq. 19, :func:`discounted_threshold`).

    Keyword Args:
        lagrange: the dual weight (default :class:`LagrangeMultiplier` with its defaults; a
            :class:`StatewiseLagrange` for ``dual="statewise"``).
        dual: what the dual weight learns from: ``"batch"`` (Eq. 22, the paper: one kappa on the mean risk of the
            batch's own actions), ``"statewise"`` (a kappa(s) per state on Risk(s, pi(s)), the current policy's
            action; Eq. 18's "for all t") or ``"initial"`` (one kappa on Risk(s0, pi(s0)) at the batch's initial
            states, ``is_init``: the standard CMDP constraint). The augmented term applies to ``"batch"`` only.
        gamma: the cost discount in (0, 1].
        augmented_scale: >= 0, see above.
        nonnegative_coefficient: clamp the actor's coefficient at 0.
        adaptive_risk_level: read a per-sample tail level alpha(s) from ``risk_level`` (written by the actor).
        measured: a :class:`~torchrl_scvar.objectives.lagrange.MeasuredMultiplier`: the multiplier is driven by the
            measured cost of recent training episodes (fed by :meth:`ConstraintHost.observe_episodes`), not by the
            critic. With one kappa it replaces the critic-driven one. With ``dual="statewise"`` the two are the
            multipliers of two constraints, the measured episode risk under D and the critic's Risk(s, a) <= d state
            by state: the actor's coefficient at s is ``lambda + kappa(s)``. lambda sets the level every state
            carries; kappa(s), learning from the critic as before, adds where the critic sees no feasible action.
        normalize_actor: divide the actor's loss by ``1 + coefficient`` (OmniSafe, FSRL and SafePO do, so that a
            large multiplier does not blow up the actor's step).
        measured_risk: with a measured multiplier beside kappa(s) (``dual="statewise"``), the measure whose
            gradient lambda's share of the penalty follows: the actor's penalty is then ``lambda *
            measured_risk(s, pi(s)) + kappa(s) * Risk(s, pi(s))`` (:meth:`actor_penalty`). None: both shares
            follow ``risk``. The two constraints ask different things of the critic: kappa(s) holds the critic's
            own Risk(s, a) <= d, so its share follows the critic's reading against d; lambda holds the measured
            episodes under D, whose gradient in the action is that of the critic's expected cost-to-go, and it must
            not vanish where the critic reads below d (a cost critic that under-reads the realized cost, as the
            TD critics do here, reads below d where the episodes exceed D).
    """

    def __init__(
        self,
        cost_critic: CostCritic,
        risk: RiskMeasure,
        threshold: float,
        *,
        lagrange: LagrangeMultiplier | StatewiseLagrange | None = None,
        dual: str = "batch",
        gamma: float = 0.99,
        augmented_scale: float = 0.0,
        nonnegative_coefficient: bool = False,
        adaptive_risk_level: bool = False,
        measured: MeasuredMultiplier | None = None,
        normalize_actor: bool = False,
        measured_risk: RiskMeasure | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(cost_critic, CostCritic):
            raise ValueError(f"cost_critic must be a CostCritic; got {type(cost_critic).__name__}.")
        if not isinstance(risk, RiskMeasure):
            raise ValueError(f"risk must be a RiskMeasure; got {type(risk).__name__}.")
        threshold = check_nonnegative_number(threshold, "threshold (the per-step threshold d)")
        check_probability(gamma, "gamma")
        if not augmented_scale >= 0:
            raise ValueError(f"augmented_scale must be >= 0; got {augmented_scale}.")
        if adaptive_risk_level and not risk.uses_alpha:
            raise ValueError(
                f"adaptive_risk_level needs a risk measure with a tail level; {type(risk).__name__} has none."
            )
        self.cost_critic = cost_critic
        self.risk = risk
        check_choice(dual, "dual", DUALS)
        self.lagrange = lagrange if lagrange is not None else LagrangeMultiplier()
        if (dual == "statewise") != isinstance(self.lagrange, StatewiseLagrange):
            raise ValueError(
                f"dual={dual!r} needs a {'StatewiseLagrange' if dual == 'statewise' else 'LagrangeMultiplier'}."
            )
        self.dual = dual
        self.threshold, self.gamma = float(threshold), float(gamma)
        self.augmented_scale, self.nonnegative_coefficient = float(augmented_scale), nonnegative_coefficient
        self.adaptive_risk_level = adaptive_risk_level
        if measured is not None and not isinstance(measured, MeasuredMultiplier):
            raise ValueError(f"measured must be a MeasuredMultiplier; got {type(measured).__name__}.")
        self.measured, self.normalize_actor = measured, bool(normalize_actor)
        if measured_risk is not None:
            if not isinstance(measured_risk, RiskMeasure):
                raise ValueError(f"measured_risk must be a RiskMeasure; got {type(measured_risk).__name__}.")
            if measured is None or dual != "statewise":
                raise ValueError(
                    "measured_risk steers a measured lambda's share of the penalty beside kappa(s): it needs "
                    f"measured and dual='statewise' (got measured={type(measured).__name__}, dual={dual!r})."
                )
        self.measured_risk = measured_risk

    @property
    def out_keys(self) -> list[str]:
        """The entries :meth:`ConstraintHost.constraint_terms` writes."""
        return ["loss_cost_critic", "loss_lagrange"]

    @property
    def diagnostic_keys(self) -> list[str]:
        """The entries :meth:`diagnostics` writes (:meth:`ConstraintHost.diagnostics`)."""
        keys = ["risk", "kappa"]
        if self.measured is not None:
            keys += ["measured_cost", "measured_risk", "measured_episodes", "lambda"]
        keys += ["kappa_max", "infeasible_states"] if self.dual == "statewise" else []
        if isinstance(self.cost_critic, GMMCostCritic):
            keys += ["cost_weight_mean", "risk_argmax_share", "dead_components", "dead_cvar_max"]
            keys += ["risk_argmax_dead"]
        return keys + (["risk_level"] if self.adaptive_risk_level else [])

    def dual_parameters(self) -> list[nn.Parameter]:
        """The parameters of the dual weight(s) that the loss's optimizer steps."""
        if self.measured is None:
            return list(self.lagrange.parameters())
        # With one kappa the measured multiplier replaces it; kappa(s) still learns where it decides the states.
        statewise = list(self.lagrange.parameters()) if self.dual == "statewise" else []
        return statewise + list(self.measured.parameters())

    def kappa(self, observation: Tensor | None = None) -> Tensor:
        """The dual weight: a scalar (a measured multiplier's lambda where it replaces kappa), or kappa(s)
        ``[*batch]`` at ``observation`` for ``dual="statewise"``."""
        if self.dual == "statewise":
            return self.lagrange(observation)
        return self.lagrange() if self.measured is None else self.measured()

    def actor_risk_weight(self, risk_data: Tensor, observation: Tensor | None = None) -> Tensor:
        """The detached weight of ``Risk(s, pi(s))`` in the actor's loss (see the class docstring): a scalar, or one
        per state ``[*batch]`` for ``dual="statewise"``."""
        with torch.no_grad():
            if self.measured is not None:
                if self.dual != "statewise":
                    return self.measured().detach().clone()
                # Two constraints, two multipliers: lambda on the measured episode risk, kappa(s) on the critic's.
                return self.measured() + self.kappa(observation)
            coefficient = self.kappa(observation)
            if self.dual == "batch":
                coefficient = coefficient + self.augmented_scale * (risk_data.mean() - self.threshold)
            return coefficient.clamp_min(0) if self.nonnegative_coefficient else coefficient

    def actor_penalty(
        self,
        mixture: tuple[Tensor, Tensor, Tensor],
        risk_data: Tensor,
        observation: Tensor | None = None,
        risk_level: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The actor's penalty at the cost distribution of its own actions, ``mixture`` ``(loc, scale, weight)``
        ``[*batch, K]`` (with gradient to the action): ``(penalty, coefficient, risk_policy)``, the penalty
        ``coefficient * Risk(s, pi(s))`` ``[*batch]`` (``lambda * measured_risk + kappa(s) * Risk`` with a
        ``measured_risk``), the detached coefficient that divides the loss where ``normalize_actor`` asks
        (:meth:`actor_risk_weight`), and ``Risk(s, pi(s))`` ``[*batch]`` itself, which a state-wise dual learns
        from. ``risk_data``: the risk of the batch's own actions, detached."""
        risk_policy = self.risk(*mixture, alpha=risk_level)
        if self.measured_risk is None:
            coefficient = self.actor_risk_weight(risk_data, observation)
            return coefficient * risk_policy, coefficient, risk_policy
        with torch.no_grad():
            measured, kappa = self.measured().detach().clone(), self.kappa(observation)
        level = risk_level if self.measured_risk.uses_alpha else None
        penalty = measured * self.measured_risk(*mixture, alpha=level) + kappa * risk_policy
        return penalty, measured + kappa, risk_policy

    def normalized_actor_loss(self, actor_loss: Tensor, coefficient: Tensor) -> Tensor:
        """The penalised actor's loss divided by ``1 + coefficient`` where ``normalize_actor`` asks, else as it is;
        per sample ``[*batch]``, or already reduced (then ``coefficient`` is the batch's mean)."""
        return actor_loss / (1 + coefficient) if self.normalize_actor else actor_loss

    def dual_loss(self, risk: Tensor, threshold: float, observation: Tensor | None = None) -> Tensor:
        """The dual weight's loss on ``risk`` (possibly empty: then 0, no gradient to the weight); with a measured
        multiplier its own loss (:meth:`MeasuredMultiplier.loss`), plus kappa(s)'s where the dual is state-wise."""
        if self.measured is not None and self.dual != "statewise":
            return self.measured.loss()
        measured = 0.0 if self.measured is None else self.measured.loss()
        if self.dual == "statewise":
            return self.lagrange.loss(risk, threshold, observation) + measured
        return self.lagrange.loss(risk, threshold) if risk.numel() else self.lagrange() * 0.0

    def diagnostics(
        self,
        mixture: tuple[Tensor, Tensor, Tensor],
        risk: Tensor,
        risk_level: Tensor | None = None,
        kappa: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """What to log, from the batch's mixture and risk: mean risk, kappa, and for GMM critics the mean weights,
        the share of pairs whose largest CVaR is each component's (SCVaR's arg-max), the mean number of dead components
        (weight below :data:`DEAD_WEIGHT`) per state-action pair, the largest CVaR among them (0 if none) and the
        fraction of pairs whose SCVaR arg-max is a dead component. ``kappa``: the dual weight used (kappa(s) of the
        batch's states for ``dual="statewise"``: its mean, its largest, and the share of states at the cap, whose
        constraint looks infeasible, are logged)."""
        kappa = self.kappa() if kappa is None else kappa
        out = {"risk": risk.detach().mean(), "kappa": kappa.detach().mean()}
        if self.measured is not None:
            # Beside the critic's risk, what the episodes measured: J_C, the window's risk and how many it holds.
            out["measured_cost"] = self.measured.measured_cost()
            out["measured_risk"] = self.measured.measured_risk()
            out["measured_episodes"] = torch.tensor(float(self.measured.episodes))
            out["lambda"] = self.measured().detach().clone()
        if self.dual == "statewise":
            # A state whose kappa(s) sits at the cap looks infeasible: no action there meets Risk <= d.
            out["kappa_max"] = kappa.detach().max()
            out["infeasible_states"] = (kappa.detach() >= self.lagrange.cap * (1 - 1e-6)).float().mean()
        if isinstance(self.cost_critic, GMMCostCritic):
            with torch.no_grad():
                loc, scale, weight = mixture
                # A per-sample level [*batch] or [*batch, 1] broadcasts over the components [*batch, K].
                level = getattr(self.risk, "alpha", None) or 1.0
                if risk_level is not None:
                    level = risk_level if risk_level.shape == (*loc.shape[:-1], 1) else risk_level.unsqueeze(-1)
                cvar = gaussian_cvar(loc, scale, level)
                worst = cvar.argmax(-1, keepdim=True)
                dead = weight < DEAD_WEIGHT
                out["cost_weight_mean"] = weight.reshape(-1, weight.shape[-1]).mean(0)
                argmax_share = torch.nn.functional.one_hot(worst.flatten(), loc.shape[-1]).float().mean(0)
                out["risk_argmax_share"] = argmax_share
                out["dead_components"] = dead.float().sum(-1).mean()
                dead_cvar = torch.where(dead, cvar, torch.full_like(cvar, -math.inf)).amax()
                out["dead_cvar_max"] = torch.where(dead_cvar.isfinite(), dead_cvar, torch.zeros_like(dead_cvar))
                out["risk_argmax_dead"] = dead.gather(-1, worst).float().mean()
        if risk_level is not None:
            out["risk_level"] = risk_level.detach().mean()
        return out

    def extra_repr(self) -> str:
        return f"cost_critic={type(self.cost_critic).__name__}, threshold={self.threshold:.4g}, gamma={self.gamma}"
