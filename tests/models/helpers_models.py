"""The smoke recipe's model and synthetic batches, shared by the model tests."""

import dataclasses

import torch

from mvd_pipeline.config import load_recipe
from mvd_pipeline.models import AgentConfig


def tiny_config(**agent_overrides) -> AgentConfig:
    """recipes/smoke.toml's agent (the sizes are written there once), with `agent_overrides`."""
    return dataclasses.replace(load_recipe("smoke").agent, **agent_overrides)


def random_batch(b=2, t=4, v=2, a=2, size=16, seed=0, mask=False):
    g = torch.Generator().manual_seed(seed)
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    batch = {
        "images": torch.randint(0, 256, (b, t, v, 3, size, size), dtype=torch.uint8, generator=g),
        "action": torch.rand(b, t, a, generator=g) * 2 - 1,
        "reward": torch.rand(b, t, generator=g),
        "is_first": is_first,
    }
    batch["action"][is_first] = 0
    if mask:
        m = torch.rand(b, t, v, generator=g) > 0.4
        m[..., 0] = True
        batch["view_mask"] = m
    return batch
