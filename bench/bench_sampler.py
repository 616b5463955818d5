"""The sequence sampler against lerobot's own `DataLoader` path, its memory, and the cache build time.

Prints a table (and writes bench/out/bench_sampler.json):
- batches/s of `SequenceSampler` (prefetch thread on; what a training loop sees) vs a
  `torch.utils.data.DataLoader` over `LeRobotDataset` with `delta_timestamps` (same B, T, 2 views,
  uint8 frames, 2 workers), for B=16, T=64 and a smaller B=8, T=16 (goal >= 50x). The DataLoader's
  first batch (worker start-up, decoder opening) is reported apart and left out of its rate, which
  is fair to it;
- peak RSS of a process sampling B=16, T=64 from caches of two sizes (goal: flat), extrapolated
  linearly to a 1M-frame two-view 64x64 dataset (goal < 4 GB);
- cache build time per 1k frames (AV1 video and PNG storage), and append_episode throughput.

Usage: .venv/bin/python bench/bench_sampler.py [--episodes 20] [--steps 120] [--big-frames 50000]

`sampler_seconds_per_batch(dataset, ...)` is what the pretrain benchmark calls for the sampler's
share of a training step.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SIZES = ((16, 64), (8, 16))  # (B, T)


def sampler_seconds_per_batch(
    dataset,
    batch_size: int = 16,
    seq_len: int = 64,
    views=None,
    image_size: int = 64,
    device: str = "cpu",
    batches: int = 20,
) -> float:
    """Seconds for one sampler batch as a training loop sees it (prefetch on, cache built first)."""
    from mvd_pipeline.data.cache import EpisodeCache
    from mvd_pipeline.data.sampler import SequenceSampler, time_one_batch

    cache = EpisodeCache.load_or_build(dataset, views=views, image_size=image_size, progress=False)
    with SequenceSampler(cache, batch_size, seq_len, device=device, prefetch=2) as sampler:
        return time_one_batch(sampler, batches)


def _sampler_rate(cache, b: int, t: int, seconds: float = 3.0, prefetch: int = 2) -> float:
    from mvd_pipeline.data.sampler import SequenceSampler

    with SequenceSampler(cache, b, t, seed=0, prefetch=prefetch) as sampler:
        sampler.sample()
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            sampler.sample()
            n += 1
        return n / (time.perf_counter() - start)


_DATALOADER = r"""
import json, sys, time
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, repo, b, t, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
t0 = time.perf_counter()
meta_ds = LeRobotDataset(repo, root=root)
fps, keys = meta_ds.fps, meta_ds.meta.camera_keys
# the same window as the sampler's: frames t..t+T-1 and the row before each for action/reward
delta = {k: [i / fps for i in range(t)] for k in keys}
delta["action"] = [(i - 1) / fps for i in range(t)]
delta["next.reward"] = [(i - 1) / fps for i in range(t)]
ds = LeRobotDataset(repo, root=root, delta_timestamps=delta, return_uint8=True)
loader = torch.utils.data.DataLoader(ds, batch_size=b, shuffle=True, num_workers=2,
                                     generator=torch.Generator().manual_seed(0))
it = iter(loader)
batch = next(it)
first = time.perf_counter() - t0
shape = list(batch[keys[0]].shape)
start = time.perf_counter()
for _ in range(n):
    batch = next(it)
steady = n / (time.perf_counter() - start)
print(json.dumps({"first_batch_s": first, "batches_per_s": steady, "shape": shape, "views": len(keys)}))
"""


def _dataloader_rate(path: Path, repo: str, b: int, t: int, batches: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _DATALOADER, str(path), repo, str(b), str(t), str(batches)],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=REPO,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


_RSS = r"""
import json, sys, time
from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.data.sampler import SequenceSampler

