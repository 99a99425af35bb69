"""A CMDP whose risk is spread over every step and whose cost return has a rare large mode.

One recurring state. Each step the agent picks a speed ``u = (1 + a) / 2`` in [0, 1] with its action ``a`` in
[-1, 1], earns reward ``u``, and crashes with probability ``q = p u``: the crash costs ``C`` and ends the episode.
Episodes are truncated (not terminated) after T steps, so a critic bootstraps through the time limit and learns the
infinite-horizon law. Under a constant speed u the discounted cost return from any step is ``G = gamma^j C`` with
probability ``(1 - q)^j q`` (a crash j steps later), else 0; with ``x = gamma (1 - q)``:

- expectation: ``E[G] = C q / (1 - x)``;
- second moment: ``E[G^2] = C^2 q / (1 - gamma^2 (1 - q))``, so a Gaussian fit gives ``CVaR_alpha = E[G] +
  sqrt(E[G^2] - E[G]^2) phi(Phi^-1(1 - alpha)) / alpha``;
- true CVaR (the atoms ``C gamma^j`` in decreasing order fill the tail of mass alpha): with
  ``m = floor(log(1 - alpha) / log(1 - q))`` whole atoms in the tail, ``CVaR_alpha = (C q (1 - x^m) / (1 - x) +
  (alpha - 1 + (1 - q)^m) C gamma^m) / alpha``;
- SCVaR of a critic that resolves the crash atom: at least ``C`` for every q > 0 (the atom's own CVaR is C).

With the defaults (p = 0.02, C = 5, D = 4.5, T = 100, gamma = 0.99, so d = 2.853 by Eq. 19) and alpha = 0.1, the toy
demo's level, the largest constant speed that meets ``Risk <= d`` is, by constraint (:func:`optimal_speed`; tested
by Monte-Carlo, and docs/envs.md quotes it):

=================== =====================
constraint           best constant speed
=================== =====================
expectation          0.656
Gaussian CVaR_0.1    0.086
true CVaR_0.1        0.041
SCVaR_0.1            0 (C = 5 > d)
=================== =====================

The reward is the speed, so every constrained optimum sits on its constraint's boundary: the four risk models
disagree by a factor of 16 on how fast to go, and SCVaR, a no-catastrophe constraint, forbids moving at all.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import brentq
from scipy.stats import norm
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded

from torchrl_scvar.envs.risk_toy import TensorToyEnv

__all__ = ["RISKS", "SpreadRiskToyEnv", "cost_return_risk", "optimal_speed", "slowest_policy_at_entropy"]

RISKS = ("expectation", "gaussian_cvar", "cvar", "scvar")


def cost_return_risk(
    speed: float,
    risk: str,
    *,
    alpha: float = 0.1,
    crash_probability: float = 0.02,
    crash_cost: float = 5.0,
    gamma: float = 0.99,
) -> float:
    """The risk of the discounted cost return under a constant ``speed`` (see the module docstring)."""
    q, cost = crash_probability * speed, crash_cost
    if q <= 0:
        return 0.0
    x = gamma * (1 - q)
    mean = cost * q / (1 - x)
    if risk == "expectation":
        return mean
    if risk == "gaussian_cvar":
        second = cost**2 * q / (1 - gamma**2 * (1 - q))
        return mean + math.sqrt(max(second - mean**2, 0.0)) * norm.pdf(norm.ppf(1 - alpha)) / alpha
    if risk == "cvar":
        whole = math.floor(math.log(1 - alpha) / math.log(1 - q)) if q < 1 else 0
        return (cost * q * (1 - x**whole) / (1 - x) + (alpha - 1 + (1 - q) ** whole) * cost * gamma**whole) / alpha
    if risk == "scvar":
        return cost
    raise ValueError(f"risk must be one of {RISKS}; got {risk!r}.")


def optimal_speed(risk: str, threshold: float, **kwargs) -> float:
    """The largest constant speed whose risk is at most ``threshold`` (the constrained optimum: the reward is the
    speed); 0 if even the slowest positive speed violates it."""

    def slack(speed):
        return cost_return_risk(speed, risk, **kwargs) - threshold

    if slack(1.0) <= 0:
        return 1.0
    if slack(1e-9) > 0:
        return 0.0
    return brentq(slack, 1e-9, 1.0, xtol=1e-9)


def slowest_policy_at_entropy(target_entropy: float) -> tuple[float, float, float]:
    """The tanh-Gaussian policy ``a = tanh(u), u ~ N(mu, sigma^2)`` of entropy ``target_entropy`` (SAC's target,
    TorchRL's "auto" is -1 here) whose mean speed ``E[(1 + a) / 2]`` is smallest: the least risky policy a SAC
    agent can hold on this toy, however large its multiplier, since its temperature keeps the entropy at the target.

    Returns:
        ``(mu, sigma, deterministic_speed)``, the last the speed ``(1 + tanh(mu)) / 2`` that an evaluation of the
        deterministic policy plays.
    """
    nodes, weights = np.polynomial.hermite_e.hermegauss(96)
    weights = weights / weights.sum()

    def entropy(mu, sigma):
        # H(tanh(u)) = H(u) + E[log(1 - tanh(u)^2)], the latter as 2 (log 2 - u - softplus(-2u)), stable for large |u|.
        u = mu + np.multiply.outer(sigma, nodes)
        jacobian = (2 * (math.log(2) - u - np.logaddexp(0, -2 * u))) @ weights
        return 0.5 * np.log(2 * math.pi * math.e * np.square(sigma)) + jacobian

    best = None
    sigmas = np.geomspace(1e-3, 10.0, 241)
    for mu in np.linspace(-4.0, 0.0, 201):
        gaps = entropy(mu, sigmas) - target_entropy
        for i in np.flatnonzero(np.sign(gaps[:-1]) != np.sign(gaps[1:])):
            sigma = brentq(
                lambda x, mu=mu: float(entropy(mu, x)) - target_entropy, sigmas[i], sigmas[i + 1], xtol=1e-10
            )
            speed = float(((1 + np.tanh(mu + sigma * nodes)) / 2) @ weights)
            if best is None or speed < best[0]:
                best = (speed, float(mu), float(sigma))
    if best is None:
        raise ValueError(f"no tanh-Gaussian policy has entropy {target_entropy}.")
    _, mu, sigma = best
    return mu, sigma, (1 + math.tanh(mu)) / 2


class SpreadRiskToyEnv(TensorToyEnv):
    """The spread-risk CMDP, batched: ``num_envs`` copies step in one tensor op. Observation: a constant
    ``[*batch, 1]`` (one state). Action ``[*batch, 1]`` in [-1, 1]. Cost at ``"cost"``, float32 ``[*batch, 1]``."""

    def __init__(
        self,
        num_envs: int = 1,
        *,
        crash_probability: float = 0.02,
        crash_cost: float = 5.0,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if not 0 <= crash_probability <= 1:
            raise ValueError(f"crash_probability must lie in [0, 1]; got {crash_probability}.")
        if not crash_cost >= 0:
            raise ValueError(f"crash_cost must be >= 0; got {crash_cost}.")
        super().__init__(num_envs, device)
        self.crash_probability, self.crash_cost = crash_probability, crash_cost
        batch = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, (*batch, 1), dtype=torch.float32, device=self.device),
            cost=Unbounded((*batch, 1), dtype=torch.float32, device=self.device),
            shape=batch,
        )
        self._finish_init(seed)

    def _observe(self, cost: torch.Tensor) -> TensorDict:
        observation = torch.ones(*self.batch_size, 1, device=self.device)
        return TensorDict({"observation": observation, "cost": cost}, self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._reset_observation()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        speed = (1 + tensordict.get("action").clamp(-1, 1)) / 2
        draw = torch.rand(*self.batch_size, 1, generator=self._generator, device=self.device)
        crash = draw < self.crash_probability * speed
        out = self._observe(torch.where(crash, self.crash_cost, 0.0).to(torch.float32))
        out.update({"reward": speed.to(torch.float32), "done": crash.clone(), "terminated": crash})
        return out
