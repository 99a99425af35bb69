"""What the training recipes (``recipes/``) call: the run's services (:class:`Run`), the configuration checks and
settings, the ``make_*`` factories, checkpoints and plots."""

from torchrl_scvar.training.config import ConfigError, Settings, resolve_settings, validate_config
from torchrl_scvar.training.run import Run, exit_on_config_error, prepare_run

__all__ = [
    "ConfigError",
    "Run",
    "Settings",
    "exit_on_config_error",
    "prepare_run",
    "resolve_settings",
    "validate_config",
]
