"""One finished episode in memory, in LeRobot's row convention, and the buffer that builds it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvd_pipeline.envs.base import StepResult


@dataclass
class EpisodeRecord:
    """Row t: observation at t, action taken at t, reward and end flags after that action."""

    images: dict[str, np.ndarray]  # view -> (T, H, W, 3) uint8
    state: np.ndarray  # (T, S) float32
    action: np.ndarray  # (T, A) float32
    reward: np.ndarray  # (T,) float32
    done: np.ndarray  # (T,) bool
    truncated: np.ndarray  # (T,) bool
    seed: int = 0

    def __len__(self) -> int:
        return len(self.action)

    @property
    def episode_return(self) -> float:
        return float(self.reward.sum())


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
