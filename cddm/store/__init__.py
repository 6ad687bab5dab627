"""Model storage: self-describing checkpoints, typed cards and the model registry."""
