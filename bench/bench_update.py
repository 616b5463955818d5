"""Seconds per full update (world model + actor-critic) of the six methods, on CPU or a GPU.

    .venv/bin/python bench/bench_update.py            # the chosen subset at full size (~15 min on 2 cores)
    .venv/bin/python bench/bench_update.py --quick    # tiny smoke version (seconds)
    .venv/bin/python bench/bench_update.py --all      # all 48 combinations (long)

Size (the peers' measurement size): batch 16 x sequence 64, deter 512, hidden 512, 32 x 32
categorical (Gaussian: 32 dims), MLPs 2 x 512, CNN 4x4 stride-2 convolutions 32/64/128/256,
horizon 15, 64x64 images. Reference on these machines: NM512/dreamerv3-torch, 8.7 s per update
(single view, fp32; world model 3.4 s + actor-critic 5.3 s; 6.0 GB peak RSS).

Each combination runs in its own process (so peak RSS is its own): 1 warm-up update, then timed
updates, timing the world-model step and the actor-critic step separately. The machine may be
shared: the `load` column is the 1-minute load average; trust rows with load <= ~2 (this process).

Measured 2026-12-13 on the 2-core AVX-512 CPU box, torch 2.11, quiet run (load 0.7-1.9), best of 2,
seconds per update (WM + AC), peak RSS:
    1 view   fp32: dreamer 3.58 (1.79+1.79), dreamerv2 4.34 (1.78+2.56), dreaming 4.18,
                   dreamingv2 5.24, mvdreaming 4.58, mvdreamingv2 5.41; 2.5-3.6 GB
    1 view   bf16: dreamer 1.62, dreamerv2 2.16 (1.15+1.01), dreaming 2.09, dreamingv2 2.48,
                   mvdreaming 2.14, mvdreamingv2 2.69; 2.2-2.9 GB
    2 views  fp32: dreamerv2 4.66, mvdreaming 6.79, mvdreamingv2 7.75 (4.90+2.85), 5.0 GB
    2 views  bf16: dreamerv2 2.17, mvdreaming 3.51, mvdreamingv2 4.18 (3.12+1.07), 3.8 GB
    compile (bf16): dreamerv2 1 view 2.35, mvdreamingv2 2 views 3.86 (no gain over eager bf16)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REFERENCE = {"total": 8.7, "wm": 3.4, "ac": 5.3, "rss_gb": 6.0}


def bench_config(quick: bool):
    from mvd_pipeline.models import AgentConfig, BehaviorConfig, WorldModelConfig

    if quick:  # the smoke recipe's model and batch (written once, in recipes/smoke.toml), on 16-pixel images
        from mvd_pipeline.config import load_recipe

        smoke = load_recipe("smoke")
        return smoke.agent, dict(batch=smoke.train.batch_size, seq=smoke.train.seq_len, image=16)
    wm = WorldModelConfig(deter=512, hidden=512, stoch=32, classes=32, cnn_depth=32, mlp_units=512, mlp_layers=2)
    bh = BehaviorConfig(horizon=15, mlp_units=512, mlp_layers=2)
    return AgentConfig(world_model=wm, behavior=bh), dict(batch=16, seq=64, image=64)


def synthetic_batch(batch: int, seq: int, views: int, action_dim: int, image: int):
    import torch

    g = torch.Generator().manual_seed(0)
    is_first = torch.zeros(batch, seq, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "images": torch.randint(0, 256, (batch, seq, views, 3, image, image), dtype=torch.uint8, generator=g),
        "action": torch.rand(batch, seq, action_dim, generator=g) * 2 - 1,
        "reward": torch.rand(batch, seq, generator=g),
        "is_first": is_first,
    }


def run_one(spec: dict) -> dict:
    import torch

    from mvd_pipeline.models import Learner, build_agent

    torch.set_num_threads(spec.get("threads") or os.cpu_count())
    torch.manual_seed(0)
    device = spec["device"]
    base, size = bench_config(spec["quick"])
    config = dataclasses.replace(base, bf16=spec["bf16"], compile=spec["compile"], device=device)
    agent = build_agent(spec["method"], spec["views"], 6, size["image"], config)
    learner = Learner(agent)
    batch = synthetic_batch(size["batch"], size["seq"], spec["views"], 6, size["image"])
    if device != "cpu":
        batch = {k: v.to(device) for k, v in batch.items()}

    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def timed_update():
        sync()
        c0 = time.process_time()
        t0 = time.perf_counter()
        start, metrics = learner.train_world_model(batch)
        sync()
        t1 = time.perf_counter()
        metrics.update(learner.train_behavior(start))
        sync()
        t2 = time.perf_counter()
        torch.stack([v.detach().float().reshape(()) for v in metrics.values()]).tolist()
        return t1 - t0, t2 - t1, time.process_time() - c0

    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    timed_update()  # warm-up (and compilation)
    warmup = time.perf_counter() - t0
    times = [timed_update() for _ in range(spec["repeats"])]
    wm = min(t[0] for t in times)
    ac = min(t[1] for t in times)
    # CPU seconds of this process per update / threads: roughly the wall time on an idle machine
    # (a lower bound-ish when others share the cores; OpenMP spinning makes it an overestimate).
    cpu = min(t[2] for t in times) / torch.get_num_threads()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    # The 1-minute load average says how much else ran on the machine meanwhile (this process
    # alone adds ~#threads); on a shared machine read the times with it.
    load = max(load_before, os.getloadavg()[0])
    out = dict(spec, wm=wm, ac=ac, total=wm + ac, cpu=cpu, warmup=warmup, rss_gb=rss, load=load)
    if device.startswith("cuda"):
        out["gpu_gb"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def plan(quick: bool, everything: bool, device: str) -> list[dict]:
    methods = ["dreamer", "dreamerv2", "dreaming", "dreamingv2", "mvdreaming", "mvdreamingv2"]
    rows = []

    def add(method, views, bf16, compile_):
        rows.append(dict(method=method, views=views, bf16=bf16, compile=compile_, quick=quick, device=device))

    if everything:
        for m in methods:
            for v in (1, 2):
                for bf16 in (False, True):
                    for c in (False, True):
                        add(m, v, bf16, c)
        return rows
    # All methods, one view, fp32 and bf16: the 2x question for every row.
    for m in methods:
        for bf16 in (False, True):
            add(m, 1, bf16, False)
    # Two views: the PoE question (mvdreamingv2) against its stacked counterpart (dreamerv2) and
    # the Gaussian PoE row.
    for m in ("dreamerv2", "mvdreamingv2", "mvdreaming"):
        for bf16 in (False, True):
            add(m, 2, bf16, False)
    # torch.compile for the two main rows at their fastest precision.
    for m, v in (("dreamerv2", 1), ("mvdreamingv2", 2)):
        add(m, v, True, True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, a smoke test")
    parser.add_argument("--all", action="store_true", help="all 48 combinations")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=2, help="timed updates per combination (best is shown)")
    parser.add_argument(
        "--max-load",
        type=float,
        default=0.0,
        help="wait (up to 10 min) until the 1-min load average is below this before each combination",
    )
    parser.add_argument("--only", default="", help="comma-separated methods to keep")
    parser.add_argument("--out", default="bench/out/bench_update.json")
    parser.add_argument("--one", default="", help=argparse.SUPPRESS)  # internal: one combination as JSON
    args = parser.parse_args()
    if args.one:
        print("RESULT " + json.dumps(run_one(json.loads(args.one))), flush=True)
        return

    rows = plan(args.quick, args.all, args.device)
    if args.only:
        keep = set(args.only.split(","))
        rows = [r for r in rows if r["method"] in keep]
    env = dict(
        os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]) + os.pathsep + os.environ.get("PYTHONPATH", "")
    )
    results = []
    header = f"{'method':<13} {'V':>2} {'prec':<5} {'compile':<7} {'total s':>8} {'WM s':>7} {'AC s':>7} {'vs ref':>7} {'cpu/thr s':>9} {'RSS GB':>7} {'warmup s':>9} {'load':>5}"
    print(f"device={args.device} threads={os.cpu_count()} repeats={args.repeats} quick={args.quick}")
    print(
        f"reference NM512/dreamerv3-torch (1 view, fp32): {REFERENCE['total']} s = WM {REFERENCE['wm']} + AC {REFERENCE['ac']}, {REFERENCE['rss_gb']} GB"
    )
    print(header)
    print("-" * len(header))
    for spec in rows:
        spec = dict(spec, repeats=1 if args.quick else args.repeats)
        deadline = time.time() + 600
        while args.max_load and os.getloadavg()[0] > args.max_load and time.time() < deadline:
            time.sleep(5)
        proc = subprocess.run(
            [sys.executable, __file__, "--one", json.dumps(spec)], env=env, capture_output=True, text=True
        )
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not line:
            print(
                f"{spec['method']:<13} {spec['views']:>2} failed: {proc.stderr.strip().splitlines()[-1:]}", flush=True
            )
            continue
        r = json.loads(line[0][7:])
        results.append(r)
        print(
            f"{r['method']:<13} {r['views']:>2} {'bf16' if r['bf16'] else 'fp32':<5} {'yes' if r['compile'] else 'no':<7} "
            f"{r['total']:>8.2f} {r['wm']:>7.2f} {r['ac']:>7.2f} {REFERENCE['total'] / r['total']:>6.1f}x {r['cpu']:>9.2f} {r['rss_gb']:>7.2f} {r['warmup']:>9.1f} {r['load']:>5.1f}",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
