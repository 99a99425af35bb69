"""What a TorchRL loss that hosts a :class:`~torchrl_scvar.objectives.constraint.CostConstraint` gets
(:class:`ConstraintHost`): the cost critic network registered with ``convert_to_functional(...,
create_target_params=True)`` as TorchRL's losses register their critics, so that one ``SoftUpdate(loss)`` updates
its target, and :meth:`ConstraintHost.constraint_terms`, the one place the constraint's terms are computed.
:class:`~torchrl_scvar.objectives.SafeSACLoss`, :class:`~torchrl_scvar.objectives.SafePPOLoss` and
:func:`~torchrl_scvar.objectives.constrained` (any TorchRL actor-critic loss) use it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_scvar._torchrl_internals import vmapped
from torchrl_scvar._validation import (
    check_batch_entry,
)
from torchrl_scvar.objectives.constraint import CostConstraint

__all__ = ["ConstraintHost"]


class ConstraintHost:
    """Mixin of a TorchRL :class:`~torchrl.objectives.LossModule` that hosts a :class:`CostConstraint`.

    The host calls :meth:`_register_constraint` at the end of its ``__init__``; its ``_AcceptedKeys`` have
    ``action``, ``terminated`` (read under ``"next"``), ``cost`` (read under ``"next"``) and ``risk_level``.
    The cost critic's parameters are ``cost_critic_network_params`` (``[E, ...]`` for an ensemble of E members) and
    their target copy ``target_cost_critic_network_params``; the constraint's dual weight lives in
    ``constraint.lagrange``. Every tensor appears once in ``state_dict()``.
    """

    constraint: CostConstraint | None
    cost_critic_network: TensorDictModule
    cost_critic_network_params: TensorDictParams
    target_cost_critic_network_params: TensorDictParams

    def _register_constraint(self, constraint: CostConstraint | None) -> None:
        if constraint is not None and not isinstance(constraint, CostConstraint):
            raise ValueError(f"constraint must be a CostConstraint; got {type(constraint).__name__}.")
        self.constraint = constraint
        if constraint is None:
            return
        members = constraint.cost_critic.num_members
        self.convert_to_functional(
            constraint.cost_critic.network,
            "cost_critic_network",
            expand_dim=members if members > 1 else None,
            create_target_params=True,
        )
        self._vmap_cost_critic = (
            vmapped(self.cost_critic_network, (None, 0), randomness="different") if members > 1 else None
        )
        first_layer = next((m for m in constraint.cost_critic.network.modules() if isinstance(m, nn.Linear)), None)
        self._cost_critic_in_features = None if first_layer is None else first_layer.in_features

    def observe_episodes(self, data: TensorDictBase, frames: int) -> None:
        """Feed a measured multiplier (``constraint.measured``) the costs of the training episodes that finished in
        a collected batch, ``("next", "episode_cost")`` where ``("next", "done")``, and the run's frame count; nothing
        for a critic-driven dual. Call it once per collected batch, before its updates."""
        if self.constraint is None or self.constraint.measured is None:
            return
        done, cost = data.get(("next", "done"), None), data.get(("next", "episode_cost"), None)
        if done is None or cost is None:  # a batch without new frames
            self.constraint.measured.record(torch.zeros(0), frames)
            return
        self.constraint.measured.record(cost[done.expand_as(cost)], frames)

    def _check_input_sizes(self, tensordict: TensorDictBase) -> None:
        """Raise a ``ValueError`` naming the sizes when the batch's entries do not fit the cost critic's input layer
        (a shape check, no computation), instead of a matrix-product error deep in torch."""
        if self.constraint is None or self._cost_critic_in_features is None:
            return
        keys = list(self.cost_critic_network.in_keys)
        sizes = {key: tensordict.get(key).shape[-1] for key in keys if key in tensordict.keys(include_nested=True)}
        if len(sizes) == len(keys) and sum(sizes.values()) != self._cost_critic_in_features:
            raise ValueError(
                f"the networks were built for inputs of {self._cost_critic_in_features} features in all "
                f"({' + '.join(map(str, keys))}); the batch has {sizes}: is it from another environment?"
            )

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            keys = list(super().out_keys)  # the base loss's, which it caches in _out_keys
            if self.constraint is not None:
                keys += [key for key in self._constraint_out_keys() if key not in keys]
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    def _constraint_out_keys(self) -> list[str]:
        return self.constraint.out_keys

    def _dual_observation(self, tensordict: TensorDictBase) -> Tensor | None:
        """The states kappa(s) is read at (``dual="statewise"``), else None."""
        return tensordict.get(self.tensor_keys.observation) if self.constraint.dual == "statewise" else None

    def _dual_inputs(self, tensordict: TensorDictBase, risk_policy: Tensor) -> dict[str, Tensor | None]:
        """What the dual weight learns from, by ``constraint.dual``: the batch's own actions (``"batch"``, the
        default of :meth:`constraint_terms`), the policy's actions state by state (``"statewise"``) or at the
        initial states only (``"initial"``, ``is_init``)."""
        dual = self.constraint.dual
        if dual == "batch":
            return {}
        if dual == "statewise":
            return {"dual_risk": risk_policy.detach(), "observation": self._dual_observation(tensordict)}
        first = tensordict.get(self.tensor_keys.is_init).reshape(risk_policy.shape)
        return {"dual_risk": risk_policy.detach()[first]}

    # --- the cost critic -----------------------------------------------------------------------------------------

    def _cost_critic_output(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*self.cost_critic_network.in_keys, strict=False)
        missing = [key for key in self.cost_critic_network.in_keys if key not in inputs.keys(include_nested=True)]
        if missing:
            raise KeyError(f"the cost critic reads {missing}, missing from the input tensordict.")
        if self._vmap_cost_critic is not None:
            return self._vmap_cost_critic(inputs, params)
        # Detached or target parameters go in as they are: wrapping them as Parameters would break a compiled graph.
        with params.to_module(self.cost_critic_network, preserve_module_state=False):
            return self.cost_critic_network(inputs)

    def cost_critic_prediction(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The cost critic's raw output at the tensordict's (observation, action), with gradient to its
        parameters."""
        return self._cost_critic_output(tensordict, self.cost_critic_network_params)

    def cost_distribution(
        self, tensordict: TensorDictBase, *, detach_params: bool = False
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The critic's cost-return mixture ``(loc, scale, weight)`` ``[*batch, K]`` at the tensordict's
        (observation, action). With ``detach_params`` gradients reach the inputs (the action) but not the critic."""
        params = self.cost_critic_network_params
        output = self._cost_critic_output(tensordict, params.detach() if detach_params else params)
        return self.constraint.cost_critic.mixture(output)

    def risk_of(
        self, tensordict: TensorDictBase, risk_level: Tensor | None = None, *, detach_params: bool = True
    ) -> Tensor:
        """``Risk(s, a)`` ``[*batch]`` at the tensordict's (observation, action), with a per-sample tail level
        where the constraint is adaptive."""
        return self.constraint.risk(*self.cost_distribution(tensordict, detach_params=detach_params), alpha=risk_level)

    def cost_critic_target(self, tensordict: TensorDictBase, prediction: TensorDictBase) -> tuple[Tensor, ...]:
        """The critic kind's regression target (detached, each ``[*batch, n]``), bootstrapped from the *target*
        critic at the next step; an (s, a) critic needs the next action at ``("next", action)``, drawn from the
        current policy, a state critic (PPO) only the next state. ``prediction``: the output of
        :meth:`cost_critic_prediction` on the same batch."""
        keys = self.tensor_keys
        next_tensordict = tensordict.get("next")
        reads_action = keys.action in self.cost_critic_network.in_keys
        if reads_action and keys.action not in next_tensordict.keys(include_nested=True):
            raise KeyError(
                f"the cost critic needs the next action at ('next', {keys.action!r}), drawn from the current policy "
                "(a' ~ pi(s')), to bootstrap."
            )
        batch_shape = tensordict.batch_size
        cost = _read_cost(tensordict, keys.cost, batch_shape)
        terminated = check_batch_entry(
            tensordict.get(("next", keys.terminated)), f"('next', {keys.terminated!r})", batch_shape
        ).bool()
        with torch.no_grad():
            bootstrap = self._cost_critic_output(next_tensordict, self.target_cost_critic_network_params)
            return self.constraint.cost_critic.regression_target(
                prediction.detach(), bootstrap, cost, terminated, self.constraint.gamma
            )

    def store_cost_target(self, tensordict: TensorDictBase, target: tuple[Tensor, ...]) -> None:
        """Keep the cost critic's regression target, fixed once per batch (the PPO recipe's losses), in
        ``tensordict`` at ``cost_target``, one entry per part."""
        parts = TensorDict({str(index): part for index, part in enumerate(target)}, batch_size=tensordict.batch_size)
        tensordict.set(self.tensor_keys.cost_target, parts)

    def stored_cost_target(self, tensordict: TensorDictBase) -> tuple[Tensor, ...]:
        """The target :meth:`store_cost_target` kept in ``tensordict``; a ``KeyError`` where there is none."""
        if self.tensor_keys.cost_target not in tensordict.keys(include_nested=True):
            raise KeyError("no cost-critic target in the batch: call loss.compute_advantages(batch) before the epochs.")
        stored = tensordict.get(self.tensor_keys.cost_target)
        return tuple(stored.get(str(index)) for index in range(len(stored.keys())))

    def cost_critic_loss(
        self,
        tensordict: TensorDictBase,
        prediction: TensorDictBase | None = None,
        target: tuple[Tensor, ...] | None = None,
    ) -> Tensor:
        """Per-sample loss of the cost critic ``[*batch]``: its ``prediction`` (default
        :meth:`cost_critic_prediction`) against ``target`` (default :meth:`cost_critic_target`)."""
        if prediction is None:
            prediction = self.cost_critic_prediction(tensordict)
        if target is None:
            target = self.cost_critic_target(tensordict, prediction)
        return self.constraint.cost_critic.regression_loss(prediction, target)

    # --- the constraint's terms ----------------------------------------------------------------------------------

    def constraint_terms(
        self,
        tensordict: TensorDictBase,
        prediction: TensorDictBase,
        target: tuple[Tensor, ...],
        risk_data: Tensor,
        *,
        dual_risk: Tensor | None = None,
        dual_threshold: float | None = None,
        observation: Tensor | None = None,
        weights: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """``loss_cost_critic`` (the kind's regression of ``prediction`` on ``target``) and ``loss_lagrange``
        (Eq. 22: ``kappa * mean(d - risk)`` on ``dual_risk``, by default ``risk_data``, the risk at the batch's own
        actions; 0 with no gradient to kappa when ``dual_risk`` is empty; for ``dual="statewise"`` kappa(s) at
        ``observation``, the states of ``dual_risk``)."""
        constraint = self.constraint
        dual_risk = risk_data if dual_risk is None else dual_risk
        threshold = constraint.threshold if dual_threshold is None else dual_threshold
        loss_lagrange = constraint.dual_loss(dual_risk, threshold, observation)
        loss_cost_critic = self._reduce_loss(
            self.cost_critic_loss(tensordict, prediction, target), tensordict=tensordict, weights=weights
        )
        return {"loss_cost_critic": loss_cost_critic, "loss_lagrange": loss_lagrange}

    def constraint_step(
        self,
        tensordict: TensorDictBase,
        next_action: Tensor,
        prediction: TensorDictBase,
        risk_data: Tensor,
        risk_policy: Tensor,
        *,
        weights: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """The constraint's part of one update, after the actor's: :meth:`constraint_terms` with the cost critic
        bootstrapped at ``(s', next_action)`` (``next_action`` ``[*batch, action_dim]``, drawn from the current
        policy) and the dual learning from what ``constraint.dual`` reads (``risk_data``: the risk at the batch's
        own actions, ``risk_policy``: at the policy's, both ``[*batch]``)."""
        critic_batch = tensordict.copy()
        critic_batch.set(("next", self.tensor_keys.action), next_action)
        return self.constraint_terms(
            critic_batch,
            prediction,
            self.cost_critic_target(critic_batch, prediction),
            risk_data,
            weights=weights,
            **self._dual_inputs(tensordict, risk_policy),
        )

    def _risk_level(self, tensordict: TensorDictBase) -> Tensor | None:
        """The adaptive tail level alpha(s) ``[*batch]`` at the batch's states, where the constraint has one."""
        return None

    @torch.no_grad()
    def diagnostics(self, tensordict: TensorDictBase) -> TensorDictBase:
        """What to log of the constraint at a batch (:meth:`CostConstraint.diagnostics`: mean risk at the batch's
        own actions, kappa, and for GMM critics the weights, dead components and SCVaR's arg-max): empty without a
        constraint. Apart from ``forward`` so that only the updates that are logged pay for it, and so that a
        compiled update holds no logging."""
        if self.constraint is None:
            return TensorDict({}, [])
        mixture = self.cost_distribution(tensordict)
        risk_level = self._risk_level(tensordict)
        risk = self.constraint.risk(*mixture, alpha=risk_level)
        kappa = self.constraint.kappa(self._dual_observation(tensordict))
        return TensorDict(self.constraint.diagnostics(mixture, risk, risk_level, kappa), [])


def _read_cost(tensordict: TensorDictBase, key: NestedKey, batch_shape: torch.Size) -> Tensor:
    nested = ("next", *key) if isinstance(key, tuple) else ("next", key)
    if nested not in tensordict.keys(include_nested=True):
        raise KeyError(
            f"no cost at {nested} in the batch: the environment must write its per-step cost there "
            "(see torchrl_scvar.envs), or rename the key with set_keys(cost=...)."
        )
    cost = check_batch_entry(tensordict.get(nested), str(nested), batch_shape)
    if not cost.is_floating_point():
        raise ValueError(f"the cost at {nested} must be a floating-point tensor; got {cost.dtype}.")
    # One reduction per update; a compiled update leaves it to the recipe's per-batch check (no graph break).
    if not torch.compiler.is_compiling() and not bool(torch.isfinite(cost).all()):
        raise ValueError(f"the cost at {nested} has NaN or infinite values: check the environment's cost.")
    return cost
