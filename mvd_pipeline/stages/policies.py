"""The policy interface every environment loop uses, and the behaviour policies `mvd collect` offers.

A policy is reset at the start of each episode with that episode's seed (so an episode is a pure
function of its seed) and maps the latest observation to an action in the env's action bounds.

`make_policy(name, env, noise)` builds one from a name, like lerobot's policy factory:
- `random`: uniform actions (the paper's prefill data);
- `expert`: the task's scripted controller (`envs/experts.py`, reads the simulator's state);
- a run or checkpoint folder, or a Hub model USER/NAME[@revision]: that trained agent's actor, sampling
  (as in finetuning).
`noise` adds N(0, noise) to every action, clipped to the bounds, from a generator seeded by the
episode seed. `random_segments` (expert only) plays that share of each episode's SEGMENT_STEPS-step
segments with one held random action instead, so the expert keeps leaving the goal and reaching it again.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol

import numpy as np

from mvd_pipeline.envs import get_task_spec
from mvd_pipeline.envs.base import MultiViewEnv, StepResult
from mvd_pipeline.envs.experts import EXPERTS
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


# About the steps a held torque takes to swing the reacher's finger off its target, and half the
# steps the expert takes to come back: a 150-step episode holds several misses and reaches.
SEGMENT_STEPS = 15


class SegmentMixPolicy:
    """policy, except that each SEGMENT_STEPS-step segment is, with probability `share`, one uniform
    random action held for the whole segment. Held, it swings the arm away; uniform noise each step
    only jitters it in place (measured on reacher: the finger often never left the target).

    Why: in an expert-only episode nearly every frame is rewarded and in a random one almost none, so
    a model can predict the reward from which episode (which target) it is looking at. Measured on
    reacher_blind, it does: on new targets its reward head is right per episode or wrong per episode,
    whatever the finger does. With misses and reaches inside each episode the reward depends on where
    the finger is relative to the target."""

    def __init__(self, policy: Policy, env: MultiViewEnv, share: float):
        self.policy, self.random, self.share = policy, RandomPolicy(env), share
        self._rng, self._step, self._held = np.random.default_rng(0), 0, None

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.random.reset(seed)
        self._rng, self._step = np.random.default_rng([seed, 0x5E6]), 0

    def act(self, observation: StepResult) -> np.ndarray:
        if self._step % SEGMENT_STEPS == 0:
            self._held = self.random.act(observation) if self._rng.random() < self.share else None
        self._step += 1
        action = self.policy.act(observation)  # every step, so a controller with a phase keeps its clock
        return action if self._held is None else self._held


POLICIES = {"random": RandomPolicy, "expert": ExpertPolicy}


def check_policy(
    name: str,
    task: str,
    views: list[str] | tuple[str, ...],
    size: int,
    noise: float = 0.0,
    random_segments: float = 0.0,
):
    """Refuse a bad --policy/--noise/--random-segments before anything is built or written. Returns the
    checkpoint, if any."""
    if not isinstance(noise, (int, float)) or not math.isfinite(noise) or noise < 0:
        raise UserError(f"--noise must be a standard deviation >= 0 (in action units, e.g. 0.3), not {noise}")
    if not isinstance(random_segments, (int, float)) or not 0 <= random_segments < 1:
        raise UserError(f"--random-segments must be a share in [0, 1) (e.g. 0.5), not {random_segments}")
    if random_segments > 0 and name != "expert":
        raise UserError(
            "--random-segments applies to --policy expert only (a trained actor filters its own actions, "
            "and random is random already); drop it or use --policy expert"
        )
    if name == "random" and noise > 0:
        raise UserError(
            "--noise does not apply to the random policy (its actions are already uniform noise); "
            "use --policy expert --noise SIGMA, or drop --noise"
        )
    if name in POLICIES:
        return None
    # lazy: the CLI imports this module at start-up; runs.hub and runs.checkpoint load torch and lerobot
    # (~3 s, measured), which only a trained policy needs
    from mvd_pipeline.runs.hub import parse_model_spec

    if not Path(name).exists() and parse_model_spec(name) is None:
        raise UserError(
            f"unknown policy {name!r} (not a policy name, and no such folder); use one of: "
            f"{', '.join(sorted(POLICIES))}, a run or checkpoint folder of `mvd pretrain`/`finetune`, "
            "or a Hub model USER/NAME[@revision]"
        )
    from mvd_pipeline.runs.checkpoint import load_checkpoint

    # a folder that is no checkpoint, or a Hub model that cannot be had, is a one-line error there
    checkpoint = load_checkpoint(name)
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


def make_policy(name: str, env: MultiViewEnv, noise: float = 0.0, random_segments: float = 0.0) -> Policy:
    checkpoint = check_policy(name, env.spec.name, env.views, env.size, noise, random_segments)
    if checkpoint is not None:
        # lazy: as check_policy's (torch, ~3 s)
        from mvd_pipeline.runs.checkpoint import agent_from_checkpoint
        from mvd_pipeline.stages.agent_policy import AgentPolicy

        agent = agent_from_checkpoint(checkpoint, "cpu")
        agent.eval()
        # Sampling, like finetuning's data; its own noise term feeds the executed action back to the model.
        return SeededTorchPolicy(
            AgentPolicy(agent, list(checkpoint.state["dataset"]["views"]), deterministic=False, exploration_noise=noise)
        )
    policy = POLICIES[name](env)
    policy = NoisyPolicy(policy, env, noise) if noise > 0 else policy
    return SegmentMixPolicy(policy, env, random_segments) if random_segments > 0 else policy


class SeededTorchPolicy:
    """Seeds torch's global generator with the episode seed: the actor's (and the posterior's) samples
    come from it, so a trained-policy episode is a pure function of its seed too (collect owns its process)."""

    def __init__(self, policy: Policy):
        self.policy = policy

    def reset(self, seed: int) -> None:
        import torch  # lazy: as check_policy's (a trained policy only)

        torch.manual_seed(seed)
        self.policy.reset(seed)

    def act(self, observation: StepResult) -> np.ndarray:
        return self.policy.act(observation)
