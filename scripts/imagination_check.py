"""Is the world model right where its own actor goes? (`python scripts/imagination_check.py RUN --task T`)

Plays the trained actor (deterministic) in the real environment; from filtered states along each
episode it rolls the prior forward H steps twice: open loop with the actions that were really executed
(the model's dynamics and reward head alone), and closed loop with the actor choosing in imagination
(what the actor-critic learns from). Both predicted reward sums are printed beside the real one. A
model that predicts reward the environment never gives, on the actor's own states, is being
exploited: the actor learned a plan that works only in imagination (more, or online, data helps).

`--policy expert --random-segments 0.5` plays the scripted expert instead (the model still filters,
with the expert's executed actions): its episodes keep leaving the goal and reaching it again, so the
windows ask whether the model, rolled open loop, predicts the reward that a good plan earns. A model
that does not cannot teach its actor that plan (measured on reacher_blind: README, *Does it learn?*).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from mvd_pipeline.envs import make_env
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, env_settings, load_checkpoint
from mvd_pipeline.stages.agent_policy import AgentPolicy
from mvd_pipeline.stages.policies import make_policy


def predicted_rewards(agent, h, z, actions=None, horizon: int = 15) -> float:
    """Sum of the reward head over `horizon` prior steps from (h, z): with `actions` (open loop,
    `Agent.imagine`) or with the deterministic actor (closed loop)."""
    wm = agent.world_model
    with torch.no_grad(), agent.autocast():
        if actions is not None:
            states = agent.imagine({"deter": h, "stoch": z}, torch.cat(actions)[None])
            return float(wm.reward(wm.feat(states["deter"], states["stoch"])).float().sum())
        total = 0.0
        for _ in range(horizon):
            h, z = wm.rssm.img_step(h, z, agent.behavior.actor(wm.feat(h, z), True))
            total += float(wm.reward(wm.feat(h, z)).float())
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a run or checkpoint folder")
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=300, help="agent steps played per episode")
    parser.add_argument("--horizon", type=int, default=15, help="imagined steps (the recipe's behavior.horizon)")
    parser.add_argument("--seed", type=int, default=0, help="torch seed of the posterior samples: reruns agree")
    parser.add_argument("--policy", default="actor", help="who acts: actor (default), expert or random")
    parser.add_argument("--noise", type=float, default=0.0, help="as mvd collect's, for --policy expert")
    parser.add_argument("--random-segments", type=float, default=0.0, help="as mvd collect's, for --policy expert")
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    checkpoint = load_checkpoint(args.run)
    agent = agent_from_checkpoint(checkpoint)
    agent.eval()
    views = list(checkpoint.state["dataset"]["views"])
    env = make_env(args.task, seed=0, views=views, **env_settings(checkpoint, args.task))
    behaviour = None
    if args.policy != "actor":
        behaviour = make_policy(args.policy, env, noise=args.noise, random_segments=args.random_segments)
    rows = []
    try:
        for seed in range(args.episodes):
            policy = AgentPolicy(agent, views, deterministic=True)
            policy.reset(seed)
            if behaviour is not None:
                behaviour.reset(seed)
            observation = env.reset(seed=seed)
            states, actions, rewards = [], [], []
            for _ in range(args.steps):
                action = policy.act(observation)  # filters the new frame
                if behaviour is not None:
                    action = behaviour.act(observation)
                    policy.prev_action = torch.as_tensor(action, dtype=torch.float32)[None]  # what was executed
                states.append((policy.state["deter"].clone(), policy.state["stoch"].clone()))
                observation = env.step(action)
                actions.append(torch.as_tensor(action, dtype=torch.float32)[None])
                rewards.append(observation.reward)
                if observation.done:
                    break
            for t in range(0, len(states) - args.horizon, args.horizon):
                h, z = states[t]
                rows.append(
                    (
                        sum(rewards[t : t + args.horizon]),
                        predicted_rewards(agent, h, z, actions[t : t + args.horizon], args.horizon),
                        predicted_rewards(agent, h, z, None, args.horizon),
                    )
                )
    finally:
        env.close()
    r = np.array(rows)
    print(
        f"{len(r)} windows of {args.horizon} steps from the {args.policy}'s real episodes, reward summed per window:\n"
        f"  real {r[:, 0].mean():.2f}   model, executed actions {r[:, 1].mean():.2f}   "
        f"model, actor in imagination {r[:, 2].mean():.2f}\n"
        f"  mean absolute error of the model with the executed actions: {np.abs(r[:, 1] - r[:, 0]).mean():.2f}"
    )


if __name__ == "__main__":
    main()
