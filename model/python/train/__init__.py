"""Training DiffClone and its baselines on demonstrations (docs/training.md)."""
