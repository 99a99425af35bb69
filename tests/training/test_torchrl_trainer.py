"""GMM-SSAC through TorchRL's own SACTrainer, every group at its own learning rate (docs/training.md)."""

import warnings

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate
from torchrl.trainers.algorithms import SACTrainer

from tests.training.helpers import toy_config
from torchrl_scvar.envs import make_env
from torchrl_scvar.training.factories import make_optimizer, make_sac_loss
from torchrl_scvar.training.settings import resolve_settings


def test_gmm_ssac_trains_through_torchrl_sac_trainer(tmp_path):
    config = toy_config(tmp_path, "algorithm=gmm_ssac")
    env = make_env("RiskToy", num_envs=8, seed=0)
    loss, actor = make_sac_loss(resolve_settings(config), env)
    optimizer = make_optimizer(config, loss)
    assert {group["name"]: group["lr"] for group in optimizer.param_groups} == {
        "actor": 3e-4,
        "critic": 1e-3,
        "alpha": 3e-4,
        "cost_critic": 1e-3,
        "lagrange": 5e-3,
    }
    before = {group["name"]: [p.detach().clone() for p in group["params"]] for group in optimizer.param_groups}
    target_before = loss.target_cost_critic_network_params.clone()
    collector = Collector(lambda: make_env("RiskToy", num_envs=8, seed=1), actor, frames_per_batch=64, total_frames=512)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(2048), batch_size=64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = SACTrainer(
            collector=collector,
            total_frames=512,
            frame_skip=1,
            optim_steps_per_batch=4,
            loss_module=loss,
            optimizer=optimizer,
            replay_buffer=buffer,
            target_net_updater=SoftUpdate(loss, tau=0.05),
            progress_bar=False,
            logger=None,
            enable_logging=False,
        )
        trainer.train()
    assert trainer.collected_frames == 512
    for group in optimizer.param_groups:
        moved = any(not torch.equal(p, q) for p, q in zip(group["params"], before[group["name"]], strict=True))
        assert moved, group["name"]
    target_after = loss.target_cost_critic_network_params
    assert any(
        not torch.equal(a, b)
        for a, b in zip(target_after.values(True, True), target_before.values(True, True), strict=True)
    )
