"""On real reacher_blind frames (rendered here), a freshly built learn_small mvdreamingv2 reads the image.

The failure this guards against (issue 25): with PyTorch's default initialisation the posterior's image
term was 20x smaller than its h term, so the NCE's anchor carried almost nothing of x_t and the loss sat
at chance for hundreds of updates on reacher, whose arm is two pixels wide.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch

from mvd_pipeline.config import load_recipe
from mvd_pipeline.envs import make_env
from mvd_pipeline.models import Learner, build_agent
from mvd_pipeline.runs.diagnostics import posterior_image_share
from mvd_pipeline.stages.policies import make_policy
from mvd_pipeline.stages.rollout import play_episode

SEQUENCES, STEPS = 4, 16


@pytest.fixture(scope="module")
def reacher_batch() -> dict:
    return reacher_frames()


def reacher_frames() -> dict:
    """SEQUENCES noisy-expert episodes of STEPS steps, as the sampler lays them out (action = a_{t-1})."""
    env = make_env("reacher_blind", episode_steps=STEPS)
    try:
        policy = make_policy("expert", env, noise=0.5, random_segments=0.5)
        episodes = [play_episode(env, policy, seed=seed) for seed in range(SEQUENCES)]
    finally:
        env.close()
    images = np.stack([np.stack([e.images[v] for v in env.views], 1) for e in episodes])  # (B, T, V, H, W, 3)
    actions = np.stack([e.action for e in episodes])
    action = np.concatenate([np.zeros_like(actions[:, :1]), actions[:, :-1]], 1)
    is_first = torch.zeros(SEQUENCES, STEPS, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "images": torch.from_numpy(images).permute(0, 1, 2, 5, 3, 4).contiguous(),
        "action": torch.from_numpy(action).float(),
        "reward": torch.from_numpy(np.stack([e.reward for e in episodes])).float(),
        "is_first": is_first,
    }


def fresh_agent(batch: dict, **agent):
    torch.manual_seed(0)
    config = dataclasses.replace(load_recipe("learn_small").agent, bf16=False, **agent)
    views, action_dim = batch["images"].shape[2], batch["action"].shape[-1]
    return build_agent("mvdreamingv2", views, action_dim, batch["images"].shape[-1], config)


def test_a_fresh_posterior_reads_the_image_not_only_h(reacher_batch):
    # measured 0.20 with the default (Glorot) init and 0.045 with PyTorch's own
    assert posterior_image_share(fresh_agent(reacher_batch), reacher_batch) > 0.1
    assert posterior_image_share(fresh_agent(reacher_batch, init="torch"), reacher_batch) < 0.1


def nce_after(batch: dict, updates: int) -> tuple[float, float]:
    """(NCE on `batch` after `updates` world-model updates on it, chance: log of the candidates less one)."""
    learner = Learner(fresh_agent(batch))
    for _ in range(updates):
        _, metrics = learner.train_world_model(batch)
    b, t, v = batch["images"].shape[:3]
    return float(metrics["nce"].detach()), math.log(b * t * v - v + 1)


def test_a_few_dozen_updates_on_reacher_frames_leave_the_nce_chance(reacher_batch):
    # measured 4.41 against chance 4.84 after 40 (4.56 with PyTorch's init); it sat at chance for
    # hundreds of updates on the learn_small batch before (issue 25)
    nce, chance = nce_after(reacher_batch, 40)
    assert nce < chance - 0.2, (nce, chance)
    # frames all alike give the crops one embedding, so no anchor can tell them apart: the bound can fail
    blank = {**reacher_batch, "images": torch.zeros_like(reacher_batch["images"])}
    nce, chance = nce_after(blank, 10)
    assert nce > chance - 0.01, (nce, chance)


def warm_start(batch: dict, updates: int) -> tuple[Learner, dict[str, float]]:
    world_model = dataclasses.replace(load_recipe("learn_small").agent.world_model, nce_sequence_scale=1.0)
    learner = Learner(fresh_agent(batch, world_model=world_model))
    for _ in range(updates):
        metrics = learner.train_encoder(batch)
    return learner, metrics


def test_the_encoder_warm_start_tells_reacher_frames_apart_and_moves_only_the_encoder(reacher_batch):
    # train.encoder_warmup: the embeddings' InfoNCE alone. Within a sequence the target and the scene are
    # constant, so telling its steps apart takes the arm. Chance: a positive against the other 15 steps'
    # 2 views. Measured 3.29 after 40 updates (chance 3.43); frames all alike stay at 3.434.
    chance = math.log(2 * (STEPS - 1) + 1)
    learner, metrics = warm_start(reacher_batch, 40)
    assert metrics["warmup_nce_within_sequence"] < chance - 0.1, (metrics, chance)
    fresh = fresh_agent(reacher_batch, world_model=learner.agent.config.world_model).state_dict()
    moved = {name for name, p in learner.agent.state_dict().items() if not torch.equal(p, fresh[name])}
    assert all(n.startswith(("world_model.encoder.", "world_model.contrastive_head.embed_proj.")) for n in moved), moved
    assert any(n.startswith("world_model.encoder.") for n in moved), moved
    # frames all alike cannot be told apart: the bound can fail
    blank = {**reacher_batch, "images": torch.zeros_like(reacher_batch["images"])}
    _, metrics = warm_start(blank, 40)
    assert metrics["warmup_nce_within_sequence"] > chance - 0.01, (metrics, chance)
