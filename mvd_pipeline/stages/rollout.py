"""Playing an episode: the one environment loop that collect, finetune and eval share."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mvd_pipeline.data.episodes import EpisodeRecord
from mvd_pipeline.envs.base import MultiViewEnv, StepResult
from mvd_pipeline.stages.policies import Policy


class EpisodeBuffer:
    """Accumulates (observation, action, outcome) steps as they happen in an environment loop."""

    def __init__(self, seed: int = 0):
        self.seed = seed
        self._images: dict[str, list[np.ndarray]] = {}
        self._state: list[np.ndarray] = []
        self._action: list[np.ndarray] = []
        self._reward: list[float] = []
        self._done: list[bool] = []
        self._truncated: list[bool] = []

    def __len__(self) -> int:
        return len(self._action)

    def add(self, observation: StepResult, action: np.ndarray, outcome: StepResult) -> None:
        for view, image in observation.images.items():
            self._images.setdefault(view, []).append(image)
        self._state.append(np.asarray(observation.state, np.float32))
        self._action.append(np.asarray(action, np.float32))
        self._reward.append(float(outcome.reward))
        self._done.append(bool(outcome.done))
        self._truncated.append(bool(outcome.truncated and not outcome.terminated))

    def finish(self) -> EpisodeRecord:
        if not self._action:
            raise ValueError("an episode needs at least one step")
        return EpisodeRecord(
            images={v: np.stack(frames) for v, frames in self._images.items()},
            state=np.stack(self._state),
            action=np.stack(self._action),
            reward=np.asarray(self._reward, np.float32),
            done=np.asarray(self._done, bool),
            truncated=np.asarray(self._truncated, bool),
            seed=self.seed,
        )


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
