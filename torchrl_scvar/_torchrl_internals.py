"""The TorchRL internals this package relies on, all in one place, for the TorchRL release it is written against.

TorchRL has no public form of these: the reset mask of a batched env's ``"_reset"`` entry, the vmapped call of an
ensemble's expanded parameters, and the attributes of :class:`~torchrl.objectives.SACLoss` and
:class:`~torchrl.objectives.ClipPPOLoss` that a loss overriding one of their methods reads (each method-level use
is named below). ``tests/test_torchrl_internals.py`` checks every one against the installed TorchRL, so an upgrade
that moves one fails there, with its name, rather than deep in a training run.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from torch import Tensor
from torchrl.envs.transforms.utils import _get_reset as reset_mask
from torchrl.objectives.utils import _vmap_func as vmapped

__all__ = [
    "LOSS_MODULE_ATTRIBUTES",
    "PPO_LOSS_ATTRIBUTES",
    "SAC_LOSS_ATTRIBUTES",
    "TORCHRL_RELEASE",
    "recording_target_actions",
    "reset_mask",
    "vmapped",
]

TORCHRL_RELEASE = "0.15"
"""The TorchRL release (major.minor) whose internals these are."""

LOSS_MODULE_ATTRIBUTES = (
    "_out_keys",  # the cached out_keys, which ConstraintHost extends with the constraint's terms
    "_reduce_loss",  # the loss's reduction with priority weights, for the constraint's terms
    "_maybe_get_priority_weight",  # a prioritized buffer's weights, for the same
)
SAC_LOSS_ATTRIBUTES = (
    "_vmap_qnetworkN0",  # the a' that SAC's target drew, read as it passes through (recording_target_actions)
    "_cached_detached_qvalue_params",  # the detached critics the actor's loss evaluates pi(s) with
    "_alpha",  # the entropy temperature in the actor's loss
    "_alpha_loss",  # the temperature's loss from the actor's log-probabilities
)
PPO_LOSS_ATTRIBUTES = (
    "_cached_critic_network_params_detached",  # the value network's detached parameters for the advantages
)


@contextlib.contextmanager
def recording_target_actions(loss, action_key) -> Iterator[dict[str, Tensor]]:
    """Within the block, a :class:`~torchrl.objectives.SACLoss` ``loss`` records the next action a' ~ pi(s') that
    its Q target draws, as its target critics read it, in the yielded dict (``"next_action"``, ``[*batch,
    action_dim]``). SACLoss returns no such value; drawing another a' would cost an actor pass and a random draw that
    SACLoss's own order does not have. The record comes from wrapping ``loss._vmap_qnetworkN0`` for the block."""
    vmapped_critics, seen = loss._vmap_qnetworkN0, {}

    def recording(inputs, params):
        if params is loss.target_qvalue_network_params:
            seen["next_action"] = inputs.get(action_key)
        return vmapped_critics(inputs, params)

    loss._vmap_qnetworkN0 = recording
    try:
        yield seen
    finally:
        loss._vmap_qnetworkN0 = vmapped_critics
