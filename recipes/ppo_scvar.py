"""GMM-SPPO and its PPO-family baselines (ppo, ppo_lag, cvar_ppo, cppo, cvar_cpo, sdac, sdpo, srcpo) on environments
with costs.

    python recipes/ppo_scvar.py                                   # GMM-SPPO on HopperVelocity
    python recipes/ppo_scvar.py algorithm=ppo_lag env=SafetyCarGoal1 loss.dual_signal=episode_cost
    python recipes/ppo_scvar.py resume=runs/gmm_sppo-HopperVelocity-s0-20261214-101500

The configuration is recipes/config/ppo_scvar.yaml (on base.yaml). One step: collect a batch, compute its
advantages (reward GAE; with a constraint the cost GAE over the risk value and the cost critic's targets), then
``optim.num_epochs`` passes of shuffled minibatches (gradients clipped to ``optim.max_grad_norm``), log, evaluate
and checkpoint on schedule; nothing is kept between batches. The loss is torchrl_scvar/objectives/safe_ppo.py.
"""

from collections.abc import Sequence
from pathlib import Path

import hydra
import torch
from torchrl.objectives import SoftUpdate

from torchrl_scvar.envs import make_env
from torchrl_scvar.objectives import CPPOLoss, CVaRCPOLoss, SDACLoss, SRCPOLoss
from torchrl_scvar.training import Run, exit_on_config_error, exit_with_help_if_asked
from torchrl_scvar.training.factories import compile_update, make_collector, make_optimizer, make_ppo_loss


def train(config, overrides: Sequence[str] = ()) -> dict[str, float]:
    """Train (or resume) one run of the configuration; returns the last evaluation and the counters."""
    run = Run.start(config, overrides, recipe="ppo_scvar")
    config = run.config
    probe = make_env(config.env, num_envs=config.collector.num_envs)
    loss, actor = make_ppo_loss(run.settings, probe)
    probe.close()
    loss = loss.to(run.device)
    optimizer = make_optimizer(config, loss)
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    # PPO's reward value has no target; the cost critic's (its bootstrap) is soft-updated per minibatch step.
    target_updater = SoftUpdate(loss, tau=config.optim.target_update_tau) if loss.constraint is not None else None
    run.checkpointed(loss=loss, optimizer=optimizer)
    if run.finished:  # a resumed run that had reached its frame budget
        return run.summary

    def update(batch):
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        torch.nn.utils.clip_grad_norm_(parameters, config.optim.max_grad_norm)
        optimizer.step()
        if target_updater is not None:
            target_updater.step()
        return out.detach()

    update = compile_update(config, update)

    collector = make_collector(config, actor, total_frames=run.frames_left)
    for data in run.batches(collector):
        data = loss.compute_advantages(data.to(run.device)).reshape(-1)
        epochs = [torch.randperm(data.numel(), device=run.device) for _ in range(config.optim.num_epochs)]
        out = None
        for indices in (minibatch for epoch in epochs for minibatch in epoch.split(config.optim.minibatch_size)):
            if run.stop_requested:
                run.drop_batch()  # its epochs were cut short: its frames are collected again when the run resumes
                break
            out = update(data[indices])
            run.updates += 1
        else:
            if isinstance(loss, (CPPOLoss, CVaRCPOLoss, SDACLoss, SRCPOLoss)):  # their once-a-batch step
                loss.after_epochs(data)
        collector.update_policy_weights_()
        run.log_batch(data, out, None if out is None else loss.diagnostics(data))
        run.evaluate_if_due(actor)
        run.checkpoint_if_due()
    return run.finish(actor)


@hydra.main(config_path="config", config_name="ppo_scvar", version_base=None)
def main(config) -> None:
    from hydra.core.hydra_config import HydraConfig

    with exit_on_config_error():
        summary = train(config, HydraConfig.get().overrides.task)
    print(" ".join(f"{key}={value:.4g}" for key, value in summary.items()))


if __name__ == "__main__":
    exit_with_help_if_asked(__doc__, Path(__file__).parent / "config", "ppo_scvar")
    main()
