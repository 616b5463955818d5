"""Is reacher's far-target failure the actor's or the world model's? Three readings of one checkpoint on the
evaluation seeds (EVAL_SEED + i), the model filtering with the executed actions (posterior samples, as `mvd eval`).

usage: python diagnose.py reach|plan|parked RUN_OR_CHECKPOINT [SEEDS]

reach  (20 seeds): 20 random actions, then the scripted expert for 15 steps. From the state after the random
       steps, the predicted reward k = 1..15 steps on: the posterior at step k (images seen), the prior rolled
       open loop with the expert's actions, and the prior with the deterministic actor in imagination.
plan   (10 seeds): from the first frame, 30 steps: the expert's and the actor's real reward sums, and the
       model's reward sum and value-bootstrapped return for the expert's actions and for the actor's plan.
parked (10 seeds): the actor plays 100 steps; over the last 50 the true reward against the reward head read
       from the filtered posterior.
"""

import glob
import sys

import numpy as np
import torch

from mvd_pipeline.envs import make_env
from mvd_pipeline.envs.experts import EXPERTS
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint
from mvd_pipeline.stages.agent_policy import AgentPolicy
from mvd_pipeline.stages.evaluate import EVAL_SEED

VIEWS = ["blind_right", "blind_left"]
FAR = 0.1  # a target this far from the arena's centre or more is "far" (targets.py's split)


def play(agent, env, seed, steps, choose):
    """Play `steps` steps; choose(t, observation, actor_action) gives the executed action. Returns the
    filtered states (h, z) before each action, the actions (steps, A), the rewards (steps,), the target."""
    policy = AgentPolicy(agent, VIEWS, deterministic=True)
    policy.reset(seed)
    observation = env.reset(seed=seed)
    states, actions, rewards = [], [], []
    for t in range(steps):
        action = choose(t, observation, policy.act(observation))
        policy.prev_action = torch.from_numpy(action)[None]  # the model conditions on what was executed
        states.append((policy.state["deter"].clone(), policy.state["stoch"].clone()))
        observation = env.step(action)
        actions.append(torch.from_numpy(action))
        rewards.append(observation.reward)
    target = env._physics.named.data.geom_xpos["target"][:2].copy()
    return states, torch.stack(actions), np.array(rewards), target


def open_loop_feat(agent, state, actions):
    """The features (H, F) along the prior rolled from `state` with `actions` (H, A)."""
    rolled = agent.imagine({"deter": state[0], "stoch": state[1]}, actions[None])
    return agent.world_model.feat(rolled["deter"], rolled["stoch"])[0]


def rewards_open_loop(agent, state, actions):
    """The reward head along the prior rolled from `state` with `actions` (H, A)."""
    return agent.world_model.reward(open_loop_feat(agent, state, actions)).float()


def actor_plan(agent, state, horizon):
    """The deterministic actor in imagination from `state`: its actions (H, A) and the rewards (H,) on the way."""
    wm, (h, z), actions, rewards = agent.world_model, state, [], []
    for _ in range(horizon):
        action = agent.behavior.actor(wm.feat(h, z), True)
        h, z = wm.rssm.img_step(h, z, action)
        actions.append(action[0])
        rewards.append(wm.reward(wm.feat(h, z))[0].float())
    return torch.stack(actions), torch.stack(rewards)


def posterior_reward(agent, state):
    return float(agent.world_model.reward(agent.world_model.feat(*state)))


