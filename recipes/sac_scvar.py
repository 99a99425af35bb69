"""GMM-SSAC and its SAC-family baselines on environments with costs.

    python recipes/sac_scvar.py                                   # GMM-SSAC on HopperVelocity (Table 1)
    python recipes/sac_scvar.py algorithm=wcsac env=SafetyCarGoal1 loss.alpha=0.5 seed=3
    python recipes/sac_scvar.py resume=runs/gmm_ssac-HopperVelocity-s0-20261214-101500

The configuration is recipes/config/sac_scvar.yaml (on base.yaml). One step: collect a batch, store it, take
``optim.utd_ratio`` updates per collected frame of every ``loss_*`` term (after the random warm-up), soft-update
the targets, log, evaluate and checkpoint on schedule. The loss is torchrl_scvar/objectives/safe_sac.py.
"""

from collections.abc import Sequence
from pathlib import Path

import hydra
from torchrl.objectives import SoftUpdate

from torchrl_scvar.envs import make_env
from torchrl_scvar.training import Run, exit_on_config_error, exit_with_help_if_asked
from torchrl_scvar.training.factories import (
    compile_update,
    make_collector,
    make_optimizer,
    make_replay_buffer,
    make_sac_loss,
)


def train(config, overrides: Sequence[str] = ()) -> dict[str, float]:
    """Train (or resume) one run of the configuration; returns the last evaluation and the counters."""
    run = Run.start(config, overrides, recipe="sac_scvar")
    config = run.config
    probe = make_env(config.env, num_envs=config.collector.num_envs)
    loss, actor = make_sac_loss(run.settings, probe)
    probe.close()
    loss = loss.to(run.device)
    optimizer = make_optimizer(config, loss)
    target_updater = SoftUpdate(loss, tau=config.optim.target_update_tau)
    replay_buffer = make_replay_buffer(config, run.directory)
    run.checkpointed(loss=loss, optimizer=optimizer, replay_buffer=replay_buffer)
    if run.finished:  # a resumed run that had reached its frame budget
        return run.summary

    def update(batch):
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimizer.step()
        target_updater.step()
        return out.detach()

    update = compile_update(config, update)

    warmup = config.collector.init_random_frames
    collector = make_collector(
        config, actor, total_frames=run.frames_left, init_random_frames=max(0, warmup - run.frames)
    )
    for data in run.batches(collector):
        replay_buffer.extend(data.reshape(-1))
        loss.observe_episodes(data, run.frames)  # a measured multiplier's window of training episode costs
        # As TorchRL's SAC: updates from the batch that reaches init_random_frames on, utd_ratio per new frame.
        new = run.batch_frames
        earned = max(1, round(config.optim.utd_ratio * new)) if new and run.frames >= warmup else 0
        out = batch = None
        for _ in run.updates_due(earned):
            batch = replay_buffer.sample().to(run.device)
            out = update(batch)
        if batch is not None:
            collector.update_policy_weights_()
        run.log_batch(data, out, None if batch is None else loss.diagnostics(batch))
        run.evaluate_if_due(actor)
        run.checkpoint_if_due()
    return run.finish(actor)


@hydra.main(config_path="config", config_name="sac_scvar", version_base=None)
def main(config) -> None:
    from hydra.core.hydra_config import HydraConfig

    with exit_on_config_error():
        summary = train(config, HydraConfig.get().overrides.task)
    print(" ".join(f"{key}={value:.4g}" for key, value in summary.items()))


if __name__ == "__main__":
    exit_with_help_if_asked(__doc__, Path(__file__).parent / "config", "sac_scvar")
    main()
