"""The policy interface every environment loop uses: random now, the trained actor later.

A policy is reset at the start of each episode with that episode's seed (so an episode is a pure
function of its seed) and maps the latest observation to an action in the env's action bounds.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from mvd_pipeline.envs.base import MultiViewEnv, StepResult
from mvd_pipeline.errors import UserError


class Policy(Protocol):
    def reset(self, seed: int) -> None: ...

    def act(self, observation: StepResult) -> np.ndarray: ...


class RandomPolicy:
    """Uniform actions in the env's bounds: the paper's prefill/exploration data."""

    def __init__(self, env: MultiViewEnv):
        self.low = np.asarray(env.action_low, np.float32)
        self.high = np.asarray(env.action_high, np.float32)
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        # A stream of its own, so env noise and action noise never share a generator.
        self._rng = np.random.default_rng([seed, 0x5EED])

    def act(self, observation: StepResult) -> np.ndarray:
        return self._rng.uniform(self.low, self.high).astype(np.float32)


POLICIES = {"random": RandomPolicy}


def make_policy(name: str, env: MultiViewEnv) -> Policy:
    if name not in POLICIES:
        raise UserError(f"unknown policy {name!r}; known policies: {', '.join(sorted(POLICIES))}")
    return POLICIES[name](env)
