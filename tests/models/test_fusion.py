import pytest
import torch

from mvd_pipeline.errors import UserError
from mvd_pipeline.models.fusion import fuse_categorical_experts, fuse_gaussian_experts
from mvd_pipeline.models.rssm import CategoricalLatent, GaussianLatent


def test_gaussian_closed_form_on_hand_made_numbers():
    # precisions 1 and 1/4: var = 1 / 1.25 = 0.8, mean = (1 * 1 + 3 / 4) / 1.25 = 1.4
    mean = torch.tensor([[1.0], [3.0]])
    std = torch.tensor([[1.0], [2.0]])
    m, s = fuse_gaussian_experts(mean, std)
    assert m.item() == pytest.approx(1.4, abs=1e-6)
    assert s.item() ** 2 == pytest.approx(0.8, abs=1e-6)


def test_identical_experts_halve_the_variance():
    mean = torch.randn(5, 1, 7).expand(5, 2, 7)
    std = torch.rand(5, 1, 7).add(0.1).expand(5, 2, 7)
    m, s = fuse_gaussian_experts(mean, std)
    torch.testing.assert_close(m, mean[:, 0])
    torch.testing.assert_close(s**2, std[:, 0] ** 2 / 2)


def test_expert_with_huge_std_barely_moves_the_mean():
    mean = torch.tensor([[0.5, -1.0], [100.0, 100.0]])
    std = torch.tensor([[0.3, 0.3], [1e6, 1e6]])
    m, s = fuse_gaussian_experts(mean, std)
    torch.testing.assert_close(m, mean[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(s, std[0], rtol=1e-6, atol=0)


def test_gaussian_masking_equals_fusing_without_the_view():
    g = torch.Generator().manual_seed(0)
    mean, std = torch.randn(4, 3, 6, generator=g), torch.rand(4, 3, 6, generator=g) + 0.1
    mask = torch.tensor([[True, False, True]] * 4)
    m, s = fuse_gaussian_experts(mean, std, mask)
    m2, s2 = fuse_gaussian_experts(mean[:, [0, 2]], std[:, [0, 2]])
    torch.testing.assert_close(m, m2)
    torch.testing.assert_close(s, s2)
    # one view left: the fusion is that view
    m1, s1 = fuse_gaussian_experts(mean, std, torch.tensor([[False, True, False]] * 4))
    torch.testing.assert_close(m1, mean[:, 1])
    torch.testing.assert_close(s1, std[:, 1])


def test_gaussian_gradients_finite_near_the_std_floor():
    raw = torch.full((2, 3, 4), -30.0, requires_grad=True)  # softplus(raw) ~ 0: std at the floor
    mean = torch.randn(2, 3, 4, requires_grad=True)
    latent = GaussianLatent(4, min_std=0.1)
    m_v, s_v = latent.stats(torch.cat([mean, raw], -1))
    m, s = fuse_gaussian_experts(m_v, s_v, torch.tensor([[True, True, False]] * 2))
    (m.sum() + s.log().sum()).backward()
    assert torch.isfinite(raw.grad).all() and torch.isfinite(mean.grad).all()
    # and with stds far below any floor
    std = torch.full((3, 4), 1e-8, requires_grad=True)
    m, s = fuse_gaussian_experts(torch.randn(3, 4), std)
    (m.sum() + s.sum()).backward()
    assert torch.isfinite(std.grad).all() and torch.isfinite(s).all()


def test_no_view_present_is_a_user_error():
    with pytest.raises(UserError, match="at least one"):
        fuse_gaussian_experts(torch.zeros(2, 2, 3), torch.ones(2, 2, 3), torch.tensor([[True, False], [False, False]]))
    with pytest.raises(UserError, match="at least one"):
        fuse_categorical_experts(torch.full((2, 2, 3, 4), 0.25), torch.tensor([[False, False], [True, True]]))


def test_categorical_fusion_sums_to_one_and_masks():
    g = torch.Generator().manual_seed(1)
    probs = torch.softmax(torch.randn(5, 3, 8, 4, generator=g), -1)
    fused = fuse_categorical_experts(probs)
    torch.testing.assert_close(fused.sum(-1), torch.ones(5, 8))
    torch.testing.assert_close(fused, probs.mean(1))
    mask = torch.tensor([[True, False, True]] * 5)
    masked = fuse_categorical_experts(probs, mask)
    torch.testing.assert_close(masked, probs[:, [0, 2]].mean(1))
    torch.testing.assert_close(masked.sum(-1), torch.ones(5, 8))


def test_categorical_straight_through_gradients_are_non_zero():
    latent = CategoricalLatent(stoch=4, classes=5, unimix=0.01)
    logits = torch.randn(3, 2, 20, requires_grad=True)
    (probs,) = latent.fuse(latent.stats(logits), None)
    sample = latent.sample((probs,))
    assert sample.shape == (3, 20)
    # forward value is one-hot
    torch.testing.assert_close(sample.detach().reshape(3, 4, 5).sum(-1), torch.ones(3, 4))
    assert ((sample.detach() - sample.detach().round()).abs() < 1e-6).all()
    (sample * torch.randn(3, 20)).sum().backward()
    assert logits.grad.abs().sum() > 0


def test_categorical_product_is_the_normalised_product_and_masks():
    g = torch.Generator().manual_seed(2)
    probs = torch.softmax(torch.randn(5, 3, 8, 4, generator=g), -1)
    fused = fuse_categorical_experts(probs, rule="product")
    product = probs.prod(1)
    torch.testing.assert_close(fused, product / product.sum(-1, keepdim=True))
    mask = torch.tensor([[True, False, True]] * 5)
    masked = fuse_categorical_experts(probs, mask, rule="product")
    pair = probs[:, 0] * probs[:, 2]
    torch.testing.assert_close(masked, pair / pair.sum(-1, keepdim=True))
    # one camera alone is that camera's own posterior, under either rule
    alone = torch.tensor([[False, True, False]] * 5)
    for rule in ("mean", "product"):
        torch.testing.assert_close(fuse_categorical_experts(probs, alone, rule=rule), probs[:, 1])


def test_categorical_product_keeps_what_one_view_alone_sees():
    # View 0 is sure of class 2; view 1 cannot see the thing (uniform): the product keeps view 0's
    # belief, the paper's mean halves it.
    sure = torch.tensor([0.01, 0.01, 0.97, 0.01])
    probs = torch.stack([sure, torch.full((4,), 0.25)])[None, :, None]  # (1, V=2, N=1, C=4)
    torch.testing.assert_close(fuse_categorical_experts(probs, rule="product")[0, 0], sure)
    assert fuse_categorical_experts(probs, rule="mean")[0, 0, 2] < 0.62


def test_unknown_categorical_fusion_rule_is_named():
    with pytest.raises(ValueError, match="product"):
        fuse_categorical_experts(torch.full((1, 2, 3, 4), 0.25), rule="geometric")


def test_unknown_fusion_rule_in_a_recipe_is_a_user_error():
    from helpers_models import tiny_config

    from mvd_pipeline.models import build_agent

    config = tiny_config()
    config.world_model.categorical_fusion = "geometric"
    with pytest.raises(UserError, match="categorical_fusion 'geometric'; known: mean, product"):
        build_agent("mvdreamingv2", 2, 2, 16, config)
