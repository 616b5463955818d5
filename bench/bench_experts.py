"""The scripted experts against the random policy, on the evaluation seeds; the numbers every doc quotes.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python bench/bench_experts.py [--episodes 30]
        [--tasks reacher_blind,pendulum_dual,lift] [--episode-steps 500] [--noise 0.3] [--json docs/baselines.json]

The protocol is `mvd eval --baselines`'s (`mvd_pipeline.stages.evaluate.baseline_returns`): episode i
is played on seed EVAL_SEED + i (1 000 000 + i; the env's reset and the policy's), for the task's
episode length (500 agent steps) at the task's action repeat, through the package's own loop
(`stages.rollout.play_episode`) and policies (`stages.policies.make_policy`). So an N-episode figure is
the mean of the first N returns of a longer run. Per task: random and expert return (mean +- std over
the episodes), the expert's success rate, and the expert with Gaussian action noise (`--noise 0`: not
played). Success = the episode's last step succeeds: lift: `info["success"]` (cube 4 cm above the
table); reacher/pendulum: the last agent step earns more than half its maximum reward (finger inside
the target / pole within 8 degrees of upright).

The experts never look at the images, so they are rendered at 16x16 (`--size`): the returns do not
depend on it (tests/test_baselines_doc.py replays episodes at `mvd eval`'s 64x64 and gets the same).
`reacher_blind`/`reacher_single`, `pendulum_dual`/`pendulum_single` and `lift`/`lift_single` share
physics and seeds (they differ in cameras only), so one of each pair is measured. Each simulator runs
in its own process.

`--json PATH` writes the per-episode returns and successes with the protocol, the command, the date
and the CPU; tasks already in the file and not measured now are kept (so lift, the slow one, can be
measured with fewer episodes by a second command). docs/baselines.json is that file.
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
if str(ROOT / "bench") not in sys.path:
    sys.path.insert(0, str(ROOT / "bench"))

EVAL_SEED = 1_000_000  # = mvd_pipeline.stages.evaluate.EVAL_SEED (not imported here: it pulls in torch)
_MARK = "BENCH_EXPERTS "
# Tasks that differ from the measured one in their cameras only (the same physics, seeds and reward).
SAME_EPISODES = {"reacher_single": "reacher_blind", "pendulum_single": "pendulum_dual", "lift_single": "lift"}


class _LastStep:
    """The env as `play_episode` uses it, keeping the last step (its info holds lift's success)."""

    def __init__(self, env):
        self.env, self.last = env, None

    def reset(self, seed=None):
        return self.env.reset(seed=seed)

    def step(self, action):
        self.last = self.env.step(action)
        return self.last


def _episodes(env, policy_name: str, noise: float, episodes: int) -> dict:
    from mvd_pipeline.stages.policies import make_policy
    from mvd_pipeline.stages.rollout import play_episode

    tracked = _LastStep(env)
    policy = make_policy(policy_name, env, noise=noise)
    returns, successes = [], []
    for i in range(episodes):
        record = play_episode(tracked, policy, seed=EVAL_SEED + i)  # as baseline_returns plays it
        returns.append(record.episode_return)
        last = tracked.last
        successes.append(bool(last.info.get("success", last.reward > 0.5 * env.action_repeat)))
    return {"returns": returns, "success": successes}


def _worker(tasks: list[str], episodes: int, episode_steps: int, noise: float, size: int) -> None:
    import mvd_pipeline  # noqa: F401  (MUJOCO_GL before mujoco)
    from mvd_pipeline.envs import make_env

    for task in tasks:
        start, cpu = time.perf_counter(), time.process_time()
        row = {"task": task}
        plays = [("random", "random", 0.0), ("expert", "expert", 0.0)]
        if noise > 0:
            plays.append(("noisy_expert", "expert", noise))
        for key, name, sigma in plays:
            # baseline_returns's env (the task's default views, seed EVAL_SEED), at `size`; a fresh one per
            # policy as there: a lift episode also depends on what its env played before (see docs/baselines.md)
            env = make_env(task, size=size, seed=EVAL_SEED, episode_steps=episode_steps)
            try:
                row.update(action_repeat=env.action_repeat, episode_steps=env.episode_steps)
                row[key] = _episodes(env, name, sigma, episodes)
            finally:
                env.close()
        row["wall_seconds"] = round(time.perf_counter() - start, 1)
        row["cpu_seconds"] = round(time.process_time() - cpu, 1)
        print(_MARK + json.dumps(row), flush=True)


def _git_commit() -> str | None:
    out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT)
    return out.stdout.strip() or None


