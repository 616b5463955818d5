"""runs/profiling.py: an update's time by phase, forward and backward, and nothing left patched."""

from __future__ import annotations

import time

import torch

from mvd_pipeline.config import load_recipe
from mvd_pipeline.models import Learner, build_agent
from mvd_pipeline.models import world_model as world_model_module
from mvd_pipeline.runs.profiling import phases, profile_update


def batch(b=2, t=4, views=2, size=16):
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "images": torch.randint(0, 256, (b, t, views, 3, size, size), dtype=torch.uint8),
        "action": torch.rand(b, t, 2) * 2 - 1,
        "reward": torch.rand(b, t),
        "is_first": is_first,
    }


def test_a_slow_phase_shows_as_that_phase_and_backward_time_reaches_the_encoder():
    torch.manual_seed(0)
    learner = Learner(build_agent("mvdreamingv2", 2, 2, 16, load_recipe("smoke").agent))
    wm = learner.agent.world_model
    slow = wm.contrastive_head.score

    def slowed(*args, **kwargs):
        time.sleep(0.05)
        return slow(*args, **kwargs)

    wm.contrastive_head.score = slowed
    result = profile_update(learner, batch(), updates=2)
    rows = {r.phase: r for r in result.rows}
    assert {"encoder", "posterior/prior scan", "fusion (PoE)", "imagination (prior + actor)"} <= set(rows)
    assert rows["NCE + overshooting"].forward_ms >= 50  # the sleep, in its own phase
    assert max(rows, key=lambda p: rows[p].total_ms) == "NCE + overshooting"
    assert rows["encoder"].backward_ms > 0 and rows["imagination (prior + actor)"].backward_ms > 0
    assert "encoder" in result.table() and result.ops
    assert all(r.total_ms >= 0 for r in rows.values())


def test_the_scopes_are_gone_after_profiling():
    learner = Learner(build_agent("dreamerv2", 1, 2, 16, load_recipe("smoke").agent))
    wm = learner.agent.world_model
    shift, backward = world_model_module.random_shift, torch.Tensor.backward
    step = vars(learner.optimizers["model"]).get("step")
    with phases(learner):
        assert "forward" in vars(wm.encoder) and torch.Tensor.backward is not backward
    assert "forward" not in vars(wm.encoder) and "observe" not in vars(wm.rssm)
    assert world_model_module.random_shift is shift and torch.Tensor.backward is backward
    assert vars(learner.optimizers["model"]).get("step") is step
