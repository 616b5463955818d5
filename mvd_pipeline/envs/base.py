"""The multi-view environment interface every task implements.

One interface for 1, 2 or more cameras: a step returns a dict of upright HxWx3 uint8 images keyed by
view name, the low-dimensional simulator state (for reference only, never fed to the agent), the
reward and the termination flags.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class TaskSpec:
    """Static description of a task, known without building a simulator."""

    name: str
    views: tuple[str, ...]  # every camera the task offers, in canonical order
    default_views: tuple[str, ...]  # the cameras used when the caller names none
    action_dim: int
    action_repeat: int  # default simulator steps per agent step
    episode_steps: int  # default agent steps per episode (after action repeat)
    sim_dt: float  # simulator seconds per physics step (control timestep)
    simulator: str  # "dm_control" | "robosuite"; tasks of different simulators never share a process
    domain: str  # the scene ("reacher", "pendulum", "lift"): its builder, its scripted expert, its robot
    description: str = ""
    # The parts of the low-dimensional state, (name, size) in state order, sizes summing to the
    # state size: the dataset's `observation.state` names ("name.0", ...) and the probe's groups.
    state_groups: tuple[tuple[str, int], ...] = ()

    def fps(self, action_repeat: int | None = None) -> float:
        """Agent steps per simulated second: the dataset's fps."""
        return 1.0 / (self.sim_dt * (action_repeat or self.action_repeat))

    @property
    def robot_type(self) -> str:
        """The dataset's `robot_type`."""
        return "panda" if self.simulator == "robosuite" else f"{self.simulator}.{self.domain}"

    @property
    def state_dim(self) -> int:
        return sum(size for _, size in self.state_groups)

    def state_names(self, state_dim: int | None = None) -> list[str] | None:
        """Per-dimension names "group.i" in state order; None when the groups do not describe a
        state of `state_dim` floats (or the task states no groups)."""
        if not self.state_groups or (state_dim is not None and state_dim != self.state_dim):
            return None
        return [f"{name}.{i}" for name, size in self.state_groups for i in range(size)]


@dataclass
class StepResult:
    images: dict[str, np.ndarray]  # view -> (H, W, 3) uint8, upright
    state: np.ndarray  # float32 low-dimensional state, reference only
    reward: float = 0.0
    terminated: bool = False  # the task ended (success/failure); bootstrap value is 0
    truncated: bool = False  # time limit reached
    info: dict = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class MultiViewEnv(Protocol):
    spec: TaskSpec
    views: tuple[str, ...]  # the cameras this instance renders
    size: int
    action_repeat: int
    episode_steps: int
    action_low: np.ndarray  # (action_dim,) float32
    action_high: np.ndarray
    state_dim: int

    def reset(self, seed: int | None = None) -> StepResult: ...

    def step(self, action: np.ndarray) -> StepResult: ...

    def close(self) -> None: ...


class SimulatorEnvBase:
    """What every simulator-backed env shares: closing its renderer and simulator, once."""

    _env = None
    _renderer = None
    _needs_reset = True
    spec: TaskSpec

    def _checked_action(self, action) -> np.ndarray:
        """The action as the simulator takes it: float64, the task's shape, clipped to [-1, 1]."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        return np.clip(np.asarray(action, dtype=np.float64).reshape(self.spec.action_dim), -1.0, 1.0)

    def close(self) -> None:
        """Free the GL context and the simulator; safe to call twice."""
        if self._env is None:
            return
        self._renderer.close()
        self._env.close()
        self._env = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
