"""Playing an episode: the one environment loop that collect (and later finetune/eval) share."""

from __future__ import annotations

from collections.abc import Callable

from mvd_pipeline.data.episodes import EpisodeBuffer, EpisodeRecord
from mvd_pipeline.envs.base import MultiViewEnv
from mvd_pipeline.policies import Policy


def play_episode(
    env: MultiViewEnv, policy: Policy, seed: int, after_step: Callable[[], None] | None = None
) -> EpisodeRecord:
    """One episode from `reset(seed)` until the env ends it (terminated or truncated).

    after_step: called after every environment step (finetune trains there, mid-episode).
    """
    buffer = EpisodeBuffer(seed=seed)
    policy.reset(seed)
    observation = env.reset(seed=seed)
    while True:
        action = policy.act(observation)
        outcome = env.step(action)
        buffer.add(observation, action, outcome)
        if after_step is not None:
            after_step()
        if outcome.done:
            return buffer.finish()
        observation = outcome
