"""GMM-SPPO and its PPO-family baselines (ppo, ppo_lag, cvar_ppo) on environments with costs.

    python recipes/ppo_scvar.py                                   # GMM-SPPO on HopperVelocity
    python recipes/ppo_scvar.py algorithm=ppo_lag env=SafetyCarGoal1 loss.dual_signal=episode_cost
    python recipes/ppo_scvar.py resume=runs/gmm_sppo-HopperVelocity-s0-20261214-101500

The configuration is recipes/config/ppo_scvar.yaml (on base.yaml); the learner is torchrl_scvar.training.ppo.
"""

import hydra


@hydra.main(config_path="config", config_name="ppo_scvar", version_base=None)
def main(config) -> None:
    from torchrl_scvar.training.common import launch
    from torchrl_scvar.training.ppo import run

    launch(run, config)


if __name__ == "__main__":
    main()
