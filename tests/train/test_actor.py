"""stages/actor.py: the finetune actor plays exactly the env steps it is allowed, with the published weights."""

from __future__ import annotations

import queue

import torch

from mvd_pipeline.config import load_recipe
from mvd_pipeline.models import build_agent
from mvd_pipeline.stages.actor import ActorProcess

SETTINGS = dict(size=16, views=["above", "beside"], seed=0, episode_steps=10)


def test_the_actor_stops_at_each_allowed_step_and_acts_with_the_newest_published_weights():
    torch.manual_seed(0)
    agent = build_agent("mvdreamingv2", 2, 1, 16, load_recipe("smoke").agent)
    with ActorProcess("pendulum_dual", SETTINGS, agent, SETTINGS["views"], 0.0, 0, 0, 0) as actor:
        actor.allow(4)
        assert actor.receive() == ("steps", 4)
        try:  # it waits there: no step beyond the allowed one is played
            extra = actor._outbox.get(timeout=1.5)
        except queue.Empty:
            extra = None
        assert extra is None
        actor.allow(10)
        assert actor.receive() == ("steps", 10)
        with torch.no_grad():  # the mean pushed far up and the spread to its minimum: tanh(mean) = 1 for any input
            agent.behavior.actor.net[-1].bias.copy_(torch.tensor([50.0, -50.0]))
        actor.publish(agent)
        actor.allow(20)
        kind, steps, first = actor.receive()
        assert (kind, steps, len(first)) == ("episode", 10, 10)
        assert actor.receive() == ("steps", 20)
        actor.allow(30)
        kind, steps, second = actor.receive()
        assert (kind, steps, len(second)) == ("episode", 20, 10)
    assert (first.action < 0.99).any()  # the first weights: a spread of actions
    assert (second.action > 0.99).all()  # the published ones: every action at the bound
