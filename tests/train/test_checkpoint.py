"""Checkpoints: safetensors + JSON, atomic, pruned, exact round trip, foreign files refused."""

import json

import pytest
import torch

from mvd_pipeline.config import load_recipe
from mvd_pipeline.errors import UserError
from mvd_pipeline.models import Learner, build_agent
from mvd_pipeline.runs.checkpoint import (
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    restore_learner,
    save_checkpoint,
)


def _learner(method="mvdreamingv2", seed=0):
    torch.manual_seed(seed)
    return Learner(build_agent(method, 2, 1, 64, load_recipe("smoke").agent))


def _batch(b=2, t=6):
    g = torch.Generator().manual_seed(1)
    return {
        "images": torch.randint(0, 255, (b, t, 2, 3, 64, 64), dtype=torch.uint8, generator=g),
        "action": torch.rand(b, t, 1, generator=g) * 2 - 1,
        "reward": torch.rand(b, t, generator=g),
        "is_first": torch.zeros(b, t, dtype=torch.bool),
    }


def test_round_trip_restores_weights_optimiser_and_rng(tmp_path):
    learner = _learner()
    learner.update(_batch())
    path = save_checkpoint(tmp_path, 1, learner, {"note": "x"})
    assert sorted(p.name for p in path.iterdir()) == ["model.safetensors", "state.json", "training.safetensors"]
    expected_next = torch.rand(3)
    fresh = _learner(seed=123)
    checkpoint = load_checkpoint(tmp_path)  # a run folder resolves to its newest checkpoint
    restore_learner(fresh, checkpoint)
    assert checkpoint.step == 1 and checkpoint.state["note"] == "x"
    assert torch.equal(torch.rand(3), expected_next)
    for (name, a), b in zip(learner.agent.state_dict().items(), fresh.agent.state_dict().values()):
        assert torch.equal(a, b), name
    # The same next update from both: optimiser moments came back too.
    torch.manual_seed(5)
    m1 = learner.update(_batch())
    torch.manual_seed(5)
    m2 = fresh.update(_batch())
    assert m1["model_loss"] == pytest.approx(m2["model_loss"], rel=1e-5)
    assert m1["actor_loss"] == pytest.approx(m2["actor_loss"], rel=1e-5)


def test_keeps_the_newest_and_ignores_half_written(tmp_path):
    learner = _learner()
    for step in (1, 2, 3, 4):
        save_checkpoint(tmp_path, step, learner, {}, keep=2)
    (tmp_path / "checkpoints" / ".step-000000005.tmp-1").mkdir()  # a write killed half-way
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-000000003", "step-000000004"]
    assert latest_checkpoint(tmp_path).name == "step-000000004"


def test_foreign_and_corrupt_checkpoints_are_refused(tmp_path):
    with pytest.raises(UserError, match="not an mvd checkpoint"):
        load_checkpoint(tmp_path)
    learner = _learner()
    path = save_checkpoint(tmp_path, 1, learner, {})
    state = json.loads((path / "state.json").read_text())
    (path / "state.json").write_text(json.dumps({**state, "format": "something-else"}))
    with pytest.raises(UserError, match="not an mvd checkpoint"):
        load_checkpoint(path)
    (path / "state.json").write_text(json.dumps(state))
    (path / "model.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(UserError, match="corrupt"):
        load_checkpoint(path)
