"""`mvd diagnose`: where a trained agent's world model is wrong, measured against the simulator.

Each diagnostic plays real episodes (or reads a dataset's) and sets what the model predicts beside
what the environment gave. The model filters every frame with the action that was really executed
(posterior samples, as `mvd eval`'s policy), whoever chose it; torch is seeded, so reruns agree.

- reach: after random actions the scripted expert reaches; does the model predict its reward?
- plan: from the first frame, is the expert's plan worth more to the model than the actor's?
- parked: where the actor settles, does the reward head predict reward it does not get?
- imagination: along real episodes, the model's reward for the executed actions and for the
  actor's plan in imagination against the real reward, window by window.
- finger (reacher): where the actor puts the finger, against the target.
- reward-targets (reacher): the reward head on a dataset's episodes (new targets), by where the
  target and the finger are.

Episodes are played on seeds FIRST_SEED + i (default `mvd eval`'s evaluation seeds). One public
entry, `diagnose`, returns a JSON-able dict; `format_report` prints it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.data.features import STATE, views_of
from mvd_pipeline.data.hub import open_dataset, read_provenance
from mvd_pipeline.data.metadata import read_info
from mvd_pipeline.envs import get_task_spec, make_env
from mvd_pipeline.envs.experts import reacher_finger
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, check_model_task, env_settings, load_checkpoint
from mvd_pipeline.runs.probe import episode_features, read_states
from mvd_pipeline.stages.agent_policy import AgentPolicy
from mvd_pipeline.stages.evaluate import EVAL_SEED, evaluate_agent
from mvd_pipeline.stages.policies import POLICIES, ExpertPolicy, check_policy, make_policy
from mvd_pipeline.stages.rollout import play_episode
from mvd_pipeline.views import check_views

WHATS = ("reach", "plan", "parked", "imagination", "finger", "reward-targets")
REACHER_ONLY = ("finger", "reward-targets")  # need the finger and the target (state groups arm_angles, to_target)
FAR = 0.1  # a target this far from the arena's centre or more is far: the parked finger misses it
RANDOM_STEPS = 20  # reach: random actions first, so that the arm starts somewhere
UNREWARDED = 0.3  # parked: a seed whose true reward a step is below this earns (almost) nothing
FINGER_STEPS = 100  # finger: the last steps averaged
DEFAULT_SEEDS = {"reach": 20, "plan": 10, "parked": 10, "imagination": 4, "finger": 10}
DEFAULT_HORIZON = {"reach": 15, "plan": 30, "imagination": 15}
DEFAULT_STEPS = {"parked": 100, "imagination": 300, "finger": None}  # None: the task's episode length
# The options that apply to each diagnostic beyond --seeds and --first-seed (refused elsewhere).
OPTIONS = {
    "horizon": ("reach", "plan", "imagination"),
    "steps": ("parked", "imagination", "finger"),
    "policy": ("imagination",),
    "noise": ("imagination",),
    "random_segments": ("imagination",),
    "dataset": ("reward-targets",),
}


# ------------------------------------------------------------------------------------------------
# Playing while the model filters


class _Filtering:
    """A policy for `play_episode`: the agent filters every frame and the action really executed;
    `behaviour` chooses it (None: the agent's deterministic actor). `states` keeps the filtered
    (h, z) of each step, after its frame and before its action."""

    def __init__(self, agent, views: list[str], behaviour=None):
        self.policy = AgentPolicy(agent, views, deterministic=True)
        self.behaviour = behaviour
        self.states: list[tuple[torch.Tensor, torch.Tensor]] = []

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        if self.behaviour is not None:
            self.behaviour.reset(seed)
        self.states = []

    def act(self, observation) -> np.ndarray:
        action = self.policy.act(observation)  # filters the new frame
        if self.behaviour is not None:
            action = np.asarray(self.behaviour.act(observation), np.float32)
            self.policy.prev_action = torch.from_numpy(action)[None]  # the model conditions on what was executed
        self.states.append((self.policy.state["deter"].clone(), self.policy.state["stoch"].clone()))
        return action


class _RandomThen:
    """Uniform random actions from `rng` for the first `steps` steps of an episode, then `then`."""

    def __init__(self, rng: np.random.Generator, steps: int, then, action_dim: int):
        self.rng, self.steps, self.then, self.action_dim, self.t = rng, steps, then, action_dim, 0

    def reset(self, seed: int) -> None:
        self.then.reset(seed)
        self.t = 0

    def act(self, observation) -> np.ndarray:
        self.t += 1
        if self.t <= self.steps:
            return self.rng.uniform(-1, 1, self.action_dim).astype(np.float32)
        return self.then.act(observation)


def _play(agent, env, views: list[str], seed: int, behaviour=None):
    """One episode (the env's length); returns the EpisodeRecord and the filtered states."""
    policy = _Filtering(agent, views, behaviour)
    episode = play_episode(env, policy, seed=seed)
    return episode, policy.states


# ------------------------------------------------------------------------------------------------
# What the model predicts


def _open_loop_feat(agent, state, actions: torch.Tensor) -> torch.Tensor:
    """The features (H, F) along the prior rolled from `state` (h, z) with `actions` (H, A)."""
    rolled = agent.imagine({"deter": state[0], "stoch": state[1]}, actions[None])
    return agent.world_model.feat(rolled["deter"], rolled["stoch"])[0]


def _open_loop_rewards(agent, state, actions: torch.Tensor) -> np.ndarray:
    """The reward head (H,) along the prior rolled from `state` with the given actions (H, A)."""
    return agent.world_model.reward(_open_loop_feat(agent, state, actions)).float().cpu().numpy()


def _actor_plan(agent, state, horizon: int) -> tuple[torch.Tensor, np.ndarray]:
    """The deterministic actor in imagination from `state`: its actions (H, A) and rewards (H,)."""
    wm, (h, z), actions, rewards = agent.world_model, state, [], []
    for _ in range(horizon):
        action = agent.behavior.actor(wm.feat(h, z), True)
        h, z = wm.rssm.img_step(h, z, action)
        actions.append(action[0])
        rewards.append(float(wm.reward(wm.feat(h, z))[0]))
    return torch.stack(actions), np.array(rewards)


def _posterior_reward(agent, state) -> float:
    """The reward head on a filtered state: the reward of arriving there, as the model sees it."""
    return float(agent.world_model.reward(agent.world_model.feat(*state)))


def _actions(episode) -> torch.Tensor:
    return torch.from_numpy(np.asarray(episode.action, np.float32))


# ------------------------------------------------------------------------------------------------
# Reacher geometry from the recorded state


def _group_slices(spec) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in spec.state_groups:
        out[name] = slice(start, start + size)
        start += size
    return out


def _reacher(spec) -> dict[str, slice] | None:
    """The state's slices of a reacher task (arm_angles, to_target, velocity); None for other tasks."""
    groups = _group_slices(spec)
    return groups if {"arm_angles", "to_target"} <= set(groups) else None


def _finger_and_target(groups: dict[str, slice], states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L, 2) each from states (L, S): the finger by the arm's kinematics, the target = finger + to_target."""
    finger = reacher_finger(states[:, groups["arm_angles"]])
    return finger, finger + states[:, groups["to_target"]]


def _target_distance(groups, state: np.ndarray) -> float | None:
    """How far the target lies from the arena's centre (None: no target)."""
    if groups is None:
        return None
    return float(np.linalg.norm(_finger_and_target(groups, np.asarray(state)[None])[1][0]))


def _mean(x) -> float:
    x = np.asarray(x, np.float64)
    return float(x.mean()) if x.size else float("nan")


def _corr(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 2 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


# ------------------------------------------------------------------------------------------------
# The diagnostics


def reach(agent, env, views: list[str], seeds: list[int], horizon: int, groups) -> dict:
    """RANDOM_STEPS random actions (the arm somewhere), then the scripted expert for `horizon` steps.
    From the filtered state after the random steps, the reward predicted k = 1..horizon steps on,
    three ways: the posterior at step k (images seen), the prior rolled open loop with the expert's
    actions, and the prior with the deterministic actor choosing in imagination; 'truth' is the real
    reward of the expert's steps. A prior that does not carry the expert's arrival cannot teach the
    actor to reach; an imagined plan worth more than the truth is one the actor exploits."""
    rng = np.random.default_rng(0)  # the random steps: one stream over the seeds
    expert = ExpertPolicy(env)
    rows = []
    for seed in seeds:
        behaviour = _RandomThen(rng, RANDOM_STEPS, expert, env.spec.action_dim)
        episode, states = _play(agent, env, views, seed, behaviour)
        start = states[RANDOM_STEPS]
        window = slice(RANDOM_STEPS, RANDOM_STEPS + horizon)
        distance = _target_distance(groups, episode.state[0])
        rows.append(
            {
                "seed": seed,
                "target_distance": distance,
                "far": None if distance is None else distance >= FAR,
                "truth": [float(r) for r in episode.reward[window]],
                "posterior": [_posterior_reward(agent, states[RANDOM_STEPS + k]) for k in range(1, horizon + 1)],
                "open_loop": [float(r) for r in _open_loop_rewards(agent, start, _actions(episode)[window])],
                "actor": [float(r) for r in _actor_plan(agent, start, horizon)[1]],
            }
        )
    keys = ("truth", "posterior", "open_loop", "actor")
    far = [r for r in rows if r["far"]]
    return {
        "rows": rows,
        "far_targets": len(far) if groups is not None else None,
        "per_step": {k: np.mean([r[k] for r in rows], 0).tolist() for k in keys},
        "per_step_far": {k: np.mean([r[k] for r in far], 0).tolist() for k in keys} if far else None,
        "sums": {k: float(np.mean([sum(r[k]) for r in rows])) for k in keys},
    }


def plan(agent, env, views: list[str], seeds: list[int], horizon: int, groups) -> dict:
    """From each episode's first frame, over `horizon` steps: the real reward the expert and the
    deterministic actor earn, and the model's reward sum and value-bootstrapped return (discounted,
    plus the critic's value at the end) for the expert's actions and for the actor's plan in
    imagination, with the critic's value v(s0) of the first state. A model that rates the actor's
    plan above the expert's makes the actor-critic right, under its model, to keep its plan."""
    wm, gamma = agent.world_model, agent.behavior.config.discount
    discounts = gamma ** torch.arange(horizon, dtype=torch.float32)

    def model_value(state, actions) -> tuple[float, float]:
        feat = _open_loop_feat(agent, state, actions)
        reward, value = wm.reward(feat).float(), agent.behavior.critic(feat)[-1]
        return float(reward.sum()), float((discounts * reward).sum() + gamma**horizon * value)

    expert, rows = ExpertPolicy(env), []
    for seed in seeds:
        expert_episode, states = _play(agent, env, views, seed, expert)
        actor_episode, _ = _play(agent, env, views, seed)
        start = states[0]
        expert_sum, expert_return = model_value(start, _actions(expert_episode))
        actor_sum, actor_return = model_value(start, _actor_plan(agent, start, horizon)[0])
        distance = _target_distance(groups, expert_episode.state[0])
        rows.append(
            {
                "seed": seed,
                "target_distance": distance,
                "far": None if distance is None else distance >= FAR,
                "real_expert": float(expert_episode.reward.sum()),
                "real_actor": float(actor_episode.reward.sum()),
                "model_sum_expert": expert_sum,
                "model_sum_actor": actor_sum,
                "model_return_expert": expert_return,
                "model_return_actor": actor_return,
                "value_start": float(agent.behavior.critic(wm.feat(*start))),
            }
        )
    keys = [k for k in rows[0] if k not in ("seed", "target_distance", "far")]
    split = (
        {"all": rows}
        if groups is None
        else {"near": [r for r in rows if not r["far"]], "far": [r for r in rows if r["far"]]}
    )
    return {
        "rows": rows,
        "means": {
            name: {"seeds": len(part), **{k: _mean([r[k] for r in part]) for k in keys}} for name, part in split.items()
        },
    }


def parked(agent, env, views: list[str], seeds: list[int], steps: int, groups) -> dict:
    """The deterministic actor plays `steps` steps (as `mvd eval`); over the last half, where it has
    settled, the true reward a step against the reward head read from the filtered posterior (the
    head at step t predicts the reward of arriving there, reward t - 1). A head that predicts reward
    where the actor earns none is fooled on the actor's own states: the actor parks where the model
    says it pays."""
    last = steps // 2
    rows = []
    for seed in seeds:
        policy = AgentPolicy(agent, views, deterministic=True, record_features=True)
        episode = play_episode(env, policy, seed=seed)
        features = torch.from_numpy(np.stack(policy.features[steps - last :]))
        rows.append(
            {
                "seed": seed,
                "target_distance": _target_distance(groups, episode.state[0]),
                "true": _mean(episode.reward[steps - last - 1 : steps - 1]),
                "predicted": float(agent.world_model.reward(features).float().mean()),
            }
        )
    unrewarded = [r for r in rows if r["true"] < UNREWARDED]
    return {
        "window": last,
        "rows": rows,
        "unrewarded": {
            "below": UNREWARDED,
            "seeds": len(unrewarded),
            "predicted": _mean([r["predicted"] for r in unrewarded]),
        },
    }


def imagination(agent, env, views: list[str], seeds: list[int], horizon: int, behaviour, policy: str) -> dict:
    """Real episodes of the actor (deterministic), or of `behaviour` (the expert, random) with the
    model filtering what it did; from the filtered state at the start of every `horizon`-step window,
    the prior rolled forward twice: open loop with the actions really executed (the model's dynamics
    and reward head alone) and with the actor choosing in imagination (what the actor-critic learns
    from). A model that predicts reward the environment never gives, on the actor's own states, is
    exploited; one that under-predicts the expert's cannot teach its actor that plan."""
    rows = []
    for seed in seeds:
        episode, states = _play(agent, env, views, seed, behaviour)
        actions = _actions(episode)
        for t in range(0, len(states) - horizon, horizon):
            h, z = states[t]
            rows.append(
                {
                    "seed": seed,
                    "start": t,
                    "real": float(episode.reward[t : t + horizon].sum()),
                    "open_loop": float(_open_loop_rewards(agent, (h, z), actions[t : t + horizon]).sum()),
                    "actor": float(_actor_plan(agent, (h, z), horizon)[1].sum()),
                }
            )
    real, open_loop = np.array([r["real"] for r in rows]), np.array([r["open_loop"] for r in rows])
    return {
        "policy": policy,
        "windows": len(rows),
        "rows": rows,
        "real": _mean(real),
        "open_loop": _mean(open_loop),
        "actor": _mean([r["actor"] for r in rows]),
        "open_loop_mae": _mean(np.abs(open_loop - real)),
    }


def finger(agent, task: str, views: list[str], seeds: list[int], steps: int | None, action_repeat, groups) -> dict:
    """Where the actor puts the finger: the episodes played as `mvd eval` plays them; per seed the
    return, the target, and the finger's mean position, spread and distance to the target over the
    last FINGER_STEPS steps (all of a shorter episode). An actor whose finger ends on one spot
    whatever the target has learned the best policy that does not look at the target."""
    data: list = []
    returns, _ = evaluate_agent(
        agent, task, views, len(seeds), seed=seeds[0], episode_steps=steps, action_repeat=action_repeat, probe_data=data
    )
    rows, last = [], min(FINGER_STEPS, min(len(states) for _, states in data))
    for seed, ret, (_, states) in zip(seeds, returns, data):
        tip, target = _finger_and_target(groups, states)
        end = tip[-last:]
        rows.append(
            {
                "seed": seed,
                "return": float(ret),
                "target": target[0].tolist(),
                "target_distance": float(np.linalg.norm(target[0])),
                "finger": end.mean(0).tolist(),
                "spread": float(end.std(0).mean()),
                "distance": float(np.linalg.norm(end - target[0], axis=1).mean()),
            }
        )
    return {"last_steps": last, "rows": rows}


def _reward_frames(agent, episodes: list[dict], features: list[np.ndarray], states: dict, groups):
    """Per step (but each episode's first, which arrived nowhere) of all episodes: the episode, the
    reward received on arriving there (the model's r_t), the head's prediction from the filtered
    state, |target|, the finger-target distance and the joint speed. Six arrays (N,)."""
    parts = []
    for e, d in enumerate(episodes):
        true = np.zeros(len(d["reward"]), np.float32)
        true[1:] = d["reward"][:-1]  # row t's reward is received after its action, on arriving at t + 1
        predicted = agent.world_model.reward(torch.from_numpy(features[e])).float().cpu().numpy()
        tip, target = _finger_and_target(groups, states[e])
        speed = np.abs(states[e][:, groups["velocity"]]).sum(1) if "velocity" in groups else np.zeros(len(true))
        distance = np.linalg.norm(target - tip, axis=1)
        parts.append(
            np.stack([np.full(len(true), e), true, predicted, np.linalg.norm(target, axis=1), distance, speed], 1)[1:]
        )
    ep, *rest = np.concatenate(parts).T
    return (ep.astype(int), *rest)


def _stats(r: np.ndarray, p: np.ndarray, sel: np.ndarray) -> dict:
    return {"frames": int(sel.sum()), "true": _mean(r[sel]), "predicted": _mean(p[sel])}


def reward_targets(agent, views: list[str], dataset, root: Path, groups) -> dict:
    """The reward head on every episode of a dataset (new targets: the common probe set), filtered
    with posterior modes as `mvd probe` filters; the predicted reward of every step against the
    reward received on arriving there, split by the target's distance from the centre (where parking
    pays), by finger-target distance, by the policy that played each episode (the dataset's
    provenance) and per episode. A head right or wrong for whole episodes has learned which episode
    it is in, not where the finger is."""
    path = open_dataset(dataset, root)
    columns = read_info(path)["features"]
    if STATE not in columns:
        raise UserError(
            f"{path} has no {STATE} feature, so there is no finger or target; use a dataset recorded by `mvd collect`"
        )
    check_views(views, views_of(columns), path.name, "diagnose with a dataset of the model's task and cameras")
    cache = EpisodeCache.load_or_build(path, views=views, image_size=agent.image_size, progress=False)
    n = cache.num_episodes
    states = read_states(path, range(n))
    episodes = [cache.episode(e) for e in range(n)]
    features = episode_features(agent, episodes, views, [("all", views)])["all"]
    played = [e.get("policy", "unknown") for e in read_provenance(path) for _ in range(e.get("episodes_added", 0))]
    played = played if len(played) == n else ["unknown"] * n
    ep, r, p, target_r, dist, speed = _reward_frames(agent, episodes, features, states, groups)
    near = target_r < FAR
    split = {}
    for name, sel in (("near", near), ("far", ~near)):
        on, off = sel & (r > 0.5), sel & (r < 0.5)
        split[name] = {
            "frames": int(sel.sum()),
            "rewarded": int(on.sum()),
            "predicted_rewarded": _mean(p[on]),
            "predicted_unrewarded": _mean(p[off]),
            "corr": _corr(r[sel], p[sel]),
        }
    bins = ((0, 0.03), (0.03, 0.06), (0.06, 0.1), (0.1, 0.2), (0.2, 1))
    by_distance = [{"from": lo, "to": hi, **_stats(r, p, ~near & (dist >= lo) & (dist < hi))} for lo, hi in bins]
    policy_of, slow = np.array(played)[ep], speed < np.median(speed)
    by_policy = [
        {"policy": name, "pace": pace, **_stats(r, p, (policy_of == name) & pick & (dist >= FAR))}
        for name in dict.fromkeys(played)
        for pace, pick in (("slow", slow), ("fast", ~slow))
    ]
    per_episode = [
        {
            "episode": e,
            "policy": played[e],
            "target_distance": float(target_r[ep == e][0]),
            "mse": _mean((r[ep == e] - p[ep == e]) ** 2),
            **_stats(r, p, ep == e),
        }
        for e in range(n)
    ]
    return {
        "dataset": str(path),
        "episodes": n,
        "frames": int(len(r)),
        "true": _mean(r),
        "predicted": _mean(p),
        "corr": _corr(r, p),
        "mse": _mean((r - p) ** 2),
        "mean_predictor_mse": float(r.var()),
        "targets": split,
        "far_by_finger_distance": by_distance,
        "unrewarded_by_policy": by_policy,
        "per_episode": per_episode,
    }


# ------------------------------------------------------------------------------------------------
# The entry


def _check_options(what: str, given: dict, counts: dict) -> None:
    """One-line errors for an unknown diagnostic, an option it does not use, or a count below 1."""
    if what not in WHATS:
        raise UserError(f"unknown --what {what!r}; known: {', '.join(WHATS)}")
    for option, value in given.items():
        if value is not None and what not in OPTIONS[option]:
            flag = "--" + option.replace("_", "-")
            raise UserError(
                f"{flag} does not apply to --what {what} (it applies to {', '.join(OPTIONS[option])}); drop it"
            )
    for option, value in counts.items():
        if value is not None and value < (0 if option == "first_seed" else 1):
            flag = "--" + option.replace("_", "-")
            raise UserError(f"{flag} must be at least {0 if option == 'first_seed' else 1}, not {value}")


def diagnose(
    run: Path | str,
    task: str,
    what: str,
    seeds: int | None = None,
    *,
    first_seed: int | None = None,
    horizon: int | None = None,
    steps: int | None = None,
    policy: str | None = None,
    noise: float | None = None,
    random_segments: float | None = None,
    dataset: str | Path | None = None,
    root: Path = Path("datasets"),
    device: str = "cpu",
) -> dict:
    """Run one diagnostic (`WHATS`) of a run's newest checkpoint (or a checkpoint) on `task`.

    seeds: episodes, played on seeds first_seed + i (default `mvd eval`'s, EVAL_SEED + i). horizon:
    imagined steps; steps: agent steps per episode (defaults: DEFAULT_HORIZON, DEFAULT_STEPS).
    policy, noise, random_segments (imagination): who acts, as `mvd collect`'s options. dataset
    (reward-targets): a dataset folder or Hub id. An option the diagnostic does not use is refused.
    Every check comes before the model is loaded; the result is JSON-able (NaN where undefined)."""
    given = {"horizon": horizon, "steps": steps, "policy": policy, "noise": noise, "random_segments": random_segments}
    _check_options(
        what,
        {**given, "dataset": dataset},
        {"seeds": seeds, "first_seed": first_seed, "horizon": horizon, "steps": steps},
    )
    if what == "reward-targets" and (seeds is not None or first_seed is not None):
        raise UserError(
            "--seeds and --first-seed do not apply to --what reward-targets (it reads --dataset); drop them"
        )
    if what == "reward-targets" and dataset is None:
        raise UserError("--what reward-targets needs --dataset (a dataset folder or Hub id with observation.state)")
    spec = get_task_spec(task)
    groups = _reacher(spec)
    if what in REACHER_ONLY and groups is None:
        raise UserError(f"--what {what} needs a reacher task (a finger and a target), not {task!r}")
    checkpoint = load_checkpoint(run)
    views = list(checkpoint.state["dataset"]["views"])
    check_model_task(checkpoint, task, "diagnose on the task the model was trained for")
    horizon = horizon or DEFAULT_HORIZON.get(what)
    steps = steps or DEFAULT_STEPS.get(what)
    if what == "imagination":
        policy = policy or "actor"
        if policy != "actor" and policy not in POLICIES:
            raise UserError(f"unknown --policy {policy!r} for --what imagination; known: actor, {', '.join(POLICIES)}")
        if policy == "actor" and (noise or random_segments):
            raise UserError(
                "--noise and --random-segments apply to --policy expert (the actor plays its own mode); drop them"
            )
        if policy != "actor":
            check_policy(
                policy,
                task,
                views,
                int(checkpoint.agent_description["image_size"]),
                noise or 0.0,
                random_segments or 0.0,
            )
        if steps <= horizon:
            raise UserError(f"--steps ({steps}) must exceed --horizon ({horizon}): no window of {horizon} steps fits")
    if what == "parked" and steps < 2:
        raise UserError(f"--steps must be at least 2 for --what parked (its last half is read), not {steps}")
    n = seeds or DEFAULT_SEEDS.get(what, 0)
    seed_list = [(EVAL_SEED if first_seed is None else first_seed) + i for i in range(n)]

    torch.manual_seed(0)  # the posterior and prior samples: reruns agree
    agent = agent_from_checkpoint(checkpoint, device)
    agent.eval()
    settings = env_settings(checkpoint, task)
    result: dict = {
        "what": what,
        "task": task,
        "checkpoint": str(checkpoint.path),
        "step": checkpoint.step,
        "method": checkpoint.agent_description["method"],
        "views": views,
        "seeds": seed_list,
    }

    with torch.no_grad(), agent.autocast():
        if what == "finger":
            result.update(finger(agent, task, views, seed_list, steps, settings["action_repeat"], groups))
        elif what == "reward-targets":
            del result["seeds"]
            result.update(reward_targets(agent, views, dataset, root, groups))
        else:  # played here, in one env of the episodes' length
            episode_steps = RANDOM_STEPS + horizon + 1 if what == "reach" else horizon if what == "plan" else steps
            env = make_env(task, seed=0, views=views, episode_steps=episode_steps, **settings)
            try:
                if what == "reach":
                    result.update(reach(agent, env, views, seed_list, horizon, groups))
                elif what == "plan":
                    result.update(plan(agent, env, views, seed_list, horizon, groups))
                elif what == "parked":
                    result.update(parked(agent, env, views, seed_list, steps, groups))
                else:
                    behaviour = (
                        None if policy == "actor" else make_policy(policy, env, noise or 0.0, random_segments or 0.0)
                    )
                    result.update(imagination(agent, env, views, seed_list, horizon, behaviour, policy))
            finally:
                env.close()
    result["settings"] = {k: v for k, v in (("horizon", horizon), ("steps", steps)) if what in OPTIONS[k]}
    return result


# ------------------------------------------------------------------------------------------------
# The report


def _f(x, spec: str = ".2f") -> str:
    return "n/a" if x is None or not np.isfinite(x) else format(x, spec)


def _report_reach(r: dict) -> list[str]:
    keys, far = ("truth", "posterior", "open_loop", "actor"), r["per_step_far"]
    targets = "" if r["far_targets"] is None else f", {r['far_targets']} far targets"
    lines = [
        f"{len(r['rows'])} seeds{targets}; reward predicted k steps after the {RANDOM_STEPS} random ones (seed mean)",
        " k  truth  posterior  prior+expert's actions  actor in imagination" + ("  [far targets]" if far else ""),
    ]
    for k in range(len(r["per_step"]["truth"])):
        line = f"{k + 1:2d}  " + "  ".join(f"{r['per_step'][key][k]:5.2f}" for key in keys)
        lines.append(line + ("    [" + " ".join(f"{far[key][k]:5.2f}" for key in keys) + "]" if far else ""))
    lines.append("sums: " + " ".join(f"{key} {r['sums'][key]:.1f}" for key in keys))
    return lines


def _report_plan(r: dict) -> list[str]:
    keys = [k for k in r["rows"][0] if k not in ("seed", "target_distance", "far")]
    lines = [
        "seed |target| | real: expert actor | model reward sum: expert's actions, actor's plan | "
        "model return: the same | v(s0)"
    ]
    for row in r["rows"]:
        lines.append(f"{row['seed']} {_f(row['target_distance']):>5s} " + " ".join(f"{row[k]:6.1f}" for k in keys))
    for name, m in r["means"].items():
        lines.append(f"{name} ({m['seeds']} seeds): " + " ".join(f"{_f(m[k], '6.1f')}" for k in keys))
    return lines


def _report_parked(r: dict) -> list[str]:
    lines = [
        f"seed {row['seed']}: |target| {_f(row['target_distance'])} | last {r['window']} steps: true "
        f"{row['true']:.2f} predicted from the posterior {row['predicted']:.2f}"
        for row in r["rows"]
    ]
    u = r["unrewarded"]
    return lines + [
        f"seeds with true < {u['below']}: {u['seeds']}; the head predicts {_f(u['predicted'])} a step there"
    ]


def _report_imagination(r: dict) -> list[str]:
    return [
        f"{r['windows']} windows of {r['settings']['horizon']} steps from the {r['policy']}'s real episodes, "
        "reward summed per window:",
        f"  real {_f(r['real'])}   model, executed actions {_f(r['open_loop'])}   "
        f"model, actor in imagination {_f(r['actor'])}",
        f"  mean absolute error of the model with the executed actions: {_f(r['open_loop_mae'])}",
    ]


def _report_finger(r: dict) -> list[str]:
    xy = "({0:+.2f},{1:+.2f})".format
    return [
        f"seed {row['seed']}: return {row['return']:5.0f} target {xy(*row['target'])} "
        f"|t|={row['target_distance']:.2f}  finger last-{r['last_steps']} mean {xy(*row['finger'])} "
        f"spread {row['spread']:.2f}  dist {row['distance']:.2f}"
        for row in r["rows"]
    ]


def _report_reward_targets(r: dict) -> list[str]:
    def stats(b: dict) -> str:
        return f"frames {b['frames']:5d}, true {_f(b['true'], '.3f')}, predicted {_f(b['predicted'], '.3f')}"

    lines = [
        f"{r['frames']} frames of {r['episodes']} episodes of {Path(r['dataset']).name}",
        f"overall: true reward mean {r['true']:.3f}, predicted {r['predicted']:.3f}, corr {_f(r['corr'], '+.2f')}, "
        f"mse {r['mse']:.4f} (mean predictor {r['mean_predictor_mse']:.4f})",
    ]
    for name, label in (("near", f"target near centre (<{FAR})"), ("far", f"target far (>={FAR})")):
        s = r["targets"][name]
        lines.append(
            f"  {label}: frames {s['frames']}, rewarded {s['rewarded']}: predicted when rewarded "
            f"{_f(s['predicted_rewarded'], '.3f')}, when not {_f(s['predicted_unrewarded'], '.3f')}; "
            f"corr {_f(s['corr'], '+.2f')}"
        )
    for b in r["far_by_finger_distance"]:
        lines.append(f"  target far, finger-target distance [{b['from']:.2f},{b['to']:.2f}): {stats(b)}")
    lines.append(f"  unrewarded frames (finger >= {FAR} from the target), by policy and joint speed (median split):")
    lines += [f"    {b['policy']} {b['pace']}: {stats(b)}" for b in r["unrewarded_by_policy"]]
    lines += [
        f"    episode {e['episode']:2d} ({e['policy']}): true {e['true']:.3f} predicted {e['predicted']:.3f} "
        f"|target| {e['target_distance']:.2f} mse {e['mse']:.3f}"
        for e in r["per_episode"]
    ]
    return lines


REPORTS = {
    "reach": _report_reach,
    "plan": _report_plan,
    "parked": _report_parked,
    "imagination": _report_imagination,
    "finger": _report_finger,
    "reward-targets": _report_reward_targets,
}


def format_report(result: dict) -> str:
    """The printed form of `diagnose`'s result: a header line, then the diagnostic's table."""
    head = f"{result['what']}: {result['method']} step {result['step']} ({result['checkpoint']}) on {result['task']}"
    return "\n".join([head, *REPORTS[result["what"]](result)])