def status_mb(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024

def rss_mb():
    return status_mb("VmRSS")

cache = EpisodeCache.open(sys.argv[1])
before = rss_mb()
with SequenceSampler(cache, 16, 64, seed=0, prefetch=2) as sampler:
    for _ in range(int(sys.argv[2])):
        batch = sampler.sample()
        float(batch["images"][:, :, :, :, ::8, ::8].float().mean())  # touch it, as a model would
after = rss_mb()
peak = status_mb("VmHWM")  # this process's high-water mark (ru_maxrss would carry the parent's over exec)
print(json.dumps({"frames": cache.num_frames, "rss_before_mb": before, "rss_after_mb": after,
                  "peak_rss_mb": peak}))
"""


def _rss(cache_dir: Path, batches: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _RSS, str(cache_dir), str(batches)],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=REPO,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _grow(cache, frames: int) -> tuple[float, int]:
    """Append copies of the cache's own episodes (through append_episode) until it holds `frames`."""
    from mvd_pipeline.data.episodes import EpisodeRecord

    originals = list(range(cache.num_episodes))
    added, start = 0, time.perf_counter()
    i = 0
    while cache.num_frames < frames:
        ep = cache.episode(originals[i % len(originals)])
        images = {v: ep["images"][:, j].transpose(0, 2, 3, 1) for j, v in enumerate(cache.views)}
        cache.append_episode(
            EpisodeRecord(
                images=images,
                state=ep["action"][:, :0],
                action=ep["action"],
                reward=ep["reward"],
                done=ep["done"],
                truncated=ep["truncated"],
            )
        )
        added += len(ep["action"])
        i += 1
    return added / (time.perf_counter() - start), added


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--big-frames", type=int, default=50_000)
    parser.add_argument("--dl-batches", type=int, default=4)
    parser.add_argument("--rss-batches", type=int, default=300)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "bench_sampler.json")
    args = parser.parse_args()

    from mvd_pipeline.data.cache import EpisodeCache
    from mvd_pipeline.stages.collect import CollectConfig, collect

    results: dict = {"cpu_count": os.cpu_count()}
    work = Path(tempfile.mkdtemp(prefix="bench-sampler-"))
    try:
        t0 = time.perf_counter()
        paths = {}
        for video in (True, False):
            name = "video" if video else "png"
            paths[name] = collect(
                CollectConfig(
                    task="pendulum_dual",
                    episodes=args.episodes,
                    repo_id=f"bench/{name}",
                    root=work,
                    episode_steps=args.steps,
                    video=video,
                    seed=0,
                ),
                show_progress=False,
            ).path
        frames = args.episodes * args.steps
        print(
            f"collected 2 x {frames} frames (pendulum_dual, 2 views, 64x64) in {time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
        )

        # cache build time (a fresh cache each time)
        build = {}
        for name, path in paths.items():
            start = time.perf_counter()
            cache = EpisodeCache.load_or_build(path, progress=False, cache_dir=work / f"cache-{name}")
            build[name] = (time.perf_counter() - start) / cache.num_frames * 1000
        results["build_s_per_1k_frames"] = build
        cache = EpisodeCache.load_or_build(paths["video"], progress=False, cache_dir=work / "cache-video")

        # batches/s: sampler vs DataLoader over LeRobotDataset
        rows = []
        for b, t in SIZES:
            ours = _sampler_rate(cache, b, t)
            ours_sync = _sampler_rate(cache, b, t, seconds=2.0, prefetch=0)
            theirs = _dataloader_rate(paths["video"], "bench/video", b, t, args.dl_batches)
            rows.append(
                {
                    "B": b,
                    "T": t,
                    "sampler_batches_per_s": ours,
                    "sampler_no_prefetch_batches_per_s": ours_sync,
                    "dataloader_batches_per_s": theirs["batches_per_s"],
                    "dataloader_first_batch_s": theirs["first_batch_s"],
                    "speedup": ours / theirs["batches_per_s"],
                }
            )
        results["throughput"] = rows

        # memory: two cache sizes, each sampled in a fresh process
        small = _rss(cache.directory, args.rss_batches)
        big_cache = EpisodeCache.load_or_build(paths["video"], progress=False, cache_dir=work / "cache-big")
        append_fps, _ = _grow(big_cache, args.big_frames)
        big = _rss(big_cache.directory, args.rss_batches)
        slope = (big["peak_rss_mb"] - small["peak_rss_mb"]) / max(big["frames"] - small["frames"], 1)
        at_1m = big["peak_rss_mb"] + max(slope, 0.0) * (1_000_000 - big["frames"])
        frame_bytes = 2 * 3 * 64 * 64
        results["memory"] = {
            "small": small,
            "big": big,
            "mb_per_1k_frames": slope * 1000,
            "extrapolated_peak_rss_mb_at_1M_frames": at_1m,
            "cache_on_disk_gb_at_1M_frames": 1_000_000 * (frame_bytes + 4 * 1 + 6) / 1e9,
        }
        results["append_frames_per_s"] = append_fps
    finally:
        shutil.rmtree(work, ignore_errors=True)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))

    print(
        "\nSequence sampler vs DataLoader(LeRobotDataset, delta_timestamps), pendulum_dual 2 views 64x64, "
        f"AV1 video, {os.cpu_count()} CPU cores"
    )
    print(
        f"{'B':>3} {'T':>4} | {'sampler b/s':>11} {'(no prefetch)':>13} | {'DataLoader b/s':>14} "
        f"{'its 1st batch':>13} | {'speed-up':>8}"
    )
    for r in results["throughput"]:
        print(
            f"{r['B']:>3} {r['T']:>4} | {r['sampler_batches_per_s']:>11.1f} {r['sampler_no_prefetch_batches_per_s']:>13.1f} | "
            f"{r['dataloader_batches_per_s']:>14.3f} {r['dataloader_first_batch_s']:>12.1f}s | "
            f"{r['speedup']:>7.0f}x"
        )
    m = results["memory"]
    print(
        f"\nPeak RSS while sampling B=16, T=64 (fresh process, {args.rss_batches} batches; "
        "'before' is the process after importing torch and opening the cache)"
    )
    print(f"{'cache frames':>12} | {'RSS before':>10} {'peak RSS':>9}")
    for key in ("small", "big"):
        print(f"{m[key]['frames']:>12} | {m[key]['rss_before_mb']:>8.0f}MB {m[key]['peak_rss_mb']:>7.0f}MB")
    print(
        f"slope {m['mb_per_1k_frames']:.3f} MB per 1k frames -> extrapolated peak RSS at 1M frames: "
        f"{m['extrapolated_peak_rss_mb_at_1M_frames']:.0f} MB (cache on disk: "
        f"{m['cache_on_disk_gb_at_1M_frames']:.1f} GB)"
    )
    print(
        "\nCache build (decode once through lerobot), per 1k frames: "
        + ", ".join(f"{k} {v:.2f}s" for k, v in results["build_s_per_1k_frames"].items())
        + f"; append_episode: {results['append_frames_per_s']:.0f} frames/s"
    )


if __name__ == "__main__":
    main()
