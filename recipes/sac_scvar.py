"""GMM-SSAC and its SAC-family baselines on environments with costs.

    python recipes/sac_scvar.py                                   # GMM-SSAC on HopperVelocity (Table 1)
    python recipes/sac_scvar.py algorithm=wcsac env=SafetyCarGoal1 loss.alpha=0.5 seed=3
    python recipes/sac_scvar.py resume=runs/gmm_ssac-HopperVelocity-s0-20261214-101500

The configuration is recipes/config/sac_scvar.yaml (on base.yaml); the learner is torchrl_scvar.training.sac.
"""

import hydra


@hydra.main(config_path="config", config_name="sac_scvar", version_base=None)
def main(config) -> None:
    from torchrl_scvar.training.common import launch
    from torchrl_scvar.training.sac import run

    launch(run, config)


if __name__ == "__main__":
    main()
