"""Pretrain benchmark: the sampler's share of one training step, and peak RSS against dataset size.

1. On a two-view pendulum dataset, time `SequenceSampler.sample()` with prefetch off (its full cost,
   as if it were not overlapped) against one `Learner.update` at the base recipe's size
   (DreamerV2 DMC: deter 200, 32x32 categorical, batch 16 x 50). Goal: sampler < 5% of a step.
2. Peak RSS of `mvd pretrain` (smoke model, same steps) on a small and a 4x larger dataset, each in
   a fresh process; the slope per 1k frames extrapolates to a 1M-frame two-view dataset (the cache
   lives on disk, so RSS should stay flat; goal under 4 GB).

Usage: .venv/bin/python bench/bench_pretrain.py [--episodes 8] [--steps 500]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RSS_SNIPPET = """
import json, sys
from pathlib import Path
from mvd_pipeline.config import load_recipe
from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.stages.pretrain import pretrain

def status():
    text = open("/proc/self/status").read()
    return {k: int(text.split(k + ":")[1].split()[0]) / 1024 for k in ("VmHWM", "VmRSS", "RssAnon", "RssFile")}

if __name__ == "__main__":
    dataset, out, steps = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    EpisodeCache.load_or_build(dataset, progress=False)
    build = status()["VmHWM"]
    with open("/proc/self/clear_refs", "w") as f:  # reset the peak: measure training alone
        f.write("5")
    recipe = load_recipe("smoke", [f"train.steps={steps}", "train.batch_size=16", "train.seq_len=50",
                                   f"train.eval_every={steps}", "train.device='cpu'", "recipe.method=mvdreamingv2"])
    pretrain(dataset, recipe, out, show_progress=False)
    print(json.dumps({"build_hwm": build, **status()}))
"""


def _dataset(root: Path, name: str, episodes: int, steps: int) -> Path:
    from mvd_pipeline.stages.collect import CollectConfig, collect

    return collect(
        CollectConfig(task="pendulum_dual", episodes=episodes, repo_id=f"bench/{name}", root=root, episode_steps=steps),
        show_progress=False,
    ).path


def sampler_share(dataset: Path, updates: int = 3) -> dict:
    import torch

    from mvd_pipeline.config import load_recipe
    from mvd_pipeline.data.cache import EpisodeCache
    from mvd_pipeline.data.sampler import SequenceSampler
    from mvd_pipeline.models import Learner, build_agent

    torch.set_num_threads(os.cpu_count())
    recipe = load_recipe("base")
    cache = EpisodeCache.load_or_build(dataset, progress=False)
    sampler = SequenceSampler(cache, recipe.train.batch_size, recipe.train.seq_len, prefetch=0)
    learner = Learner(build_agent("mvdreamingv2", len(cache.views), cache.action_dim, 64, recipe.agent))
    learner.update(sampler.sample())  # warm-up
    t0 = time.perf_counter()
    batches = [sampler.sample() for _ in range(20)]
    sample_s = (time.perf_counter() - t0) / 20
    t0 = time.perf_counter()
    for i in range(updates):
        learner.update(batches[i])
    update_s = (time.perf_counter() - t0) / updates
    sampler.close()
    return {"sample_s": sample_s, "update_s": update_s, "share": sample_s / (sample_s + update_s)}


def pretrain_memory_mb(dataset: Path, out: Path, steps: int) -> dict:
    """In a fresh process: build the cache (its peak), reset the peak (/proc/self/clear_refs), then
    pretrain (the training peak), and the resident anonymous / file-backed memory at the end (file
    pages are the reclaimable page cache)."""
    script = out.parent / "rss_snippet.py"
    script.write_text(RSS_SNIPPET)
    res = subprocess.run(
        [sys.executable, str(script), str(dataset), str(out), str(steps)],
        capture_output=True,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    if res.returncode != 0:
        raise RuntimeError(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=500, help="agent steps per episode")
    parser.add_argument("--train-steps", type=int, default=40)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        small = _dataset(root, "small", args.episodes, args.steps)
        share = sampler_share(small)
        large = _dataset(root, "large", 4 * args.episodes, args.steps)
        frames_small, frames_large = args.episodes * args.steps, 4 * args.episodes * args.steps
        mem_small = pretrain_memory_mb(small, root / "run-small", args.train_steps)
        mem_large = pretrain_memory_mb(large, root / "run-large", args.train_steps)
    rss_small, rss_large = mem_small["VmHWM"], mem_large["VmHWM"]
    slope = (rss_large - rss_small) / ((frames_large - frames_small) / 1000)
    at_1m = rss_large + max(slope, 0.0) * (1_000_000 - frames_large) / 1000
    print("\nsampler share of one training step (base recipe: deter 200, 32x32, batch 16 x 50, 2 views, CPU)")
    print(
        f"  sample {share['sample_s'] * 1e3:.1f} ms (prefetch off), update {share['update_s']:.2f} s, "
        f"share {100 * share['share']:.2f}%   (goal < 5%; with prefetch the sample overlaps the update)"
    )
    print("peak RSS of pretraining (smoke model, batch 16 x 50, 2 views), a fresh process per dataset")
    for frames, mem in ((frames_small, mem_small), (frames_large, mem_large)):
        print(
            f"  {frames:>7d} frames: cache build peak {mem['build_hwm']:6.0f} MB, training peak {mem['VmHWM']:6.0f} MB; "
            f"at the end anonymous {mem['RssAnon']:5.0f} MB + file-backed {mem['RssFile']:5.0f} MB"
        )
    print(
        f"  slope {slope:+.2f} MB per 1k frames -> {at_1m:.0f} MB extrapolated at 1M frames (goal < 4096 MB; "
        f"the cache for 1M two-view frames is {1e6 * 2 * 3 * 64 * 64 / 2**30:.1f} GiB on disk, not in RAM)"
    )


if __name__ == "__main__":
    main()
