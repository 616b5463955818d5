"""The scripted experts against the random policy, on the same evaluation seeds.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python bench/bench_experts.py [--episodes 20] [--tasks a,b]
        [--episode-steps 500] [--noise 0.3]

Per task: random and expert return (mean +- std over episodes with seeds EVAL_SEED + i), the expert's
success rate, and the expert with Gaussian action noise. Success = the episode's last step succeeds:
lift: `info["success"]` (cube 4 cm above the table); reacher/pendulum: the last agent step earns
more than half its maximum reward (finger inside the target / pole within 8 degrees of upright).
The experts never look at the images, so they are rendered at 16x16 (returns do not depend on it);
`reacher_blind`/`reacher_single` and `lift`/`lift_single` share physics and seeds, so by default
one of each pair is measured. Each simulator runs in its own process.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

EVAL_SEED = 1_000_000  # = mvd_pipeline.stages.evaluate.EVAL_SEED (not imported: it pulls in torch)
_MARK = "BENCH_EXPERTS "


def _episodes(task: str, policy_name: str, noise: float, episodes: int, episode_steps: int) -> dict:
    import numpy as np

    import mvd_pipeline  # noqa: F401  (MUJOCO_GL before mujoco)
    from mvd_pipeline.envs import make_env
    from mvd_pipeline.stages.policies import make_policy

    env = make_env(task, size=16, episode_steps=episode_steps)
    policy = make_policy(policy_name, env, noise=noise)
    returns, successes = [], []
    try:
        for i in range(episodes):
            policy.reset(EVAL_SEED + i)
            outcome = env.reset(seed=EVAL_SEED + i)
            total = 0.0
            while not outcome.done:
                outcome = env.step(policy.act(outcome))
                total += outcome.reward
            returns.append(total)
            last = outcome.info.get("success", outcome.reward > 0.5 * env.action_repeat)  # lift: info; DMC: reward
            successes.append(bool(last))
    finally:
        env.close()
    return {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "success": float(np.mean(successes))}


def _worker(tasks: list[str], episodes: int, episode_steps: int, noise: float) -> None:
    for task in tasks:
        row = {"task": task}
        for key, name, sigma in (("random", "random", 0.0), ("expert", "expert", 0.0), ("noisy", "expert", noise)):
            row[key] = _episodes(task, name, sigma, episodes, episode_steps)
        print(_MARK + json.dumps(row), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--episode-steps", type=int, default=500)
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--tasks", default="reacher_single,pendulum_single,lift")
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # internal: run these tasks in this process
    args = parser.parse_args()
    if args.worker:
        _worker(args.worker.split(","), args.episodes, args.episode_steps, args.noise)
        return

    from mvd_pipeline.envs import TASK_SIMULATOR

    tasks = args.tasks.split(",")
    rows = []
    for simulator in ("dm_control", "robosuite"):
        group = [t for t in tasks if TASK_SIMULATOR[t] == simulator]
        if not group:
            continue
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            ",".join(group),
            "--episodes",
            str(args.episodes),
            "--episode-steps",
            str(args.episode_steps),
            "--noise",
            str(args.noise),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        found = [json.loads(line[len(_MARK) :]) for line in proc.stdout.splitlines() if line.startswith(_MARK)]
        if proc.returncode != 0 or len(found) != len(group):
            sys.exit(f"{simulator} worker failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
        rows += found

    print(f"{args.episodes} episodes of {args.episode_steps} agent steps, seeds {EVAL_SEED} + i")
    print(f"| task | random return | expert return | expert success | expert + noise {args.noise:g} |")
    print("|---|---|---|---|---|")
    for row in rows:
        r, e, n = row["random"], row["expert"], row["noisy"]
        print(
            f"| {row['task']} | {r['mean']:.1f} +- {r['std']:.1f} | {e['mean']:.1f} +- {e['std']:.1f} | "
            f"{e['success']:.0%} | {n['mean']:.1f} +- {n['std']:.1f} ({n['success']:.0%}) |"
        )


if __name__ == "__main__":
    main()
