import math

import torch

from mvd_pipeline.models.objectives import (
    ContrastiveHead,
    image_log_loss,
    multiview_info_nce,
    neighbours,
    other_sequences,
)


def reference_nce(anchors, targets, mask=None):
    """Brute-force multi-view InfoNCE from the definition: positives of anchor i are targets[i, v]
    for every present view v; negatives are targets[j, v'] for every j != i and present v'."""
    n, v, p = targets.shape
    mask = torch.ones(n, v, dtype=torch.bool) if mask is None else mask
    losses = []
    for i in range(n):
        negatives = [anchors[i] @ targets[j, w] / p**0.5 for j in range(n) for w in range(v) if j != i and mask[j, w]]
        terms = []
        for w in range(v):
            if not mask[i, w]:
                continue
            pos = anchors[i] @ targets[i, w] / p**0.5
            terms.append(-pos + torch.logsumexp(torch.stack([pos] + negatives), 0))
        losses.append(torch.stack(terms).mean())
    return torch.stack(losses).mean()


def test_info_nce_lower_when_embeddings_match_than_when_shuffled():
    g = torch.Generator().manual_seed(0)
    states = torch.randn(32, 16, generator=g) * 3
    matched = states[:, None, :].repeat(1, 2, 1) + 0.1 * torch.randn(32, 2, 16, generator=g)
    shuffled = matched[torch.randperm(32, generator=g)]
    good, acc_good = multiview_info_nce(states[None], matched)
    bad, acc_bad = multiview_info_nce(states[None], shuffled)
    assert good.item() < bad.item() - 1.0
    assert acc_good.item() > 0.9 and acc_bad.item() < 0.3


def test_multiview_positive_set_is_same_time_any_view():
    g = torch.Generator().manual_seed(1)
    anchors, targets = torch.randn(6, 8, generator=g), torch.randn(6, 3, 8, generator=g)
    loss, _ = multiview_info_nce(anchors[None], targets)
    torch.testing.assert_close(loss[0], reference_nce(anchors, targets))
    mask = torch.rand(6, 3, generator=g) > 0.4
    mask[:, 0] = True
    loss, _ = multiview_info_nce(anchors[None], targets, mask)
    torch.testing.assert_close(loss[0], reference_nce(anchors, targets, mask))


def test_single_view_is_standard_info_nce():
    g = torch.Generator().manual_seed(2)
    anchors, targets = torch.randn(10, 8, generator=g), torch.randn(10, 1, 8, generator=g)
    loss, _ = multiview_info_nce(anchors[None], targets)
    scores = anchors @ targets[:, 0].T / 8**0.5
    torch.testing.assert_close(loss[0], torch.nn.functional.cross_entropy(scores, torch.arange(10)))


def test_info_nce_invariant_to_view_order():
    g = torch.Generator().manual_seed(3)
    anchors, targets = torch.randn(2, 12, 8, generator=g), torch.randn(12, 3, 8, generator=g)
    mask = torch.rand(12, 3, generator=g) > 0.3
    mask[:, 1] = True
    perm = torch.tensor([2, 0, 1])
    a, acc_a = multiview_info_nce(anchors, targets, mask)
    b, acc_b = multiview_info_nce(anchors, targets[:, perm], mask[:, perm])
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(acc_a, acc_b)