def reach(agent, env, expert, seeds):
    random_steps, horizon, rng = 20, 15, np.random.default_rng(0)
    rows = []
    for i in range(seeds):
        expert.reset(EVAL_SEED + i)

        def choose(t, observation, _):
            return rng.uniform(-1, 1, 2).astype(np.float32) if t < random_steps else expert.act(observation)

        states, actions, rewards, target = play(agent, env, EVAL_SEED + i, random_steps + horizon + 1, choose)
        start, ks = states[random_steps], range(1, horizon + 1)
        rows.append(
            (
                np.linalg.norm(target) >= FAR,
                rewards[random_steps : random_steps + horizon],
                [posterior_reward(agent, states[random_steps + k]) for k in ks],
                rewards_open_loop(agent, start, actions[random_steps : random_steps + horizon]).numpy(),
                actor_plan(agent, start, horizon)[1].numpy(),
            )
        )
    far = np.array([r[0] for r in rows])
    true, post, open_loop, actor = (np.array([r[j] for r in rows]) for j in range(1, 5))
    print(f"{seeds} seeds, {far.sum()} far targets; predicted reward a step k steps after the random ones")
    print(" k   true  posterior  prior+expert's actions  actor in imagination   [far targets: the same four]")
    for k in range(horizon):
        cols = [x[:, k].mean() for x in (true, post, open_loop, actor)]
        far_cols = [x[far, k].mean() for x in (true, post, open_loop, actor)]
        print(
            f"{k + 1:2d}  "
            + "  ".join(f"{c:5.2f}" for c in cols)
            + "    ["
            + " ".join(f"{c:5.2f}" for c in far_cols)
            + "]"
        )
    sums = [x.sum(1).mean() for x in (true, post, open_loop, actor)]
    print("sums: true {:.1f} posterior {:.1f} open loop {:.1f} actor {:.1f}".format(*sums))


def plan(agent, env, expert, seeds):
    horizon, wm, gamma = 30, agent.world_model, agent.behavior.config.discount
    discounts = gamma ** torch.arange(horizon, dtype=torch.float32)

    def model_return(state, actions):
        feat = open_loop_feat(agent, state, actions)
        reward, value = wm.reward(feat).float(), agent.behavior.critic(feat)[-1]
        return float(reward.sum()), float((discounts * reward).sum() + gamma**horizon * value)

    print(
        "seed |target|  real: expert actor | model reward sum: expert's actions, actor's plan | model return: the same | v(s0)"
    )
    rows = []
    for i in range(seeds):
        seed = EVAL_SEED + i
        expert.reset(seed)
        states, expert_actions, expert_rewards, target = play(agent, env, seed, horizon, lambda t, o, a: expert.act(o))
        _, _, actor_rewards, _ = play(agent, env, seed, horizon, lambda t, o, a: a)
        start = states[0]
        e_sum, e_ret = model_return(start, expert_actions)
        a_sum, a_ret = model_return(start, actor_plan(agent, start, horizon)[0])
        v0 = float(agent.behavior.critic(wm.feat(*start)))
        row = (expert_rewards.sum(), actor_rewards.sum(), e_sum, a_sum, e_ret, a_ret, v0)
        rows.append((np.linalg.norm(target) >= FAR, *row))
        print(f"{i:4d} {np.linalg.norm(target):.2f}  " + " ".join(f"{x:6.1f}" for x in row))
    r = np.array(rows)
    for name, pick in (("near", r[:, 0] == 0), ("far", r[:, 0] == 1)):
        m = r[pick, 1:].mean(0)
        print(
            f"{name} ({pick.sum()}): real expert {m[0]:.1f} actor {m[1]:.1f} | model sum expert {m[2]:.1f} "
            f"actor {m[3]:.1f} | return expert {m[4]:.1f} actor {m[5]:.1f} | v0 {m[6]:.1f}"
        )


def parked(agent, env, expert, seeds):
    for i in range(seeds):
        states, _, rewards, target = play(agent, env, EVAL_SEED + i, 100, lambda t, o, action: action)
        # the head at state t predicts the reward of arriving there: rewards[t - 1]
        predicted = np.mean([posterior_reward(agent, s) for s in states[50:]])
        print(
            f"seed {i}: |target| {np.linalg.norm(target):.2f} | last 50 steps: true {rewards[49:99].mean():.2f} "
            f"predicted from the posterior {predicted:.2f}"
        )


def main():
    mode, run = sys.argv[1], sys.argv[2]
    torch.set_num_threads(1)
    torch.manual_seed(0)
    checkpoint = run if "/step-" in run else sorted(glob.glob(run + "/checkpoints/step-*"))[-1]
    agent = agent_from_checkpoint(load_checkpoint(checkpoint))
    agent.eval()
    env = make_env("reacher_blind", size=agent.image_size, views=VIEWS, seed=0)
    print(checkpoint)
    try:
        with torch.no_grad():
            modes = {"reach": (reach, 20), "plan": (plan, 10), "parked": (parked, 10)}
            fn, seeds = modes[mode]
            fn(agent, env, EXPERTS["reacher"](env), int(sys.argv[3]) if len(sys.argv) > 3 else seeds)
    finally:
        env.close()


if __name__ == "__main__":
    main()
