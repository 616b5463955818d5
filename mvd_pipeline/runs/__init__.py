"""What a run leaves on disk and what is measured from it: checkpoints (safetensors), the metrics log
and its plots, held-out world-model diagnostics, and the linear probe of the true state."""
