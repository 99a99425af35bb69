"""The TorchRL internals this package relies on, all in one place, for the TorchRL release it is written against.

TorchRL has no public form of these: the reset mask of a batched env's ``"_reset"`` entry, the vmapped call of an
ensemble's expanded parameters, and the attributes of :class:`~torchrl.objectives.SACLoss` and
:class:`~torchrl.objectives.ClipPPOLoss` that a loss overriding one of their methods reads (each method-level use
is named below). ``tests/test_torchrl_internals.py`` checks every one against the installed TorchRL, so an upgrade
that moves one fails there, with its name, rather than deep in a training run.
"""

from __future__ import annotations

from torchrl.envs.transforms.utils import _get_reset as reset_mask
from torchrl.objectives.utils import _vmap_func as vmapped

__all__ = [
    "LOSS_MODULE_ATTRIBUTES",
    "PPO_LOSS_ATTRIBUTES",
    "SAC_LOSS_ATTRIBUTES",
    "TORCHRL_RELEASE",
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
    "_vmap_qnetworkN0",  # SafeSACLoss reads the a' that SAC's target drew as it passes through (qvalue_v2_loss)
    "_cached_detached_qvalue_params",  # the detached critics the actor's loss evaluates pi(s) with
    "_alpha",  # the entropy temperature in the actor's loss
    "_alpha_loss",  # the temperature's loss from the actor's log-probabilities
)
PPO_LOSS_ATTRIBUTES = (
    "_cached_critic_network_params_detached",  # the value network's detached parameters for the advantages
)
