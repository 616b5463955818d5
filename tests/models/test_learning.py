"""Every method learns from images: on synthetic two-view sequences (tests/models/helpers_synthetic.py) a
tiny model of each of the six methods, trained 200 updates, predicts an image-dependent
reward on unseen sequences far better than its mean, and the contrastive methods retrieve the right
time step far above chance. A model shown black images must fail the same check, so the check can
fail; a sampler that ignores its probabilities (every categorical sample class 0) fails it too.
"""

import time

import pytest
import torch
from helpers_synthetic import SIZE, circle_batch

from mvd_pipeline.models import METHODS, AgentConfig, BehaviorConfig, Learner, WorldModelConfig, build_agent
from mvd_pipeline.models.objectives import standardize_features

B, T = 16, 16
UPDATES = 200  # at 300 the margins were the same (mvdreamingv2: reward ratio 0.095 against 0.103, 7x chance against 9x)
HELD_OUT = 8  # sequences; retrieval among 128 steps (many more would hold indistinguishable frames)


def tiny_learner(method: str, **world_model) -> Learner:
    sizes = dict(
        deter=48,
        hidden=48,
        stoch=12,
        classes=8,
        cnn_depth=8,
        mlp_units=48,
        mlp_layers=1,
        contrastive_dim=32,
        overshooting=1,
        crop_pad=1,
        lr=2e-3,
        probe_decoder=False,
    )
    wm = WorldModelConfig(**{**sizes, **world_model})
    config = AgentConfig(world_model=wm, behavior=BehaviorConfig(horizon=2, mlp_units=16, mlp_layers=1))
    return Learner(build_agent(method, 2, 1, SIZE, config))


def train_and_score(method: str, blank: bool = False, updates: int = UPDATES, **world_model) -> dict:
    torch.manual_seed(0)
    learner = tiny_learner(method, **world_model)
    g = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for _ in range(updates):
        learner.train_world_model(circle_batch(g, B, T, blank=blank))
    seconds = time.perf_counter() - start
    agent = learner.agent
    agent.eval()
    b = HELD_OUT
    held_out = circle_batch(torch.Generator().manual_seed(123), b, T, blank=blank)
    wm = agent.world_model
    with torch.no_grad():
        embed = wm.encoder(wm.encoder_input(held_out["images"], None)).reshape(b, T, wm.experts, -1)
        h, z, _, _ = wm.rssm.observe(embed, held_out["action"], held_out["is_first"], sample=False)
        feat = wm.feat(h, z)
        predicted = wm.reward(feat)
    reward = held_out["reward"]
    mean_error = (reward - reward.mean()).square().mean()
    out = {"reward_ratio": float((predicted - reward).square().mean() / mean_error), "seconds": seconds}
    if wm.contrastive_head is not None:
        # retrieval: the filtered state scored against every step's (uncropped) view embeddings
        with torch.no_grad():
            head = wm.contrastive_head
            anchors = head.state_proj(feat).reshape(b * T, -1)
            targets = head.embed_proj(embed).reshape(b * T * wm.experts, -1)
            if head.standardize:  # scored as training scores them (world_model.nce_standardize)
                anchors, targets = (standardize_features(x, None, dim=0) for x in (anchors, targets))
            best_step = (anchors @ targets.T).argmax(-1) // wm.experts
        out["retrieval"] = float((best_step == torch.arange(b * T)).float().mean())
        out["chance"] = 1.0 / (b * T)
    print(method, "blank" if blank else "", {k: round(v, 4) for k, v in out.items()})
    return out


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_learns_an_image_dependent_reward(method):
    score = train_and_score(method)
    assert score["reward_ratio"] < 0.15, score
    if "retrieval" in score:
        # measured 9-41x chance, reward ratio at most 0.103 (mvdreamingv2 and mvdreaming the weakest, 9-11x,
        # with one torch thread or two)
        assert score["retrieval"] > 3 * score["chance"], score


@pytest.mark.slow  # beyond the six methods' check, which the fast suite keeps
@pytest.mark.parametrize("method", ["mvdreamingv2", "dreamingv2"])
def test_contrastive_methods_learn_with_standardized_nce_scores(method):
    # world_model.nce_standardize, the setting of the reacher learning check
    score = train_and_score(method, nce_standardize=True)
    assert score["reward_ratio"] < 0.15, score
    assert score["retrieval"] > 3 * score["chance"], score


def test_a_model_that_cannot_see_fails_the_check():
    score = train_and_score("mvdreamingv2", blank=True)
    assert score["reward_ratio"] > 0.5, score


@pytest.mark.slow
def test_product_fusion_learns_an_image_dependent_reward():
    # world_model.categorical_fusion = product: the views' class probabilities multiplied, not averaged
    score = train_and_score("mvdreamingv2", categorical_fusion="product")
    assert score["reward_ratio"] < 0.15, score
    assert score["retrieval"] > 3 * score["chance"], score


@pytest.mark.slow
def test_an_ema_target_encoder_learns_an_image_dependent_reward():
    # world_model.nce_target = ema: the crops' encoder is a moving average with no gradient (CURL);
    # measured reward ratio 0.12, retrieval 7x chance
    score = train_and_score("mvdreamingv2", nce_target="ema")
    assert score["reward_ratio"] < 0.15, score
    assert score["retrieval"] > 3 * score["chance"], score
