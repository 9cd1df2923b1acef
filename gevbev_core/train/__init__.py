"""Training: samples from OPV2V-format scenarios, the training loop, checkpoints."""