def test_standardized_nce_sees_through_a_shared_offset_and_per_feature_scale():
    # Frames that differ in a few pixels give embeddings = a large common part + a small varying one.
    # Standardised, the loss is that of the varying part alone, whatever the offset and the per-feature
    # scale (missing targets and invalid anchors count in no statistic); raw, it sits near chance.
    g = torch.Generator().manual_seed(4)
    anchors, targets = torch.randn(2, 24, 8, generator=g), torch.randn(24, 2, 8, generator=g)
    targets = targets + anchors[0, :, None, :]  # positives correlate with the anchors
    mask = torch.rand(24, 2, generator=g) > 0.3
    mask[:, 0] = True
    valid = torch.rand(2, 24, generator=g) > 0.2
    scale, offset = torch.rand(8, generator=g) * 1e-2 + 1e-3, torch.randn(8, generator=g) * 50

    def loss(a, t, standardize):
        return multiview_info_nce(a, t, mask, valid, standardize=standardize)[0]

    reference = loss(anchors, targets, True)
    squeezed = loss(anchors * scale + offset, targets * scale - offset, True)
    torch.testing.assert_close(squeezed, reference, rtol=1e-3, atol=1e-3)
    assert reference[0] < math.log(24 * 2) - 0.5  # the varying part is informative (k = 0 correlates)
    raw = loss(anchors * scale + offset, targets * scale - offset, False)
    assert raw[0] - reference[0] > 0.5  # unstandardised, the offset and the tiny scale drown it
    # what lies outside the masks changes nothing
    targets_moved, anchors_moved = targets.clone(), anchors.clone()
    targets_moved[~mask] = 1e3
    anchors_moved[~valid] = -1e3
    torch.testing.assert_close(loss(anchors_moved, targets_moved, True), reference)


def _head_inputs(k: int):
    torch.manual_seed(0)
    head = ContrastiveHead(feat_dim=10, embed_dim=7, action_dim=2, dim=6, overshooting=k)
    feat = torch.randn(3, 5, 10, requires_grad=True)
    embed = torch.randn(3, 5, 2, 7)
    action = torch.randn(3, 5, 2)
    is_first = torch.zeros(3, 5, dtype=torch.bool)
    is_first[:, 0] = True
    return head, feat, embed, action, is_first


def test_overshooting_k0_equals_one_step_loss():
    head, feat, embed, action, is_first = _head_inputs(0)
    loss, _ = head.loss(feat, embed, action, is_first)
    assert loss.shape == (1,)
    states = head.state_proj(feat).reshape(1, 15, -1)
    targets = head.embed_proj(embed).reshape(15, 2, -1)
    torch.testing.assert_close(loss, multiview_info_nce(states, targets)[0])
    # the one-step term does not depend on how far one overshoots
    head3 = ContrastiveHead(10, 7, 2, 6, overshooting=3)
    head3.load_state_dict(head.state_dict())
    torch.testing.assert_close(head3.loss(feat, embed, action, is_first)[0][0], loss[0])


def test_overshooting_adds_terms_with_gradients():
    head, feat, embed, action, is_first = _head_inputs(2)
    loss, accuracy = head.loss(feat, embed, action, is_first)
    assert loss.shape == (3,) and accuracy.shape == (3,)
    loss[1:].sum().backward()
    assert head.dyn_state.weight.grad.abs().sum() > 0
    assert head.dyn_action.weight.grad.abs().sum() > 0
    assert feat.grad.abs().sum() > 0


def test_overshooting_skips_predictions_across_episode_starts():
    head, feat, embed, action, is_first = _head_inputs(2)
    is_first[:, 3] = True
    _, valid = head.overshoot(head.state_proj(feat), action, is_first)
    # k = 1 at t: valid iff t >= 1 and t is not an episode start
    assert valid[1, 0].tolist() == [False, True, True, False, True]
    # k = 2 at t: valid iff t >= 2 and no start in (t-2, t]
    assert valid[2, 0].tolist() == [False, False, True, False, False]


def test_image_loss_leaves_missing_views_out():
    pred, target = torch.zeros(4, 6, 8, 8), torch.zeros(4, 6, 8, 8)
    target[:, 3:] = 1.0  # view 2 is all wrong
    mask = torch.tensor([[True, False]] * 4)
    assert image_log_loss(pred, target, 2, mask).item() == 0.0
    assert image_log_loss(pred, target, 2).item() == 0.5 * 3 * 64


