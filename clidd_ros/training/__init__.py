"""Teacher distillation training (needs the `train` extra: kornia)."""
