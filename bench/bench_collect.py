"""`mvd collect` throughput against the bare environment, 1 vs 2 workers, and the video PSNR.

For each task, in a fresh process each (robosuite and dm_control never share one):
- bare env agent-steps/s (step + render of the default views, random policy: bench_envs),
- `mvd collect` frames/s (the whole command: env + spool + background LeRobot writer, video on),
- their ratio (goal >= 0.85), and frames/s with --workers 2,
- the decode error (PSNR) of the video storage at 64x64 against the simulator's frames.

Usage: .venv/bin/python bench/bench_collect.py [--episodes 4] [--steps 250] [--tasks a,b]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_envs import bare_env_steps_per_second  # noqa: E402

DEFAULT_TASKS = ("pendulum_dual", "reacher_blind", "lift")


_COLLECT_SNIPPET = """
import json, sys
from pathlib import Path
from mvd_pipeline.stages.collect import CollectConfig, collect
if __name__ == "__main__":
    task, episodes, steps, workers, root = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
    r = collect(CollectConfig(task=task, episodes=episodes, episode_steps=steps, workers=workers, root=Path(root),
                              repo_id=f"bench/{task}-w{workers}"), show_progress=False)
    print(json.dumps({"all": r.frames_per_second, "steady": r.steady_frames_per_second, "startup": r.startup_seconds}))
"""


def _collect_fps(task: str, episodes: int, steps: int, workers: int, root: Path) -> dict:
    """`collect()` in a fresh process: frames/s over the whole call and once running."""
    script = root / "collect_snippet.py"
    script.write_text(_COLLECT_SNIPPET)
    out = subprocess.run(
        [sys.executable, str(script), task, str(episodes), str(steps), str(workers), str(root)],
        capture_output=True,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        timeout=3600,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


_PSNR_SNIPPET = """
import json, sys, numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from mvd_pipeline.envs import make_env
from mvd_pipeline.stages.policies import RandomPolicy
from mvd_pipeline.stages.rollout import play_episode
task, root, repo, steps = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
d = LeRobotDataset(repo, root=f"{root}/{repo}")
env = make_env(task, episode_steps=steps)
ep = play_episode(env, RandomPolicy(env), seed=0)
start = d.meta.episodes[0]["dataset_from_index"]
per_frame = []
for t in range(0, steps, max(1, steps // 50)):
    item = d[start + t]
    for v in env.views:
        got = item[f"observation.images.{v}"].numpy().transpose(1, 2, 0) * 255
        per_frame.append(float(np.mean((got.round() - ep.images[v][t].astype(np.float64)) ** 2)))
mse = float(np.mean(per_frame))
print(json.dumps({"psnr": 10 * np.log10(255**2 / mse), "psnr_min": 10 * np.log10(255**2 / max(per_frame))}))
"""


def _video_psnr(task: str, root: Path, repo: str, steps: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _PSNR_SNIPPET, task, str(root), repo, str(steps)],
        capture_output=True,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        timeout=3600,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks.split(","):
            bare = bare_env_steps_per_second(task, args.episodes * args.steps)
            one = _collect_fps(task, args.episodes, args.steps, 1, Path(tmp))
            two = _collect_fps(task, args.episodes, args.steps, 2, Path(tmp))
            psnr = _video_psnr(task, Path(tmp), f"bench/{task}-w1", args.steps)
            rows.append((task, bare, one, two, psnr))
    print(f"\nmvd collect, {args.episodes} episodes x {args.steps} steps, 64x64, video (AV1), random policy")
    print("collect/s: frames/s once running (after start-up); whole: including start-up (s) and the final write")
    print(
        f"{'task':16s} {'bare env/s':>10s} {'collect/s':>10s} {'ratio':>6s} {'whole/s':>8s} {'start s':>7s} "
        f"{'2 workers/s':>11s} {'2w whole/s':>10s} {'PSNR dB':>8s} {'min dB':>7s}"
    )
    for task, bare, one, two, psnr in rows:
        print(
            f"{task:16s} {bare:10.1f} {one['steady']:10.1f} {one['steady'] / bare:6.2f} {one['all']:8.1f} "
            f"{one['startup']:7.1f} {two['steady']:11.1f} {two['all']:10.1f} {psnr['psnr']:8.2f} {psnr['psnr_min']:7.2f}"
        )
    print("goal: ratio >= 0.85 (collect frames/s once running over bare env steps/s, 1 worker)")


if __name__ == "__main__":
    main()
