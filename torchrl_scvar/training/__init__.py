"""What the training recipes (``recipes/``) call: the run's services (:class:`Run`), the configuration checks and
settings, the ``make_*`` factories, checkpoints and plots."""

from torchrl_scvar.training.config import ConfigError, validate_config
from torchrl_scvar.training.run import Run, exit_on_config_error, exit_with_help_if_asked, prepare_run
from torchrl_scvar.training.settings import Settings, resolve_settings

__all__ = [
    "ConfigError",
    "Run",
    "Settings",
    "exit_on_config_error",
    "exit_with_help_if_asked",
    "prepare_run",
    "resolve_settings",
    "validate_config",
]
