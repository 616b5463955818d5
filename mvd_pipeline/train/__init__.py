"""Training stages: pretrain (offline, from a dataset), finetune (online), evaluation."""
