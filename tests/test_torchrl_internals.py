"""The TorchRL internals the package relies on exist in the installed TorchRL, which is the release they were
written against (torchrl_scvar/_torchrl_internals.py): an upgrade that moves one fails here, naming it."""

import torch
import torchrl
from torchrl.objectives import ClipPPOLoss, SACLoss

from tests.objectives.helpers import OBSERVATION_DIM, make_batch, make_networks
from torchrl_scvar import _torchrl_internals as internals
from torchrl_scvar.modules import make_value


def test_the_installed_torchrl_is_the_release_the_internals_are_written_against():
    assert torchrl.__version__.startswith(internals.TORCHRL_RELEASE + "."), torchrl.__version__


def test_every_internal_attribute_the_losses_read_is_there():
    actor, qvalue = make_networks()
    sac = SACLoss(actor, qvalue)
    ppo = ClipPPOLoss(actor, make_value(OBSERVATION_DIM, (8,)))
    missing = [
        name for name in internals.LOSS_MODULE_ATTRIBUTES + internals.SAC_LOSS_ATTRIBUTES if not hasattr(sac, name)
    ]
    missing += [
        name for name in internals.LOSS_MODULE_ATTRIBUTES + internals.PPO_LOSS_ATTRIBUTES if not hasattr(ppo, name)
    ]
    assert not missing
    assert callable(internals.reset_mask) and callable(internals.vmapped)


def test_the_recorded_next_action_is_the_one_sacs_target_critics_read():
    actor, qvalue = make_networks()
    loss = SACLoss(actor, qvalue)
    batch = make_batch(32)
    read = []
    original = loss._vmap_qnetworkN0

    def spy(inputs, params):
        if params is loss.target_qvalue_network_params:
            read.append(inputs.get("action").clone())
        return original(inputs, params)

    loss._vmap_qnetworkN0 = spy
    with internals.recording_target_actions(loss, "action") as seen:
        loss.qvalue_v2_loss(batch)
    assert loss._vmap_qnetworkN0 is spy  # restored after the block
    assert len(read) == 1 and torch.equal(seen["next_action"], read[0])
    assert not torch.equal(seen["next_action"], batch["action"])  # a fresh a' ~ pi(s'), not the batch's
