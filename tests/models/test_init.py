"""agent.init: DreamerV2's Glorot-uniform weights with zero biases by default, PyTorch's own on request."""

import math

import pytest
import torch
from helpers_models import tiny_config
from torch import nn

from mvd_pipeline.errors import UserError
from mvd_pipeline.models import build_agent

LAYERS = (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)


def layers(agent):
    return [m for m in agent.modules() if isinstance(m, LAYERS) and not getattr(m, "keep_init", False)]


def test_glorot_layers_have_zero_biases_and_the_glorot_bound():
    torch.manual_seed(0)
    agent = build_agent("mvdreamingv2", 2, 3, 16, tiny_config())
    for layer in layers(agent):
        fan_in, fan_out = nn.init._calculate_fan_in_and_fan_out(layer.weight)
        bound = math.sqrt(6.0 / (fan_in + fan_out))
        assert layer.weight.abs().max() <= bound
        assert layer.weight.abs().max() > 0.8 * bound  # uniform over the whole range, not a narrower one
        if layer.bias is not None:
            assert not layer.bias.any()


def test_torch_init_keeps_pytorchs_defaults():
    torch.manual_seed(0)
    agent = build_agent("mvdreamingv2", 2, 3, 16, tiny_config(init="torch"))
    assert any(layer.bias is not None and layer.bias.any() for layer in layers(agent))  # uniform biases


@pytest.mark.parametrize("init", ["glorot", "torch"])
def test_contrastive_dynamics_start_as_identity_and_the_target_critic_as_the_critic(init):
    agent = build_agent("mvdreamingv2", 2, 3, 16, tiny_config(init=init))
    head = agent.world_model.contrastive_head
    torch.testing.assert_close(head.dyn_state.weight, torch.eye(head.dyn_state.weight.shape[0]))
    assert not head.dyn_action.weight.any() and not head.dyn_action.bias.any()
    behavior = agent.behavior
    for mine, target in zip(behavior.critic.parameters(), behavior.target_critic.parameters()):
        torch.testing.assert_close(mine, target)


def test_unknown_init_is_a_one_line_error():
    with pytest.raises(UserError, match="unknown agent.init 'xavier'; known: glorot, torch"):
        build_agent("dreamerv2", 1, 2, 16, tiny_config(init="xavier"))


def test_embed_norm_gives_every_image_a_unit_scale_embedding():
    from mvd_pipeline.models.encoder import ConvEncoder

    images = torch.rand(5, 3, 16, 16, generator=torch.Generator().manual_seed(0)) - 0.5
    images[0] *= 0.01  # a nearly flat image
    spreads = {}
    for out_norm in (False, True):
        torch.manual_seed(0)
        embed = ConvEncoder(3, 8, 16, "elu", False, out_norm=out_norm)(images)
        spreads[out_norm] = (embed - embed.mean(-1, keepdim=True)).std(-1)
    assert spreads[False][0] < 0.7 * spreads[False][1:].min()  # its embedding varies less over features
    assert ((spreads[True] > 0.85) & (spreads[True] < 1.01)).all()  # normalised: all about 1 (LayerNorm eps)
