"""Synthetic two-view sequences with predictable, action-driven dynamics, for the learning tests.

A dot moves counter-clockwise on a circle; its angular step is 0.3 + 0.15 a_{t-1}, so the prior can
predict the next state from the current one and the action. View 1 shows only the dot's x (a vertical
bar), view 2 only its y (a horizontal bar): neither view alone shows where the dot is. The reward
r_t = 2 x_t y_t (x, y in [-1, 1]) needs both coordinates: its sign is the quadrant.
"""

from __future__ import annotations

import math

import torch

SIZE = 16


def circle_batch(g: torch.Generator, b: int = 16, t: int = 16, size: int = SIZE, blank: bool = False) -> dict:
    """A batch in the sampler's layout: images (B, T, 2, 3, S, S) uint8, action = a_{t-1}, reward = r_t.
    blank=True gives black images with the same rewards (a model that cannot see must fail)."""
    action = torch.rand(b, t, 1, generator=g) * 2 - 1
    action[:, 0] = 0.0  # no action precedes the first frame
    phase = torch.rand(b, 1, generator=g) * 2 * math.pi
    angle = phase + torch.cumsum(0.3 + 0.15 * action[..., 0], dim=1)
    x, y = torch.cos(angle), torch.sin(angle)
    grid = torch.arange(size).float()
    centre = lambda c: (0.5 + 0.4 * c) * (size - 1)  # noqa: E731 - pixel coordinate of a unit coordinate
    bar_x = torch.exp(-((grid - centre(x)[..., None]) ** 2))  # (B, T, W)
    bar_y = torch.exp(-((grid - centre(y)[..., None]) ** 2))  # (B, T, H)
    view_x = bar_x[:, :, None, :].expand(b, t, size, size)
    view_y = bar_y[:, :, :, None].expand(b, t, size, size)
    images = torch.stack([view_x, view_y], 2)[:, :, :, None].expand(b, t, 2, 3, size, size)
    if blank:
        images = torch.zeros_like(images)
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "images": (images * 255).round().to(torch.uint8),
        "action": action,
        "reward": 2 * x * y,
        "is_first": is_first,
    }
