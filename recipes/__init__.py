"""The training recipes (``sac_scvar.py``, ``ppo_scvar.py``) and :func:`compose_config`, a recipe's configuration as
Hydra composes it from ``recipes/config`` (for tests, benchmarks and notebooks; ``OmegaConf.load`` of one YAML file
would miss the ``base.yaml`` it builds on)."""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "config"


def compose_config(recipe: str = "sac_scvar", overrides=()):
    """The configuration ``python recipes/<recipe>.py <overrides>`` runs with (without Hydra's own section)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        config = compose(config_name=recipe, overrides=list(overrides))
    with open_dict(config):
        config.pop("hydra", None)
    return config
