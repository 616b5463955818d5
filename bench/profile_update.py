"""Where one update's time goes, by phase (runs/profiling.py), at the learn_small and the paper size.

    .venv/bin/python bench/profile_update.py                           # learn_small mvdreamingv2, 2 views
    .venv/bin/python bench/profile_update.py --size paper --method dreamerv2 --views 1
    .venv/bin/python bench/profile_update.py --time-only --repeats 5   # seconds per update, no profiler

Sizes: `learn_small` is recipes/learn_small.toml (8 x 32, 64x64); `paper` is bench_update.py's
measurement size (16 x 64, deter 512, the peers' size). The batch is synthetic (uniform pixels), so
the time is the model's, not the sampler's. Prints the CPU's name and the torch threads beside the
figures; run it on a quiet machine (`uptime`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import bench_config, synthetic_batch  # noqa: E402


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        names = [line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")]
        return names[0] if names else platform.processor()
    except OSError:
        return platform.processor()


def build(size: str, method: str, views: int, action_dim: int, overrides: list[str]):
    import torch

    from mvd_pipeline.config import Recipe, load_recipe
    from mvd_pipeline.models import Learner, build_agent

    if size == "learn_small":
        recipe = load_recipe("learn_small", overrides)
        shape = dict(batch=recipe.train.batch_size, seq=recipe.train.seq_len, image=64)
    else:
        agent_config, shape = bench_config(quick=False)
        recipe = load_recipe(None, overrides, base=Recipe(agent=agent_config))
    torch.manual_seed(0)
    agent = build_agent(method, views, action_dim, shape["image"], dataclasses.replace(recipe.agent, device="cpu"))
    return Learner(agent), synthetic_batch(shape["batch"], shape["seq"], views, action_dim, shape["image"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", choices=("learn_small", "paper"), default="learn_small")
    parser.add_argument("--method", default="mvdreamingv2")
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--action-dim", type=int, default=2, help="reacher: 2")
    parser.add_argument("--updates", type=int, default=2, help="profiled updates")
    parser.add_argument("--repeats", type=int, default=3, help="timed updates without the profiler")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="a recipe value")
    parser.add_argument("--time-only", action="store_true", help="only the unprofiled seconds per update")
    args = parser.parse_args()

    import torch

    from mvd_pipeline.runs.profiling import matmul_rate, profile_update, time_updates, update_flops

    if args.threads:
        torch.set_num_threads(args.threads)
    learner, batch = build(args.size, args.method, args.views, args.action_dim, args.set)
    bf16 = "bf16" if learner.agent.bf16 else "fp32"
    print(
        f"{args.size} {args.method} {args.views} view(s), {bf16}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {cpu_name()}, load {os.getloadavg()[0]:.2f}"
    )
    best, median = time_updates(learner, batch, args.repeats)
    print(f"update: best {best:.3f} s, median {median:.3f} s over {args.repeats}")
    flops, rate = update_flops(learner, batch), matmul_rate()
    print(
        f"work: {flops / 1e9:.1f} GFLOP of matrix products and convolutions an update; a 2048^3 matmul runs at "
        f"{rate / 1e9:.0f} GFLOP/s here, so the floor is {flops / rate:.3f} s and the best update ran at "
        f"{flops / best / 1e9:.0f} GFLOP/s ({flops / rate / best:.0%} of it)"
    )
    if args.time_only:
        return
    result = profile_update(learner, batch, args.updates)
    print(result.table())
    print()
    print(result.op_table())


if __name__ == "__main__":
    main()
