"""PoE learning test on synthetic two-view data (helpers_synthetic.py): a dot moving on a circle,
view 1 shows only its x coordinate (a vertical bar), view 2 only its y coordinate (a horizontal bar). A tiny Multi-View
Dreaming model must learn a shared state: from view 1 alone (view 2 masked out of the fusion) the
filtered state retrieves the same time step among the view-2 embeddings of the batch far above
chance, and the fused posterior is more certain than either single-view posterior.

Training uses view dropout (each view left out of the fusion for half of the sequences, while the
NCE targets keep both views): without it nothing ever asks the view-1 expert alone to carry y.
Crops are off: a 1-pixel shift of a 16-pixel image is as large as the signal.
"""

import time

import pytest
import torch
from helpers_synthetic import SIZE, circle_batch

from mvd_pipeline.models import AgentConfig, BehaviorConfig, Learner, WorldModelConfig, build_agent

pytestmark = pytest.mark.slow  # hundreds of world-model updates

B, T = 16, 16


def filtered(agent, batch, mask):
    wm = agent.world_model
    x = wm.encoder_input(batch["images"], None)
    embed = wm.encoder(x).reshape(B, T, 2, -1)
    m = None if mask is None else torch.tensor(mask).expand(B, T, 2)
    h, z, post, _ = wm.rssm.observe(embed, batch["action"], batch["is_first"], m, sample=False)
    return wm.feat(h, z), post, embed


def test_multiview_model_learns_a_shared_state():
    torch.manual_seed(0)
    wm = WorldModelConfig(
        deter=64,
        hidden=64,
        stoch=16,
        cnn_depth=8,
        mlp_units=32,
        mlp_layers=1,
        contrastive_dim=32,
        overshooting=1,
        crop_pad=0,
        lr=1e-3,
        probe_decoder=False,
        view_dropout=0.5,
    )
    config = AgentConfig(world_model=wm, behavior=BehaviorConfig(horizon=2, mlp_units=16, mlp_layers=1))
    agent = build_agent("mvdreaming", 2, 1, SIZE, config)
    learner = Learner(agent)
    g = torch.Generator().manual_seed(0)
    t0 = time.time()
    for _ in range(400):
        _, metrics = learner.train_world_model(circle_batch(g, B, T))
    train_seconds = time.time() - t0

    agent.eval()
    with torch.no_grad():
        batch = circle_batch(torch.Generator().manual_seed(123), B, T)
        feat_1, post_1, embed = filtered(agent, batch, [True, False])
        _, post_2, _ = filtered(agent, batch, [False, True])
        _, post_12, _ = filtered(agent, batch, None)
        head = agent.world_model.contrastive_head
        anchors = head.state_proj(feat_1).reshape(B * T, -1)
        targets = head.embed_proj(embed[:, :, 1]).reshape(B * T, -1)
        scores = anchors @ targets.T
        hits = (scores.argmax(-1) == torch.arange(B * T)).float()
        # skip the first steps of each sequence: from x alone the filter needs a few frames
        accuracy = hits.reshape(B, T)[:, 3:].mean().item()
        chance = 1.0 / (B * T)
        entropy = agent.world_model.rssm.latent.entropy
        e1, e2, e12 = (entropy(p).mean().item() for p in (post_1, post_2, post_12))
    print(
        f"train {train_seconds:.1f}s nce={metrics['nce'].item():.3f} retrieval={accuracy:.3f} (chance {chance:.4f})"
        f" entropy 1:{e1:.2f} 2:{e2:.2f} fused:{e12:.2f}"
    )
    assert accuracy > 8 * chance
    assert e12 < e1 and e12 < e2
