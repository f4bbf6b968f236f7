"""Training-time PyTorch models: stage-1 VPR, stage-2 regressor, training and evaluation."""
