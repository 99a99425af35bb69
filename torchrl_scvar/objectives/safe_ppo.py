"""PPO with a risk constraint: GMM-SPPO (paper E.7: "PPO + GMM safety critic + SCVaR constraint; no change to PPO's
clipped objective") and the PPO baselines on one code path.

What is constrained. The safety critic predicts the cost-return distribution of each *state*, ``G_c(s)``. The
risk value ``V_c(s) = Risk(G_c(s))`` (SCVaR for GMM-SPPO, the mean for PPO-Lag, the Gaussian CVaR for CVaR-PPO)
serves as the value of a GAE over the per-step cost, giving a cost advantage ``A_c``. The policy maximises PPO's
clipped surrogate of ``(A_r - kappa A_c) / (1 + kappa)`` (the Lagrangian advantage, rescaled as in OmniSafe so its
size does not grow with kappa), and kappa >= 0 learns from ``kappa * (d - risk)``, where ``risk`` is, by
``dual_signal``:

- ``"states"`` (default): the mean risk of the batch's states, the per-step formulation Risk(s) <= d of the SAC
  variants (Eq. 18-19); with a constraint whose ``dual="statewise"``, a multiplier kappa(s) per state instead
  (trained on ``kappa(s) (d - Risk(s))`` state by state, and weighing each sample's cost advantage with its own
  kappa(s), as the SAC family's state-wise dual);
- ``"initial"``: the mean risk of the batch's first states (``is_init``), a constraint on the start-state
  distribution only;
- ``"episode_cost"``: the mean undiscounted cost of the episodes that end in the batch against D (OmniSafe's
  PPO-Lag; it ignores the critic's risk).

How the cost critic is fitted. As PPO fits its value network to targets computed once per collected batch
(``value_target``), :meth:`SafePPOLoss.compute_advantages` computes the cost critic's regression targets once per
batch, from the critic and its target copy as they stand then: for GMM-SPPO the Bellman-EM mixture (the target
critic's mixture at s', Bellman-mapped, blended with the current one at s, one EM step from the current one), for
PPO-Lag the TD(0) value, for CVaR-PPO WC-SAC's mean and variance targets. The epochs then regress on them
minibatch by minibatch, in either regression mode of the GMM critic. This costs one Bellman-EM pass per batch
instead of one per minibatch (docs/benchmarks.md, "Per-update cost of GMM-SPPO").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import generalized_advantage_estimate

from torchrl_scvar._validation import check_choice, validation
from torchrl_scvar.objectives.constraint import CostConstraint
from torchrl_scvar.objectives.host import ConstraintHost

__all__ = ["DUAL_SIGNALS", "SafePPOLoss"]

DUAL_SIGNALS = ("states", "initial", "episode_cost")


class SafePPOLoss(ConstraintHost, ClipPPOLoss):
    """TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` on the penalised advantage of a :class:`CostConstraint`
    over states (see the module docstring). Without a constraint it is exactly ``ClipPPOLoss``.

    Call :meth:`compute_advantages` on each collected batch ``[*batch, time]`` before the epochs: it writes the
    reward advantage (the loss's value estimator, GAE) and the cost advantage.

    Args:
        actor_network, critic_network: as for ``ClipPPOLoss`` (the actor's collector must record log-probabilities).
        constraint: a cost critic over states (``in_keys=["observation"]``), a risk measure and a dual weight.

    Keyword Args:
        dual_signal: ``"states"``, ``"initial"`` or ``"episode_cost"``.
        cost_limit: D, for ``dual_signal="episode_cost"``.
        gae_lambda: lambda of the cost GAE.
        **kwargs: ``ClipPPOLoss`` keyword arguments.
    """

    @dataclass
    class _AcceptedKeys(ClipPPOLoss._AcceptedKeys):
        """``ClipPPOLoss``'s keys, and ``cost`` (the per-step cost, read under ``"next"``), ``cost_advantage`` and
        ``cost_target`` (written by :meth:`compute_advantages`), ``is_init`` (first steps), ``episode_cost`` (read
        under ``"next"``) and ``risk_level`` (unused: PPO's risk level is the measure's own)."""

        cost: NestedKey = "cost"
        risk_level: NestedKey = "risk_level"
        observation: NestedKey = "observation"
        cost_advantage: NestedKey = "cost_advantage"
        cost_target: NestedKey = "cost_target"
        is_init: NestedKey = "is_init"
        episode_cost: NestedKey = "episode_cost"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        constraint: CostConstraint | None = None,
        *,
        dual_signal: str = "states",
        cost_limit: float | None = None,
        gae_lambda: float = 0.95,
        **kwargs,
    ) -> None:
        check_choice(dual_signal, "dual_signal", DUAL_SIGNALS)
        if dual_signal == "episode_cost" and cost_limit is None:
            raise ValueError("dual_signal='episode_cost' needs the episodic cost_limit D.")
        super().__init__(actor_network, critic_network, **kwargs)
        self.dual_signal, self.cost_limit, self.gae_lambda = dual_signal, cost_limit, gae_lambda
        self._register_constraint(constraint)
        if constraint is not None and constraint.dual not in ("batch", "statewise"):
            raise ValueError(
                f"SafePPOLoss's dual is chosen with dual_signal ({DUAL_SIGNALS}) for one kappa, or is 'statewise'; "
                f"the constraint's dual must be 'batch' or 'statewise', not {constraint.dual!r}."
            )
        if constraint is not None and constraint.dual == "statewise" and dual_signal != "states":
            raise ValueError(
                f"a state-wise dual learns kappa(s) from the risk of each state: it needs dual_signal='states', "
                f"not {dual_signal!r}."
            )
        if constraint is not None and self.tensor_keys.action in self.cost_critic_network.in_keys:
            raise ValueError("SafePPOLoss's cost critic is over states: build it with in_keys=['observation'].")

    @torch.no_grad()
    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``advantage`` and ``value_target`` (PPO's GAE) and, with a constraint, ``cost_advantage`` (GAE over
        the cost with the risk value) and ``cost_target`` (the cost critic's regression target) into ``tensordict``
        ``[*batch, time]``; returns it."""
        self.value_estimator(
            tensordict,
            params=self._cached_critic_network_params_detached,
            target_params=self.target_critic_network_params,
        )
        if self.constraint is None:
            return tensordict
        constraint = self.constraint
        self._check_input_sizes(tensordict)
        with validation(False):
            prediction = self.cost_critic_prediction(tensordict)
            risk = constraint.risk(*constraint.cost_critic.mixture(prediction)).unsqueeze(-1)
            next_risk = self.risk_of(tensordict.get("next")).unsqueeze(-1)
            target = self.cost_critic_target(tensordict, prediction)
        self.store_cost_target(tensordict, target)
        keys = self.tensor_keys
        advantage, _ = generalized_advantage_estimate(
            constraint.gamma,
            self.gae_lambda,
            risk,
            next_risk,
            tensordict.get(("next", keys.cost)),
            tensordict.get(("next", "done")),
            tensordict.get(("next", keys.terminated)),
            time_dim=tensordict.ndim - 1,
        )
        tensordict.set(self.tensor_keys.cost_advantage, advantage)
        return tensordict

    def _dual_risk(self, tensordict: TensorDictBase, risk: Tensor) -> Tensor:
        """What the dual weight learns from, by ``dual_signal`` (possibly empty: no first state, no episode end)."""
        if self.dual_signal == "states":
            return risk
        if self.dual_signal == "initial":
            return risk[tensordict.get(self.tensor_keys.is_init).squeeze(-1)]
        done = tensordict.get(("next", "done")).squeeze(-1)
        return tensordict.get(("next", self.tensor_keys.episode_cost)).squeeze(-1)[done]

    @validation(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.constraint is None:
            return super().forward(tensordict)
        constraint = self.constraint
        present = tensordict.keys(include_nested=True)
        if self.tensor_keys.cost_advantage not in present or self.tensor_keys.cost_target not in present:
            raise KeyError(
                "no cost advantage or cost-critic target in the batch: call loss.compute_advantages(batch) before "
                "the epochs."
            )
        observation = self._dual_observation(tensordict)
        # One kappa, or kappa(s) [*batch] per state (dual="statewise"), beside the advantages [*batch, 1].
        kappa = constraint.kappa(observation).detach()
        kappa = kappa.unsqueeze(-1) if observation is not None else kappa
        penalised = tensordict.clone(False)
        advantage = tensordict.get(self.tensor_keys.advantage) - kappa * tensordict.get(self.tensor_keys.cost_advantage)
        penalised.set(self.tensor_keys.advantage, advantage / (1 + kappa))
        # PPO's own terms first, in ClipPPOLoss's order (and random draws): with kappa = 0 they equal ClipPPOLoss's.
        out = super().forward(penalised)
        prediction = self.cost_critic_prediction(tensordict)
        target = self.stored_cost_target(tensordict)
        with torch.no_grad():
            risk = constraint.risk(*constraint.cost_critic.mixture(prediction.detach()))
        return out.update(
            self.constraint_terms(
                tensordict,
                prediction,
                target,
                risk,
                dual_risk=self._dual_risk(tensordict, risk),
                dual_threshold=self.cost_limit if self.dual_signal == "episode_cost" else None,
                observation=observation,
            )
        )
