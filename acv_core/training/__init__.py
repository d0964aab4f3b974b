"""Training: configuration, data, losses, the loop, checkpoints, the full-resolution
refinement and the SGBM fusion."""
