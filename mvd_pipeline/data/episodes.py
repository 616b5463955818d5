"""One finished episode in memory, in LeRobot's row convention (the writer's and the cache's input)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