def test_expert_posteriors_fuse_to_the_filtered_posterior():
    """The batched per-view posteriors (for the per-view NCE) are the ones the filtering loop fused."""
    from helpers_models import random_batch, tiny_config

    from mvd_pipeline.models import build_agent

    torch.manual_seed(0)
    for method in ("mvdreaming", "mvdreamingv2"):
        wm = build_agent(method, 2, 2, 16, tiny_config()).world_model
        batch = random_batch(v=2)
        embed = wm.encoder(wm.encoder_input(batch["images"], None)).reshape(2, 4, 2, -1)
        h, _, post, _ = wm.rssm.observe(embed, batch["action"], batch["is_first"])
        experts = wm.rssm.expert_posteriors(h, embed)
        for fused, ours in zip(post, wm.rssm.latent.fuse(experts, None)):
            torch.testing.assert_close(fused, ours)


def test_per_view_anchor_scores_each_view_against_the_others():
    """Per-view NCE: view v's state must find view w != v at its step; its own crop does not count."""
    from mvd_pipeline.models.objectives import ContrastiveHead

    torch.manual_seed(0)
    head = ContrastiveHead(feat_dim=6, embed_dim=6, action_dim=1, dim=6, overshooting=0)
    with torch.no_grad():
        head.state_proj.weight.copy_(torch.eye(6) * 20)
        head.embed_proj.weight.copy_(torch.eye(6) * 20)
        head.state_proj.bias.zero_()
        head.embed_proj.bias.zero_()
    codes = torch.nn.functional.one_hot(torch.arange(6), 6).float().reshape(1, 3, 2, 6)  # (B, T, V, 6)
    # each view's state matches the OTHER view's crop at its step: low loss, perfect accuracy
    swapped = codes.flip(2)
    loss, accuracy = head.per_view_loss(swapped, codes)
    assert accuracy == 1.0 and loss < 0.01
    # each view's state matches only its OWN crop: the other view is the positive, so it fails
    loss_own, accuracy_own = head.per_view_loss(codes, codes)
    assert accuracy_own == 0.0 and loss_own > 1.5  # log 5: the positive scores no better than 4 negatives


def test_every_nce_anchor_trains(tmp_path):
    from helpers_models import random_batch, tiny_config

    from mvd_pipeline.models import Learner, build_agent

    for anchor in ("fused", "per_view", "both"):
        config = tiny_config()
        config.world_model.nce_anchor = anchor
        learner = Learner(build_agent("mvdreamingv2", 2, 2, 16, config))
        metrics = learner.update(random_batch(v=2))
        assert ("nce_per_view" in metrics) == (anchor != "fused")
        assert all(math.isfinite(v) for v in metrics.values())


def test_neighbours_are_the_same_sequence_within_the_window():
    near = neighbours(2, 5, 2)  # steps (b, t) flattened as b * 5 + t
    assert near.shape == (10, 10) and not near.diagonal().any()
    assert near[2].nonzero().flatten().tolist() == [0, 1, 3, 4]  # (0, 2): t = 0..4 but itself
    assert near[5].nonzero().flatten().tolist() == [6, 7]  # (1, 0): only its own sequence, ahead
    assert not near[:5, 5:].any() and not near[5:, :5].any()
    assert neighbours(2, 5, 0) is None


def test_excluded_neighbours_are_no_negatives_and_other_steps_still_are():
    g = torch.Generator().manual_seed(7)
    anchors, targets = torch.randn(1, 8, 6, generator=g), torch.randn(8, 2, 6, generator=g)
    only_first = torch.zeros(1, 8, dtype=torch.bool)
    only_first[0, 0] = True  # score anchor (0, 0) alone

    def loss(t, window):
        return multiview_info_nce(anchors, t, anchor_valid=only_first, excluded=neighbours(2, 4, window))[0].item()

    def boosted(step):  # that step's embeddings made a hard negative of anchor 0
        t = targets.clone()
        t[step] += 10 * anchors[0, 0]
        return t

    base = loss(targets, 1)
    assert loss(boosted(1), 1) == base  # step 1 is anchor 0's neighbour: no negative
    assert loss(boosted(1), 0) > loss(targets, 0) + 5  # it is one without the window
    assert loss(boosted(2), 1) > base + 5  # step 2 lies outside the window: still a negative
    assert loss(boosted(4), 1) > base + 5  # another sequence's first step is never excluded


