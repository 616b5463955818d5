"""The image pieces of the world model: the random-shift crop."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mvd_pipeline.models.encoder import random_shift


def test_random_shift_is_a_replicate_padded_crop_at_the_drawn_offset():
    images = torch.rand(6, 3, 16, 16)
    pad = 3
    torch.manual_seed(5)
    crops = random_shift(images, pad)
    torch.manual_seed(5)  # the same draw: one (row, column) offset in [0, 2 pad] per image
    offsets = torch.randint(0, 2 * pad + 1, (6, 2))
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    for i, (dy, dx) in enumerate(offsets.tolist()):
        assert torch.equal(crops[i], padded[i, :, dy : dy + 16, dx : dx + 16])
    assert len({tuple(o) for o in offsets.tolist()}) > 1  # the offsets differ, so the test can see a wrong one
