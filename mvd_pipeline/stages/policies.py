"""The policy interface every environment loop uses, and the behaviour policies `mvd collect` offers.

A policy is reset at the start of each episode with that episode's seed (so an episode is a pure
function of its seed) and maps the latest observation to an action in the env's action bounds.

`make_policy(name, env, noise)` builds one from a name, like lerobot's policy factory:
- `random`: uniform actions (the paper's prefill data);
- `expert`: the task's scripted controller (`envs/experts.py`, reads the simulator's state);
- a run or checkpoint folder: that trained agent's actor, sampling (as in finetuning).
`noise` adds N(0, noise) to every action, clipped to the bounds, from a generator seeded by the
episode seed.
"""

from __future__ import annotations

import math
from pathlib import Path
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


class ExpertPolicy:
    """The task's scripted expert, from the simulator's privileged state (never the images)."""

    def __init__(self, env: MultiViewEnv):
        from mvd_pipeline.envs.experts import EXPERTS

        self.controller = EXPERTS[env.spec.domain](env)

    def reset(self, seed: int) -> None:
        self.controller.reset(seed)

    def act(self, observation: StepResult) -> np.ndarray:
        return self.controller.act(observation)


class NoisyPolicy:
    """policy + N(0, sigma) per action dimension, clipped to the bounds: varied, still competent data."""

    def __init__(self, policy: Policy, env: MultiViewEnv, sigma: float):
        self.policy, self.sigma = policy, sigma
        self.low = np.asarray(env.action_low, np.float32)
        self.high = np.asarray(env.action_high, np.float32)
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self._rng = np.random.default_rng([seed, 0x0015E])  # its own stream, a function of the seed

    def act(self, observation: StepResult) -> np.ndarray:
        action = self.policy.act(observation)
        return np.clip(action + self._rng.normal(0.0, self.sigma, action.shape), self.low, self.high).astype(np.float32)


POLICIES = {"random": RandomPolicy, "expert": ExpertPolicy}


def check_policy(name: str, task: str, views: list[str] | tuple[str, ...], size: int, noise: float = 0.0):
    """Refuse a bad --policy/--noise before anything is built or written. Returns the checkpoint, if any."""
    if not isinstance(noise, (int, float)) or not math.isfinite(noise) or noise < 0:
        raise UserError(f"--noise must be a standard deviation >= 0 (in action units, e.g. 0.3), not {noise}")
    if name == "random" and noise > 0:
        raise UserError(
            "--noise does not apply to the random policy (its actions are already uniform noise); "
            "use --policy expert --noise SIGMA, or drop --noise"
        )
    if name in POLICIES:
        return None
    if not Path(name).exists():
        raise UserError(
            f"unknown policy {name!r} (not a policy name, and no such folder); use one of: "
            f"{', '.join(sorted(POLICIES))}, or a run or checkpoint folder of `mvd pretrain`/`finetune`"
        )
    from mvd_pipeline.envs import get_task_spec
    from mvd_pipeline.runs.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(name)  # a folder that is no checkpoint is a one-line error there
    agent = checkpoint.agent_description
    model_views = list(checkpoint.state["dataset"]["views"])
    spec = get_task_spec(task)
    if any(v not in spec.views for v in model_views) or agent["action_dim"] != spec.action_dim:
        raise UserError(
            f"checkpoint {checkpoint.path} was trained on cameras {', '.join(model_views)} with "
            f"{agent['action_dim']} action dims; task {task!r} has cameras {', '.join(spec.views)} and "
            f"{spec.action_dim}: collect on the task the model was trained for"
        )
    if any(v not in views for v in model_views):
        raise UserError(
            f"checkpoint {checkpoint.path} sees cameras {', '.join(model_views)}, but this dataset "
            f"records {', '.join(views)}; pass --views {','.join(model_views)} (or a superset)"
        )
    if agent["image_size"] != size:
        raise UserError(
            f"checkpoint {checkpoint.path} was trained on {agent['image_size']}px images, not {size}px; "
            f"pass --size {agent['image_size']}"
        )
    return checkpoint


def make_policy(name: str, env: MultiViewEnv, noise: float = 0.0) -> Policy:
    checkpoint = check_policy(name, env.spec.name, env.views, env.size, noise)
    if checkpoint is not None:
        from mvd_pipeline.runs.checkpoint import agent_from_checkpoint
        from mvd_pipeline.stages.agent_policy import AgentPolicy

        agent = agent_from_checkpoint(checkpoint, "cpu")
        agent.eval()
        # Sampling, like finetuning's data; its own noise term feeds the executed action back to the model.
        return SeededTorchPolicy(
            AgentPolicy(agent, list(checkpoint.state["dataset"]["views"]), deterministic=False, exploration_noise=noise)
        )
    policy = POLICIES[name](env)
    return NoisyPolicy(policy, env, noise) if noise > 0 else policy


class SeededTorchPolicy:
    """Seeds torch's global generator with the episode seed: the actor's (and the posterior's) samples
    come from it, so a trained-policy episode is a pure function of its seed too (collect owns its process)."""

    def __init__(self, policy: Policy):
        self.policy = policy

    def reset(self, seed: int) -> None:
        import torch

        torch.manual_seed(seed)
        self.policy.reset(seed)

    def act(self, observation: StepResult) -> np.ndarray:
        return self.policy.act(observation)
