"""Training: the losses of the paper (Eq. 1-8), the configuration, checkpoints, data loading and the loop."""
