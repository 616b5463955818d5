"""Save a PNG contact sheet of a task's views, to check camera placement by eye.

    python -m mvd_pipeline.envs.preview TASK [--out FILE.png] [--views a,b] [--size 64] [--steps 40]
        [--every 10] [--scale 4] [--seed 0]

Rows are views, columns are time (a random policy, every `--every` agent steps), each image
upscaled `--scale` times with nearest-neighbour so the 64x64 pixels stay visible.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from mvd_pipeline.envs import make_env
from mvd_pipeline.image_size import IMAGE_SIZE


def contact_sheet(task: str, *, views=None, size: int = IMAGE_SIZE, steps: int = 40, every: int = 10, seed: int = 0):
    """(rows = views, columns = steps 0, every, 2*every, ...) uint8 image of the task's frames."""
    env = make_env(task, size=size, seed=seed, views=views, episode_steps=max(steps, 1))
    try:
        rng = np.random.default_rng(seed)
        shots = [env.reset().images]
        for t in range(1, steps + 1):
            images = env.step(rng.uniform(env.action_low, env.action_high)).images
            if t % every == 0:
                shots.append(images)
        return np.concatenate([np.concatenate([s[v] for s in shots], axis=1) for v in env.views], axis=0)
    finally:
        env.close()


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description="Save a PNG of a task's camera views over time.")
    p.add_argument("task")
    p.add_argument("--out", type=Path)
    p.add_argument("--views")
    p.add_argument("--size", type=int, default=IMAGE_SIZE)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--scale", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    sheet = contact_sheet(a.task, views=a.views, size=a.size, steps=a.steps, every=max(a.every, 1), seed=a.seed)
    out = a.out or Path(f"{a.task}_views.png")
    h, w = sheet.shape[:2]
    Image.fromarray(sheet).resize((w * a.scale, h * a.scale), Image.NEAREST).save(out)
    print(out)
    return out


if __name__ == "__main__":
    main()
