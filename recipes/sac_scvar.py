"""GMM-SSAC and its SAC-family baselines on environments with costs.

    python recipes/sac_scvar.py                                   # GMM-SSAC on HopperVelocity (Table 1)
    python recipes/sac_scvar.py algorithm=wcsac env=SafetyCarGoal1 loss.alpha=0.5 seed=3
    python recipes/sac_scvar.py resume=runs/gmm_ssac-HopperVelocity-s0-20261214-101500

The configuration is recipes/config/sac_scvar.yaml; the loop is torchrl_scvar.training.sac.
"""

import sys

import hydra
from hydra.core.hydra_config import HydraConfig


@hydra.main(config_path="config", config_name="sac_scvar", version_base=None)
def main(config) -> None:
    from torchrl_scvar.training.config import ConfigError
    from torchrl_scvar.training.sac import run

    try:
        summary = run(config, HydraConfig.get().overrides.task)
    except ConfigError as error:
        sys.exit(str(error))
    print(" ".join(f"{key}={value:.4g}" for key, value in summary.items()))


if __name__ == "__main__":
    main()