def _compact(text: str) -> str:
    """JSON with every list of numbers or booleans on one line."""
    return re.sub(r"\[\s+([-\d.e,\s]+|[truefals,\s]+)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def write_baselines(path: Path, rows: list[dict], args, cpu: str) -> None:
    from mvd_pipeline.atomic import write_text_atomic

    old = json.loads(path.read_text()) if path.exists() else {}
    tasks = dict(old.get("tasks", {}))
    command = shlex.join(["python", "bench/bench_experts.py", *sys.argv[1:]])
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    for row in rows:
        entry = {
            "seed_base": EVAL_SEED,
            "episodes": args.episodes,
            "episode_steps": row["episode_steps"],
            "action_repeat": row["action_repeat"],
            "image_size": args.size,
            "noise": args.noise if "noisy_expert" in row else None,
            "command": command,
            "date": date,
            "cpu": cpu,
            "commit": _git_commit(),
            "wall_seconds": row["wall_seconds"],
            "cpu_seconds": row["cpu_seconds"],
        }
        for key in ("random", "expert", "noisy_expert"):
            if key in row:
                entry[key] = row[key]
        tasks[row["task"]] = entry
    data = {
        "about": (
            "Per-episode returns of the random policy and the scripted expert (and the expert with Gaussian "
            "action noise): the one place the docs' random/expert figures come from. Episode i is played on "
            "seed seed_base + i (env reset and policy reset), episode_steps agent steps at action_repeat, the "
            "protocol of `mvd eval --baselines` (stages/evaluate.py baseline_returns) and bench/bench_learn.py, "
            "so an N-episode figure is the mean +- std (population) of the first N returns. success: whether "
            "the episode's last step succeeds. same_episodes: tasks that differ from the one named in their "
            "cameras only (the same physics, seeds and reward), so their episodes are its episodes. Made by "
            "bench/bench_experts.py; see docs/baselines.md."
        ),
        "same_episodes": SAME_EPISODES,
        "tasks": dict(sorted(tasks.items())),
    }
    write_text_atomic(path, _compact(json.dumps(data, indent=2)) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--episode-steps", type=int, default=500)
    parser.add_argument("--noise", type=float, default=0.3, help="the noisy expert's sigma (0: not played)")
    parser.add_argument("--size", type=int, default=16, help="image size rendered (the policies never look)")
    parser.add_argument("--tasks", default="reacher_blind,pendulum_dual,lift")
    parser.add_argument("--json", type=Path, help="write (merge) the per-episode returns into this file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # internal: run these tasks in this process
    args = parser.parse_args()
    if args.worker:
        _worker(args.worker.split(","), args.episodes, args.episode_steps, args.noise, args.size)
        return

    from profile_update import cpu_name

    from mvd_pipeline.envs import TASK_SIMULATOR

    tasks = args.tasks.split(",")
    rows = []
    for simulator in ("dm_control", "robosuite"):
        group = [t for t in tasks if TASK_SIMULATOR[t] == simulator]
        if not group:
            continue
        cmd = [sys.executable, __file__, "--worker", ",".join(group), "--episodes", str(args.episodes)]
        cmd += ["--episode-steps", str(args.episode_steps), "--noise", str(args.noise), "--size", str(args.size)]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        found = [json.loads(line[len(_MARK) :]) for line in proc.stdout.splitlines() if line.startswith(_MARK)]
        if proc.returncode != 0 or len(found) != len(group):
            sys.exit(f"{simulator} worker failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
        rows += found

    import numpy as np

    def cell(result: dict) -> str:
        r = np.asarray(result["returns"])
        return f"{r.mean():.1f} +- {r.std():.1f}"

    cpu = cpu_name()
    print(f"{args.episodes} episodes of {args.episode_steps} agent steps, seeds {EVAL_SEED} + i; {cpu}")
    print(f"| task | random return | expert return | expert success | expert + noise {args.noise:g} | seconds |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        e = row["expert"]
        noisy = row.get("noisy_expert")
        noisy_cell = f"{cell(noisy)} ({np.mean(noisy['success']):.0%})" if noisy else "-"
        print(
            f"| {row['task']} | {cell(row['random'])} | {cell(e)} | {np.mean(e['success']):.0%} | {noisy_cell} | "
            f"{row['wall_seconds']:.0f} |"
        )
    if args.json:
        write_baselines(args.json, rows, args, cpu)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
