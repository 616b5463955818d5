"""LeRobot datasets in and out: the writer that collect and finetune share, the episode cache and the
sequence sampler that training reads."""