def test_a_temperature_scores_by_cosine_so_the_scale_of_the_projections_does_not_matter():
    g = torch.Generator().manual_seed(8)
    anchors, targets = torch.randn(1, 12, 6, generator=g), torch.randn(12, 2, 6, generator=g)
    cosine, _ = multiview_info_nce(anchors, targets, temperature=0.1)
    scaled, _ = multiview_info_nce(10 * anchors, 3 * targets, temperature=0.1)
    torch.testing.assert_close(cosine, scaled)
    unit_a, unit_t = torch.nn.functional.normalize(anchors, dim=-1), torch.nn.functional.normalize(targets, dim=-1)
    # the same as Dreaming's dot-product score of unit vectors, sharpened by 1 / temperature
    by_dot, _ = multiview_info_nce(unit_a * (6**0.5 / 0.1) ** 0.5, unit_t * (6**0.5 / 0.1) ** 0.5)
    torch.testing.assert_close(cosine, by_dot)
    plain, _ = multiview_info_nce(anchors, targets)
    plain_scaled, _ = multiview_info_nce(10 * anchors, 3 * targets)
    assert abs(plain_scaled.item() - plain.item()) > 0.5  # without it, the scale does matter


def test_within_sequence_negatives_ask_for_what_moves_not_for_what_an_episode_keeps():
    # Embeddings = a code constant over each sequence (a reacher's target) in dims 0-3 plus a code that
    # changes every step (the arm) in dims 4-11. An anchor holding only the constant code solves the
    # batch's NCE but not the within-sequence one, which stays exactly at its chance, log(2T - 1).
    b, t, v, p = 4, 8, 2, 12
    episode = torch.zeros(b, 1, p)
    episode[:, 0, :4] = 6 * torch.eye(b)
    moving = torch.zeros(b, t, p)
    moving[:, :, 4:] = 6 * torch.eye(t)
    targets = (episode + moving).reshape(b * t, 1, p).expand(-1, v, -1)
    within = other_sequences(b, t)
    assert within.shape == (b * t, b * t) and not within[:t, :t].any() and within[:t, t:].all()

    def nce(anchors, excluded=None):
        return multiview_info_nce(anchors.reshape(1, b * t, p), targets, excluded=excluded)[0].item()

    constant = episode.expand(b, t, p)
    # the batch's NCE is solved as far as the episode goes: the other sequences no longer count
    assert nce(constant) < math.log(2 * t - 1) + 0.01 < math.log(2 * b * t - 1) - 1
    assert abs(nce(constant, within) - math.log(2 * t - 1)) < 1e-5
    assert nce(moving, within) < 0.01  # only the moving part helps within a sequence


def test_the_within_sequence_term_is_added_with_its_weight_and_a_negative_weight_is_refused():
    import pytest
    from helpers_models import random_batch, tiny_config

    from mvd_pipeline.errors import UserError
    from mvd_pipeline.models import build_agent

    batch = random_batch(v=2)
    losses = {}
    for scale in (0.0, 0.5):
        config = tiny_config()
        config.world_model.nce_sequence_scale = scale
        torch.manual_seed(0)
        agent = build_agent("mvdreamingv2", 2, 2, 16, config)
        torch.manual_seed(1)  # the same crops and samples
        _, metrics, _, _ = agent.world_model.loss(batch)
        losses[scale] = metrics
    assert "nce_within_sequence" not in losses[0.0]
    within = losses[0.5]["nce_within_sequence"]
    assert 0 < within < math.log(2 * batch["action"].shape[1] - 1) + 1
    torch.testing.assert_close(losses[0.5]["nce"], losses[0.0]["nce"])
    assert losses[0.5]["nce_loss"] > losses[0.0]["nce_loss"] + 0.5 * within - 1e-4
    config = tiny_config()
    config.world_model.nce_sequence_scale = -1.0
    with pytest.raises(UserError, match="nce_sequence_scale"):
        build_agent("mvdreamingv2", 2, 2, 16, config)
