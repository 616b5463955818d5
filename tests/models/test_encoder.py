"""The image pieces of the world model: the random-shift crop."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mvd_pipeline.models.encoder import random_shift, sequence_shift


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


def test_sequence_shift_holds_one_offset_per_sequence_and_view_over_its_steps():
    b, t, k, pad = 3, 5, 2, 4
    frames = torch.rand(b, 1, k, 3, 16, 16).expand(b, t, k, 3, 16, 16)  # a still scene in every sequence
    torch.manual_seed(0)
    shift = sequence_shift(b, t, k, pad)
    crops = random_shift(frames.reshape(b * t * k, 3, 16, 16), pad, shift).reshape(b, t, k, 3, 16, 16)
    assert torch.equal(crops, crops[:, :1].expand_as(crops))  # the same crop at every step
    offsets = shift.reshape(b, t, k, 2)[:, 0]
    assert len({tuple(o) for o in offsets.reshape(-1, 2).tolist()}) > 1  # but not across sequences and views
    assert offsets.abs().max() <= pad
    per_image = random_shift(frames.reshape(b * t * k, 3, 16, 16), pad).reshape(b, t, k, 3, 16, 16)
    assert not torch.equal(per_image, per_image[:, :1].expand_as(per_image))  # the default differs per image


def test_unknown_crop_shift_in_a_recipe_is_a_user_error():
    from helpers_models import tiny_config

    from mvd_pipeline.errors import UserError
    from mvd_pipeline.models import build_agent

    config = tiny_config()
    config.world_model.crop_shift = "frame"
    with pytest.raises(UserError, match="crop_shift 'frame'; known: image, sequence"):
        build_agent("mvdreamingv2", 2, 2, 16, config)


def test_without_crops_the_images_are_encoded_once_and_the_loss_is_the_two_pass_one(monkeypatch):
    from helpers_models import random_batch, tiny_config

    from mvd_pipeline.models import build_agent, world_model

    batch = random_batch(v=2)

    def loss_and_grads(crop_pad):
        config = tiny_config()
        config.world_model.crop_pad = crop_pad
        torch.manual_seed(0)
        wm = build_agent("mvdreamingv2", 2, 2, 16, config).world_model
        calls = []
        wm.encoder.register_forward_hook(lambda module, inputs, output: calls.append(inputs[0].shape[0]))
        torch.manual_seed(1)
        loss = wm.loss(batch)[0]
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in wm.encoder.parameters()], sum(calls)

    once, grads_once, encoded_once = loss_and_grads(0)
    monkeypatch.setattr(world_model, "random_shift", lambda x, pad, shift=None: x)  # a crop that moves nothing
    twice, grads_twice, encoded_twice = loss_and_grads(1)
    images = batch["images"].shape[0] * batch["images"].shape[1] * 2  # sequences x steps x views
    assert (encoded_once, encoded_twice) == (images, 2 * images)
    torch.testing.assert_close(once, twice)
    for a, b in zip(grads_once, grads_twice, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
