"""Training: losses, checkpoints, stage 1 (geometry) and stage 2 (materials + light) loops."""
