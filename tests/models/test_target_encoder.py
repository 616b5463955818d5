"""world_model.nce_target = "ema": the NCE's crops are encoded by a moving-average copy of the encoder
(CURL's key encoder) that gets no gradient, starts as the encoder and follows it after every update."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from helpers_models import random_batch, tiny_config

from mvd_pipeline.errors import UserError
from mvd_pipeline.models import Learner, build_agent
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint, save_checkpoint


def ema_learner(momentum: float = 0.9, **world_model) -> Learner:
    config = tiny_config()
    wm = dataclasses.replace(config.world_model, nce_target="ema", nce_target_momentum=momentum, **world_model)
    torch.manual_seed(0)
    return Learner(build_agent("mvdreamingv2", 2, 2, 16, dataclasses.replace(config, world_model=wm)))


def test_the_target_encoder_starts_as_the_encoder_gets_no_gradient_and_follows_it_by_its_momentum():
    learner = ema_learner(momentum=0.9)
    wm = learner.agent.world_model
    online, target = list(wm.encoder.parameters()), list(wm.target_encoder.parameters())
    assert all(torch.equal(o, t) for o, t in zip(online, target)), "after the initialisation it is a copy"
    assert not {id(p) for p in target} & {id(p) for p in learner.model_params}, "no optimiser moves it"
    for step in range(3):
        before = [t.detach().clone() for t in target]
        learner.update(random_batch(seed=step))
        assert all(t.grad is None for t in target)
        for old, o, t in zip(before, online, target):
            torch.testing.assert_close(t, 0.9 * old + 0.1 * o)
    assert not all(torch.equal(o, t) for o, t in zip(online, target)), "it lags the encoder"

    stop_gradient = ema_learner(momentum=0.0)
    stop_gradient.update(random_batch())
    wm = stop_gradient.agent.world_model
    assert all(torch.equal(o, t) for o, t in zip(wm.encoder.parameters(), wm.target_encoder.parameters()))


def test_the_crops_are_encoded_by_the_target_encoder():
    # A target encoder that outputs zeros makes every candidate score 0: the NCE is exactly
    # log(1 + negatives), whatever the encoder itself does; an untouched copy does not.
    learner = ema_learner(crop_pad=1)
    wm = learner.agent.world_model
    with torch.no_grad():
        for p in wm.target_encoder.parameters():
            p.zero_()
    b, t, v = 2, 4, 2
    with torch.no_grad():
        _, metrics, _, _ = wm.loss(random_batch(b=b, t=t, v=v))
        _, untouched_metrics, _, _ = ema_learner(crop_pad=1).agent.world_model.loss(random_batch(b=b, t=t, v=v))
    negatives = (b * t - 1) * v
    assert float(metrics["nce"]) == pytest.approx(math.log(1 + negatives), abs=1e-5)
    assert float(untouched_metrics["nce"]) != pytest.approx(math.log(1 + negatives), abs=1e-3)


def test_the_target_encoder_is_saved_and_loaded_with_the_checkpoint(tmp_path):
    learner = ema_learner()
    for step in range(2):
        learner.update(random_batch(seed=step))
    path = save_checkpoint(tmp_path, 2, learner, {})
    loaded = agent_from_checkpoint(load_checkpoint(path)).world_model.target_encoder
    for saved, back in zip(learner.agent.world_model.target_encoder.parameters(), loaded.parameters()):
        assert torch.equal(saved, back)


@pytest.mark.parametrize(
    ("setting", "named"),
    [({"nce_target": "frozen"}, "nce_target"), ({"nce_target_momentum": 1.0}, "nce_target_momentum")],
)
def test_a_bad_target_setting_is_refused_by_name(setting, named):
    config = tiny_config()
    wm = dataclasses.replace(config.world_model, **setting)
    with pytest.raises(UserError, match=named):
        build_agent("mvdreamingv2", 2, 2, 16, dataclasses.replace(config, world_model=wm))
