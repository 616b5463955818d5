"""LeRobot datasets in and out: the writer that collect and finetune share, and (later) the sampler."""
