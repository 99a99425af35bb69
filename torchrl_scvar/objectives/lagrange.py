"""The dual weight (Lagrange multiplier) kappa >= 0 of a risk constraint ``Risk <= d``."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_scvar._validation import check_choice, check_nonnegative_number, check_positive_int

__all__ = ["MEASURED_SIGNALS", "RISK_SIGNALS", "LagrangeMultiplier", "MeasuredMultiplier", "StatewiseLagrange"]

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


MEASURED_SIGNALS = ("episode_cost", "pid", "episode_risk", "pid_risk")
"""The measured signals of :class:`MeasuredMultiplier` (a SAC-family preset's ``dual_signal`` besides
``"critic"``, its cost critic on replay pairs: the paper's Eq. 22)."""

RISK_SIGNALS = ("episode_risk", "pid_risk")
"""The measured signals that read the preset's risk level on the window of episode costs."""

_PID_SIGNALS = ("pid", "pid_risk")


class MeasuredMultiplier(nn.Module):
    """A multiplier lambda >= 0 driven by what the training episodes measured, as OmniSafe, FSRL and SafePO drive
    theirs, instead of by a cost critic read on replay pairs.

    It keeps the undiscounted costs of the last ``window`` finished training episodes (:meth:`record`; buffers, so
    the window is part of every checkpoint), and by ``signal``:

    - ``"episode_cost"`` (OmniSafe's SAC-Lag): J_C = the window's mean; lambda is a parameter that the loss's
      optimizer steps on :meth:`loss` ``= -lambda (J_C - D)`` (Adam in the recipes), clamped at >= 0 before each
      use;
    - ``"episode_risk"`` (ours): the same step on ``risk(window) - D``, with the preset's risk measure read on the
      measured costs (the empirical CVaR_alpha of the window for a CVaR-type preset: the mean of its
      ceil(alpha N) largest costs), so that a rare catastrophe that the window's mean hides still raises lambda;
    - ``"pid"`` (Stooke, Achiam and Abbeel 2020, in OmniSafe's form): at each record with finished episodes,
      ``delta = J_C - D``, ``I <- max(0, I + k_i delta)``, ``P <- EMA(delta)``, ``D_term <- max(0, EMA(J_C) -
      EMA(J_C) d_delay records ago)``, ``lambda = max(0, k_p P + I + k_d D_term)``; :meth:`loss` is zero.
    - ``"pid_risk"`` (ours): the ``"pid"`` step on ``risk(window)`` in place of J_C. On long episodes the window
      turns over slowly (10 episodes of 1000 steps: 10k frames), and ``"episode_risk"``'s Adam step, about its
      learning rate per update whatever the error, keeps integrating a stale excess for all of that time; the
      PID step moves once per record, in proportion to the error, and its P and D terms answer before the
      integral winds up.

    lambda does not move before ``warmup_frames`` frames or while the window is empty (the diagnostics say how many
    episodes it holds).

    Args:
        signal: ``"episode_cost"``, ``"episode_risk"``, ``"pid"`` or ``"pid_risk"``.
        cost_limit: D, the episodic cost limit, >= 0.
        window: N, the episodes the signal is read over (OmniSafe: 10), >= 1.
        warmup_frames: frames before lambda moves (OmniSafe's is ~200k), >= 0.
        initial_value: lambda at the start, >= 0 (OmniSafe: 0.001).
        risk_level: alpha in (0, 1] of the empirical CVaR of ``"episode_risk"`` and ``"pid_risk"`` (required by
            them, refused by the others).
        pid_gains: ``(k_p, k_i, k_d)``; ema: the EMAs' weight of the past; d_delay: records between the D term's
            two EMAs.
    """

    def __init__(
        self,
        signal: str,
        cost_limit: float,
        *,
        window: int = 10,
        warmup_frames: int = 0,
        initial_value: float = 0.001,
        risk_level: float | None = None,
        pid_gains: tuple[float, float, float] = (0.1, 0.01, 0.01),
        ema: float = 0.95,
        d_delay: int = 10,
    ) -> None:
        super().__init__()
        check_choice(signal, "dual_signal", MEASURED_SIGNALS)
        check_positive_int(window, "dual_window")
        check_positive_int(warmup_frames, "dual_warmup_frames", minimum=0)
        cost_limit = check_nonnegative_number(cost_limit, "cost_limit")
        initial_value = check_nonnegative_number(initial_value, "initial_value")
        if (risk_level is None) == (signal in RISK_SIGNALS):
            raise ValueError(
                f"risk_level is given exactly for the signals {list(RISK_SIGNALS)}; got risk_level={risk_level} "
                f"with signal={signal!r}."
            )
        if risk_level is not None and not 0 < risk_level <= 1:
            raise ValueError(f"risk_level must lie in (0, 1]; got {risk_level}.")
        self.signal, self.cost_limit, self.warmup_frames = signal, cost_limit, warmup_frames
        self.risk_level, self.pid_gains, self.ema, self.d_delay = risk_level, tuple(pid_gains), ema, d_delay
        self.register_buffer("costs", torch.full((window,), math.nan))
        self.register_buffer("frames", torch.zeros((), dtype=torch.long))
        if signal in _PID_SIGNALS:
            self.register_buffer("value", torch.tensor(float(initial_value)))
            self.register_buffer("integral", torch.zeros(()))
            self.register_buffer("proportional", torch.zeros(()))
            self.register_buffer("cost_ema", torch.zeros(()))
            self.register_buffer("cost_ema_history", torch.full((d_delay,), math.nan))
        else:
            self.raw = nn.Parameter(torch.tensor(float(initial_value)))

    @property
    def episodes(self) -> int:
        """How many episodes the window holds (up to its size)."""
        return int(self.costs.isfinite().sum())

    @property
    def active(self) -> bool:
        return self.episodes > 0 and int(self.frames) >= self.warmup_frames

    def measured_cost(self) -> Tensor:
        """J_C, the window's mean episode cost (NaN while it is empty)."""
        seen = self.costs[self.costs.isfinite()]
        return seen.mean() if seen.numel() else torch.tensor(math.nan)

    def measured_risk(self) -> Tensor:
        """The window's risk, what lambda holds to D: its empirical CVaR at ``risk_level`` (its mean without one;
        NaN while empty)."""
        seen = self.costs[self.costs.isfinite()]
        if not seen.numel() or self.risk_level is None:
            return self.measured_cost()
        tail = max(1, math.ceil(self.risk_level * seen.numel()))
        return seen.topk(tail).values.mean()

    @torch.no_grad()
    def record(self, episode_costs: Tensor, frames: int) -> None:
        """Add the costs of the training episodes that just finished ``[n]`` (oldest leave the window) and the run's
        frame count; a PID multiplier takes its step here."""
        self.frames.fill_(frames)
        episode_costs = episode_costs.detach().reshape(-1).to(self.costs)
        if not episode_costs.numel():
            return
        self.costs.copy_(torch.cat([self.costs, episode_costs])[-self.costs.numel() :])
        if self.signal in _PID_SIGNALS and self.active:
            self._pid_step(self.measured_risk())

    def _pid_step(self, cost: Tensor) -> None:
        k_p, k_i, k_d = self.pid_gains
        delta = cost - self.cost_limit
        self.integral.copy_((self.integral + k_i * delta).clamp_min(0))
        self.proportional.mul_(self.ema).add_((1 - self.ema) * delta)
        self.cost_ema.mul_(self.ema).add_((1 - self.ema) * cost)
        delayed = self.cost_ema_history[0]
        derivative = (self.cost_ema - delayed).clamp_min(0) if delayed.isfinite() else torch.zeros(())
        self.cost_ema_history.copy_(torch.cat([self.cost_ema_history[1:], self.cost_ema.reshape(1)]))
        self.value.copy_((k_p * self.proportional + self.integral + k_d * derivative).clamp_min(0))

    def forward(self) -> Tensor:
        """lambda, a scalar tensor."""
        if self.signal in _PID_SIGNALS:
            return self.value
        with torch.no_grad():
            self.raw.clamp_(min=0)  # OmniSafe clamps after each step; here before the next use
        return self.raw

    def loss(self) -> Tensor:
        """``-lambda (risk(window) - D)``, the measured signal detached; zero (no step) while inactive, and for
        the PID signals."""
        if self.signal in _PID_SIGNALS or not self.active:
            return self() * 0.0
        return -self() * (self.measured_risk() - self.cost_limit)

    def extra_repr(self) -> str:
        return f"signal={self.signal!r}, cost_limit={self.cost_limit:g}, window={self.costs.numel()}"
