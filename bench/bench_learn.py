"""Learning check (a benchmark, not a test): mvdreamingv2 from scratch against a random policy.

For each task: `mvd finetune --from-scratch` with the small recipe for a wall-clock budget, then
`mvd eval` of the deterministic actor and of a uniform random policy on the same evaluation seeds.
Prints both returns and the environment steps reached.

Usage: .venv/bin/python bench/bench_learn.py [--minutes 9] [--tasks pendulum_dual,reacher_blind]
       [--recipe learn_small] [--device auto]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

RANDOM_SNIPPET = """
import json, sys
import numpy as np
from mvd_pipeline.envs import make_env
from mvd_pipeline.policies import RandomPolicy
from mvd_pipeline.rollout import play_episode
from mvd_pipeline.train.evaluate import EVAL_SEED
task, episodes = sys.argv[1], int(sys.argv[2])
env = make_env(task, seed=EVAL_SEED)
returns = [play_episode(env, RandomPolicy(env), seed=EVAL_SEED + i).episode_return for i in range(episodes)]
print(json.dumps(returns))
"""


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"},
                            stdin=subprocess.DEVNULL)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{result.stderr[-3000:]}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--minutes", type=float, default=9.0, help="finetune wall-clock budget per task")
    parser.add_argument("--tasks", default="pendulum_dual,reacher_blind")
    parser.add_argument("--recipe", default="learn_small")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes")
    parser.add_argument("--keep", type=Path, default=None, help="keep runs and datasets here")
    args = parser.parse_args()
    mvd = [sys.executable, "-m", "mvd_pipeline.cli"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        for task in args.tasks.split(","):
            run, dataset = base / f"learn-{task}", base / "datasets" / "bench" / f"learn-{task}"
            _run(mvd + ["finetune", "--task", task, "--from-scratch", "--method", "mvdreamingv2", "--recipe", args.recipe,
                        "--dataset", str(dataset), "--out", str(run), "--device", args.device, "--quiet",
                        "--set", f"finetune.max_minutes={args.minutes}"])
            summary_path = run / "eval" / "learn.json"
            _run(mvd + ["eval", str(run), "--task", task, "--episodes", str(args.episodes), "--json", str(summary_path),
                        "--device", "cpu"])
            agent = json.loads(summary_path.read_text())["results"][0]
            random_returns = json.loads(_run([sys.executable, "-c", RANDOM_SNIPPET, task, str(args.episodes)])
                                        .stdout.strip().splitlines()[-1])
            state = json.loads(sorted((run / "checkpoints").glob("step-*"))[-1].joinpath("state.json").read_text())
            curve = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
            evals = [(r["step"], r["return"]) for r in curve if r["split"] == "eval"]
            rows.append((task, state["counters"]["env_steps"], state["counters"]["updates"], agent["mean"], agent["std"],
                         sum(random_returns) / len(random_returns), evals))
    print(f"\nlearning check: mvdreamingv2 ({args.recipe}) from scratch, {args.minutes:g} min per task, "
          f"{args.episodes} evaluation episodes, same seeds for both policies")
    print(f"{'task':16s} {'env steps':>9s} {'updates':>8s} {'agent return':>16s} {'random return':>14s}")
    for task, steps, updates, mean, std, rand, evals in rows:
        print(f"{task:16s} {steps:9d} {updates:8d} {mean:9.1f} +- {std:4.1f} {rand:14.1f}")
        print(f"{'':16s} eval curve (env step: return): " + ", ".join(f"{s}: {r:.0f}" for s, r in evals))


if __name__ == "__main__":
    main()
