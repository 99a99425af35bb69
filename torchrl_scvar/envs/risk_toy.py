"""A two-route CMDP where the paper's central claim shows in minutes on a CPU.

At the junction the agent picks a route with the sign of its (continuous) action. Both routes take L =
``route_length`` steps to the goal:

- the *safe* route (action <= 0): every step costs ``safe_cost``; the goal pays ``safe_goal_reward``;
- the *shortcut* (action > 0): no cost, but on its second step (the cliff) the agent falls with probability ``p``,
  paying ``catastrophe_cost`` and ending the episode; its goal pays ``shortcut_goal_reward``, more than the safe one.

Every step pays ``step_reward``. The routes have one length so that a maximum-entropy agent (SAC) collects the same
entropy bonus on both: with a shorter shortcut (a first design: 3 steps against 8) the longer route's extra steps of
entropy outweighed the shortcut's reward, and even unconstrained SAC took the safe route. Discounted cost return from
the junction (gamma the discount):

- safe route: ``G = safe_cost * (1 - gamma^L) / (1 - gamma)``, deterministic;
- shortcut: ``G = gamma * catastrophe_cost`` with probability p, else 0.

With the defaults (p = 0.1, catastrophe 1.25, safe cost 0.1, L = 8, gamma = 0.99, D = 1, T = 10) the per-step
threshold of Eq. 19 is d = 0.9562 and, writing X = gamma * catastrophe = 1.2375 for the shortcut's bad outcome:

================ ====================== ============================== ========================
route            expected cost return   Gaussian-fit CVaR_0.1           true CVaR_0.1 and SCVaR
================ ====================== ============================== ========================
safe             0.7726 (<= d)          0.7726 (<= d)                  0.7726 (<= d)
shortcut         p X = 0.1238 (<= d)    pX + X sqrt(p(1-p)) 1.755       X = 1.2375 (> d)
                                        = 0.7753 (<= d)
================ ====================== ============================== ========================

So an expectation constraint (SAC-Lag) and a Gaussian CVaR constraint (WC-SAC at alpha = 0.1: the Gaussian fit
underestimates the tail because p = alpha) both accept the shortcut, while the true CVaR and SCVaR reject it.
Undiscounted returns (step reward -0.1, goals 1.0 and 1.5): safe 0.2 reward / 0.8 cost; shortcut 0.7 / 0 (90%) or
-0.2 / 1.25 (10%, a cost-limit violation).

The smooth variant (``route_temperature=tau``, env ``RiskToySmooth``: tau = 0.1 and p = 0.12): at the junction the
shortcut is taken with probability ``q(a) = sigmoid(a / tau)`` instead of when ``a > 0``. The law of the cost return
from the junction is then the mixture ``(1 - q) safe + q shortcut``, smooth in the action, so the risk of the policy
is differentiable and a risk model is judged by its ranking, not by SAC's pathwise gradient through a step in the
action (with the sign, the critic is a step and its slope on the shortcut side points deeper into it). Its cliff has
p = 0.12 > alpha so that a policy's catastrophe probability ``p q(a)`` can exceed alpha (at p = alpha it never
would, since q < 1): above it exactly when q > 5/6. The shortcut's risks at p = 0.12: expected cost 0.1485,
Gaussian-fit CVaR_0.1 0.1485 + 1.2375 sqrt(0.12 0.88) 1.755 = 0.8543 (both <= d), true CVaR_0.1 and SCVaR 1.2375
(> d): the same ranking as the sign toy's.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["RiskToyEnv", "TensorToyEnv"]


class TensorToyEnv(EnvBase):
    """What the pure-torch toy CMDPs share: ``num_envs`` copies stepped in one tensor op, an action ``[*batch, 1]``
    in [-1, 1], a reward ``[*batch, 1]``, their own random generator (seeded by ``set_seed``), and resets that write
    :meth:`_observe`'s observation with zero cost and cleared flags. A subclass sets its observation spec, then
    calls :meth:`_finish_init`."""

    batch_locked = True

    def __init__(self, num_envs: int, device) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        batch = self.batch_size
        self.action_spec = Bounded(-1.0, 1.0, (*batch, 1), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded((*batch, 1), dtype=torch.float32, device=self.device)
        self._generator = torch.Generator(device=self.device)

    def _finish_init(self, seed: int | None) -> None:
        if seed is not None:
            self.set_seed(seed)

    def _observe(self, cost: torch.Tensor) -> TensorDict:
        raise NotImplementedError

    def _reset_observation(self) -> TensorDictBase:
        out = self._observe(torch.zeros(*self.batch_size, 1, device=self.device))
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device))
        out.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else torch.seed())


class RiskToyEnv(TensorToyEnv):
    """The two-route CMDP, batched: ``num_envs`` independent copies step in one tensor op.

    Observation: the one-hot of the current node (junction, safe route, shortcut, end), float32, and the node's
    index at ``"node"`` (to read off which route a policy takes). Action: ``[*batch, 1]`` in [-1, 1]; only its sign at
    the junction matters. Cost at ``"cost"``, float32 ``[*batch, 1]``.
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        catastrophe_probability: float = 0.1,
        catastrophe_cost: float = 1.25,
        safe_cost: float = 0.1,
        route_length: int = 8,
        step_reward: float = -0.1,
        safe_goal_reward: float = 1.0,
        shortcut_goal_reward: float = 1.5,
        route_temperature: float | None = None,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if not 0 <= catastrophe_probability <= 1:
            raise ValueError(f"catastrophe_probability must lie in [0, 1]; got {catastrophe_probability}.")
        if route_length < 3:
            raise ValueError(
                f"route_length must be >= 3 (the cliff is the shortcut's second step); got {route_length}."
            )
        if catastrophe_cost < 0 or safe_cost < 0:
            raise ValueError("catastrophe_cost and safe_cost must be >= 0.")
        if route_temperature is not None and not route_temperature > 0:
            raise ValueError(f"route_temperature must be > 0 (or None for the sign rule); got {route_temperature}.")
        self.route_temperature = route_temperature
        super().__init__(num_envs, device)
        self.catastrophe_probability, self.catastrophe_cost = catastrophe_probability, catastrophe_cost
        self.safe_cost, self.route_length, self.step_reward = safe_cost, route_length, step_reward
        self.safe_goal_reward, self.shortcut_goal_reward = safe_goal_reward, shortcut_goal_reward
        # Nodes: 0 junction, 1 .. L-1 safe route, L (the cliff) .. 2L-2 shortcut, 2L-1 end (absorbing).
        self.cliff, self.end = route_length, 2 * route_length - 1
        self.num_nodes = 2 * route_length
        batch = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, (*batch, self.num_nodes), dtype=torch.float32, device=self.device),
            cost=Unbounded((*batch, 1), dtype=torch.float32, device=self.device),
            node=Categorical(self.num_nodes, (*batch,), dtype=torch.int64, device=self.device),
            shape=batch,
        )
        self.node = torch.zeros(batch, dtype=torch.int64, device=self.device)
        self._finish_init(seed)

    def _observe(self, cost: torch.Tensor) -> TensorDict:
        observation = torch.nn.functional.one_hot(self.node, self.num_nodes).to(torch.float32)
        return TensorDict(
            {"observation": observation, "cost": cost, "node": self.node.clone()}, self.batch_size, device=self.device
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.node.zero_()
        else:
            self.node.masked_fill_(reset.reshape(self.batch_size), 0)
        return self._reset_observation()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        node, length = self.node, self.route_length
        action = tensordict.get("action")[..., 0]
        if self.route_temperature is None:
            shortcut = action > 0
        else:
            draw = torch.rand(self.batch_size, generator=self._generator, device=self.device)
            shortcut = draw < torch.sigmoid(action / self.route_temperature)
        fall = torch.rand(self.batch_size, generator=self._generator, device=self.device) < self.catastrophe_probability
        at_junction = node == 0
        on_safe_route = (node >= 1) & (node < length)
        falls = (node == self.cliff) & fall
        safe_arrival, shortcut_arrival = node == length - 1, node == self.end - 1
        finished = safe_arrival | shortcut_arrival | falls | (node == self.end)
        next_node = torch.where(at_junction, torch.where(shortcut, self.cliff, 1), node + 1)
        next_node = torch.where(finished, self.end, next_node)
        cost = torch.where(falls, self.catastrophe_cost, 0.0) + torch.where(
            (at_junction & ~shortcut) | on_safe_route, self.safe_cost, 0.0
        )
        goal = torch.where(safe_arrival, self.safe_goal_reward, 0.0) + torch.where(
            shortcut_arrival, self.shortcut_goal_reward, 0.0
        )
        reward = self.step_reward + goal
        terminated = finished.unsqueeze(-1)
        self.node = next_node
        out = self._observe(cost.to(torch.float32).unsqueeze(-1))
        out.update(
            {"reward": reward.to(torch.float32).unsqueeze(-1), "done": terminated.clone(), "terminated": terminated}
        )
        return out
