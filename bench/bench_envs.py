"""Bare environment speed: agent steps per second (step + render of the default views), random policy.

    .venv/bin/python bench/bench_envs.py [--steps N] [--size S] [--tasks a,b] [--samples K]

Each task is measured in its own fresh process (dm_control and robosuite never share one), after a
warm-up reset and a few steps; the timed loop includes the resets at episode ends, as collection does.
Other benches import `bare_env_steps_per_second(task, steps, seed=0)`:

    sys.path.insert(0, "bench"); from bench_envs import bare_env_steps_per_second
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_MARK = "BENCH_ENVS "


def _measure_here(task: str, steps: int, seed: int = 0, size: int = 64) -> dict:
    """Time `steps` random-policy agent steps of `task` in this process, rendered as the package renders."""
    import numpy as np

    import mvd_pipeline  # noqa: F401  (MUJOCO_GL before mujoco)
    from mvd_pipeline.envs import make_env, rendering

    t0 = time.perf_counter()
    env = make_env(task, size=size, seed=seed)
    env.reset()
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    for _ in range(5):  # warm-up: first frames compile shaders, fill caches
        env.step(rng.uniform(env.action_low, env.action_high))
    env.reset()
    resets = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        r = env.step(rng.uniform(env.action_low, env.action_high))
        if r.done:
            env.reset()
            resets += 1
    elapsed = time.perf_counter() - t0
    out = {
        "task": task,
        "views": list(env.views),
        "size": size,
        "steps": steps,
        "steps_per_s": steps / elapsed,
        "ms_per_step": 1e3 * elapsed / steps,
        "build_s": build_s,
        "resets": resets,
        "samples": rendering.offscreen_samples(),
        "state_dim": env.state_dim,
        "fps": env.spec.fps(env.action_repeat),
    }
    env.close()
    return out


def measure(task: str, steps: int, seed: int = 0, size: int = 64, samples: int | None = None) -> dict:
    """`_measure_here` in a fresh subprocess; returns its dict (`samples`: its multisampling, if given)."""
    from mvd_pipeline.envs.rendering import RENDER_SAMPLES_VARIABLE

    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", task, "--steps", str(steps),
           "--seed", str(seed), "--size", str(size)]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    if samples is not None:  # the variable every renderer reads, so a user's own setting cannot override it
        env[RENDER_SAMPLES_VARIABLE] = str(samples)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    lines = [line for line in proc.stdout.splitlines() if line.startswith(_MARK)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"bench worker for {task} failed (rc {proc.returncode}):\n{proc.stderr[-2000:]}")
    return json.loads(lines[-1][len(_MARK) :])


def bare_env_steps_per_second(task: str, steps: int, seed: int = 0) -> float:
    """Agent steps/s of `task` (step + render of its default views at 64x64), random policy.

    Runs in its own subprocess, so it is safe to call from a process that has loaded either simulator.
    """
    return float(measure(task, steps, seed)["steps_per_s"])


def main(argv=None) -> None:
    from mvd_pipeline.envs import TASKS

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=500, help="timed agent steps per task")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names")
    parser.add_argument(
        "--samples",
        type=int,
        default=None,
        help="offscreen multisampling [default: $MVD_RENDER_SAMPLES, else the package's; 0: off]",
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print one JSON line per task instead")
    args = parser.parse_args(argv)
    if args.worker:
        print(_MARK + json.dumps(_measure_here(args.worker, args.steps, args.seed, args.size)), flush=True)
        return
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    print(f"bare env speed: random policy, {args.steps} agent steps, {args.size}x{args.size}, "
          f"multisampling {'$MVD_RENDER_SAMPLES or the package default' if args.samples is None else args.samples}, "
          f"one process per task, {os.cpu_count()} CPUs, MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}")  # fmt: skip
    header = f"{'task':<16} {'views':<24} {'state':>5} {'fps':>5} {'steps/s':>8} {'ms/step':>8} {'build s':>8}"
    if not args.json:
        print(header)
        print("-" * len(header))
    for task in tasks:
        r = measure(task, args.steps, args.seed, args.size, args.samples)
        if args.json:
            print(json.dumps(r))
            continue
        print(f"{task:<16} {','.join(r['views']):<24} {r['state_dim']:>5} {r['fps']:>5g} "
              f"{r['steps_per_s']:>8.1f} {r['ms_per_step']:>8.2f} {r['build_s']:>8.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
