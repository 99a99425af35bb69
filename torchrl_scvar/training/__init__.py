"""Training recipes' machinery: configuration checks, factories, checkpoints, evaluation and the loops."""
