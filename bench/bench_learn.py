"""Learning check (a benchmark, not a test): do the agents learn, on 2 CPU cores, within fixed budgets?

For each task (default reacher_blind and pendulum_dual):
  1. collect a mixed dataset: scripted-expert episodes with Gaussian action noise, plus random ones;
  2. per method (default mvdreamingv2 and the stacked baseline dreamingv2):
       pretrain  `mvd pretrain` (world model + actor-critic in imagination) for --pretrain-updates,
                 then `mvd eval`;
       finetune  `mvd finetune --from` the pretrained run for --finetune-env-steps, then `mvd eval`;
       scratch   `mvd finetune --from-scratch` for as many updates as the two together, then `mvd eval`;
     and `mvd probe` (linear probe R^2 of the true state) of the pretrained and finetuned runs;
  3. random and expert returns on the same evaluation seeds as every agent.
Budgets are updates and env steps, so the table is the same on every machine; the wall-clock, the
seconds per update and the CPU's name are printed beside each row (time-to-return is a figure per
machine). Prints one table (task x method x stage: return mean +- std, env steps, updates, minutes), the probe
table and the diagnostics a Dreamer researcher looks at when an agent does not learn (held-out reward
error against the reward variance, imagined against real reward per step of the same actor, actor
entropy at the start and the end, KL), checks the goals, and saves curves.png and results.json.

Runs go JOBS at a time (default 2), each process with one torch thread: on two cores two one-thread
runs do 1.7x the work of one two-thread run (measured: 87-97 ms against 78 ms per small update).

Usage: .venv/bin/python bench/bench_learn.py [--pretrain-updates 1500] [--finetune-env-steps 7000] [--set KEY=VALUE]
       [--tasks reacher_blind,pendulum_dual] [--methods mvdreamingv2,dreamingv2] [--out bench/out/learn]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from profile_update import cpu_name  # noqa: E402

# Random and expert returns through mvd eval's own protocol (stages/evaluate.baseline_returns), in a
# process of their own: one simulator per process, and the learner keeps its torch threads.
BASELINE_SNIPPET = (
    "import json, sys; from mvd_pipeline.stages.evaluate import baseline_returns; "
    "print(json.dumps(baseline_returns(sys.argv[1], sys.argv[2], int(sys.argv[3]))))"
)
GOALS = {  # the goals, after pretrain + finetune
    "reacher_blind": "beats random by >= 300 and reaches >= half the expert's return",
    "pendulum_dual": "beats random by >= 100",
}


def run(cmd: list[str], log: Path) -> str:
    """One stage in its own process with one torch thread; its output goes to `log`."""
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        result = subprocess.run(
            cmd, stdout=subprocess.PIPE, stderr=f, text=True, env=env, stdin=subprocess.DEVNULL, cwd=REPO
        )
        f.write(result.stdout)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {result.returncode}); see {log}")
    return result.stdout


MVD = [sys.executable, "-m", "mvd_pipeline.cli"]


def collect_mixed(task: str, dataset: Path, args: argparse.Namespace, logs: Path) -> None:
    if (dataset / "meta" / "info.json").is_file():
        return
    root, repo = dataset.parents[1], f"{dataset.parent.name}/{dataset.name}"
    common = ["--root", str(root), "--repo-id", repo, "--quiet"]
    if args.collect_episode_steps:
        common += ["--episode-steps", str(args.collect_episode_steps)]
    expert = ["--policy", "expert", "--noise", str(args.noise), "--episodes", str(args.expert_episodes)]
    if args.random_segments:
        expert += ["--random-segments", str(args.random_segments)]
    for policy in (expert, ["--policy", "random", "--episodes", str(args.random_episodes)]):
        run(MVD + ["collect", task, *policy, *common], logs / "collect.log")


def copy_dataset(source: Path, target: Path) -> None:
    """A private copy (with its decoded cache) for a run that appends episodes."""
    if target.exists():
        return
    shutil.copytree(source, target)
    cache = source.parent / f".{source.name}.mvd-cache"
    if cache.is_dir():
        shutil.copytree(cache, target.parent / f".{target.name}.mvd-cache")


def evaluate(run_dir: Path, task: str, episodes: int, logs: Path) -> dict:
    path = run_dir / "eval" / "bench.json"
    run(
        MVD + ["eval", str(run_dir), "--task", task, "--episodes", str(episodes), "--json", str(path)],
        logs / "eval.log",
    )
    return json.loads(path.read_text())["results"][0]


def probe(run_dir: Path, dataset: Path, logs: Path) -> dict | None:
    path = run_dir / "probe" / "bench.json"
    try:
        run(
            MVD
            + [
                "probe",
                str(run_dir),
                "--dataset",
                str(dataset),
                "--json",
                str(path),
                "--plot",
                str(run_dir / "probe" / "bench.png"),
            ],
            logs / "probe.log",
        )
    except RuntimeError as e:
        print(f"probe failed: {e}", flush=True)
        return None
    return json.loads(path.read_text())


def metrics(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def counters(run_dir: Path) -> dict:
    newest = sorted((run_dir / "checkpoints").glob("step-*"))[-1]
    state = json.loads((newest / "state.json").read_text())
    return state.get("counters", {"env_steps": 0, "episodes": 0, "updates": state["step"]})


def recipe_args(args) -> list[str]:
    """What every pretrain and finetune of the check is given: the recipe and its --set values."""
    sets = [part for value in args.set for part in ("--set", value)]
    return ["--recipe", args.recipe, "--quiet", "--device", "cpu", *sets]


def train_every(args) -> int:
    from mvd_pipeline.config import load_recipe

    return load_recipe(args.recipe, args.set).finetune.train_every


def scratch_env_steps(args) -> int:
    """From scratch gets as many updates as pretrain + finetune: the pretrain updates as env steps."""
    return args.finetune_env_steps + train_every(args) * args.pretrain_updates


def lane_pretrain_finetune(task, method, args, dataset, out) -> dict:
    """pretrain -> eval -> finetune -> eval (+ probes), on a private copy of the mixed dataset."""
    logs = out / "logs"
    own = out / "datasets" / "bench" / f"{task}-{method}"
    copy_dataset(dataset, own)
    pre, ft = out / "pretrain", out / "finetune"
    started = time.time()
    common = recipe_args(args)
    run(
        MVD
        + [
            "pretrain",
            "--dataset",
            str(own),
            "--method",
            method,
            "--out",
            str(pre),
            *common,
            "--steps",
            str(args.pretrain_updates),
        ],
        logs / "pretrain.log",
    )
    pre_minutes = (time.time() - started) / 60
    pre_eval = evaluate(pre, task, args.episodes, logs)
    started = time.time()
    run(
        MVD
        + [
            "finetune",
            "--task",
            task,
            "--from",
            str(pre),
            "--dataset",
            str(own),
            "--out",
            str(ft),
            *common,
            "--env-steps",
            str(args.finetune_env_steps),
        ],
        logs / "finetune.log",
    )
    ft_minutes = (time.time() - started) / 60
    ft_eval = evaluate(ft, task, args.episodes, logs)
    return {
        "pretrain": {
            "eval": pre_eval,
            "minutes": pre_minutes,
            "counters": {"env_steps": 0, **counters(pre)},
            "metrics": metrics(pre),
            "probe": probe(pre, own, logs),
        },
        "finetune": {
            "eval": ft_eval,
            "minutes": pre_minutes + ft_minutes,
            "counters": counters(ft),
            "metrics": metrics(ft),
            "probe": probe(ft, own, logs),
        },
    }


def lane_scratch(task, method, args, out) -> dict:
    logs = out / "logs"
    dataset = out / "datasets" / "bench" / f"{task}-{method}-scratch"
    started = time.time()
    run(
        MVD
        + [
            "finetune",
            "--task",
            task,
            "--from-scratch",
            "--method",
            method,
            "--dataset",
            str(dataset),
            "--out",
            str(out / "scratch"),
            *recipe_args(args),
            "--env-steps",
            str(scratch_env_steps(args)),
        ],
        logs / "scratch.log",
    )
    minutes = (time.time() - started) / 60
    run_dir = out / "scratch"
    return {
        "scratch": {
            "eval": evaluate(run_dir, task, args.episodes, logs),
            "minutes": minutes,
            "counters": counters(run_dir),
            "metrics": metrics(run_dir),
        }
    }


def fmt(mean: float, std: float) -> str:
    return f"{mean:7.1f} +- {std:5.1f}"


def diagnostics(stage: dict, episode_steps: int) -> dict:
    """What to look at when an agent does not learn, from the run's own metrics."""
    rows = stage["metrics"]
    train = [r for r in rows if r["split"] == "train" and "actor_entropy" in r]
    held = [r for r in rows if r["split"] == "eval" and "reward_mse" in r]
    out = {}
    if train:
        out["actor_entropy_first"], out["actor_entropy_last"] = train[0]["actor_entropy"], train[-1]["actor_entropy"]
        out["imagined_reward_per_step"] = train[-1]["imagined_reward"]
        if train[-1].get("imagined_reward_spread"):  # an ensemble of reward heads (world_model.reward_heads)
            out["imagined_reward_spread"] = train[-1]["imagined_reward_spread"]
        out["kl"] = train[-1].get("kl")
    if held:
        out["held_out_reward_mse"] = held[-1]["reward_mse"]
    out["real_reward_per_step"] = stage["eval"]["mean"] / episode_steps
    return out


def plot(results: dict, baselines: dict, every: int, path: Path) -> None:
    """Evaluation return against updates; finetune's env steps become updates at `every` steps each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results)
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for method, stages in results[task].items():
            # pretrain -> finetune: the pretrained agent's evaluation, then finetune's evaluations
            pre, ft = stages["pretrain"], stages["finetune"]
            start = pre["counters"]["updates"]
            evals = [r for r in ft["metrics"] if r["split"] == "eval" and "return" in r]
            xs = [start] + [start + r["step"] // every for r in evals]  # finetune logs at env steps
            ys = [pre["eval"]["mean"]] + [r["return"] for r in evals]
            ax.plot(xs, ys, "o-", label=f"{method} pretrain + finetune")
            sc = stages["scratch"]
            points = [
                (r["step"] // every, r["return"]) for r in sc["metrics"] if r["split"] == "eval" and "return" in r
            ]
            if points:
                ax.plot(*zip(*points), "s--", label=f"{method} from scratch")
        for name, style in (("random", ":"), ("expert", "-.")):
            ax.axhline(baselines[task][name]["mean"], color="grey", linestyle=style, label=name)
        ax.set_title(task)
        ax.set_xlabel("updates (world model + actor-critic)")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tasks", default="reacher_blind,pendulum_dual")
    parser.add_argument("--methods", default="mvdreamingv2,dreamingv2")
    parser.add_argument("--recipe", default="learn_small")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a recipe value for every run (repeatable)"
    )
    # Measured on pendulum_dual: finetuning from ~450-560 pretrain updates stays at 0; from ~1,350-1,500
    # 7k env steps return 437-530 on 10 seeds, 5k returned 0. The offline
    # model alone is exploited by its actor (it predicts reward the env never gives); online episodes fix it.
    parser.add_argument("--pretrain-updates", type=int, default=1500)
    parser.add_argument("--finetune-env-steps", type=int, default=7000)
    parser.add_argument("--expert-episodes", type=int, default=15)
    parser.add_argument("--random-episodes", type=int, default=15)
    # The noise trades reward in the data against coverage. On the evaluation seeds (docs/baselines.json,
    # 30 episodes) pendulum's expert returns 813.1 noiseless and 725.7 at noise 0.3, reacher's 984.4 and
    # 982.5; an earlier 6-episode sweep on other seeds (bench/results/learn-pendulum-2026-12-15) fell to
    # 34 at noise 1.0, where the pendulum data holds almost no reward. 0.5 keeps it mixed.
    parser.add_argument("--noise", type=float, default=0.5, help="expert action noise of the dataset")
    parser.add_argument(
        "--random-segments", type=float, default=0.0, help="the expert episodes' share of held random segments"
    )
    parser.add_argument(
        "--collect-episode-steps", type=int, default=None, help="the dataset's episode length [default: the task's]"
    )
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes (seeds EVAL_SEED + i)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "learn")
    args = parser.parse_args()
    tasks, methods = args.tasks.split(","), args.methods.split(",")
    out = args.out.resolve()
    started = time.time()
    print(
        f"learning check: {', '.join(methods)} on {', '.join(tasks)}; pretrain {args.pretrain_updates} updates + "
        f"finetune {args.finetune_env_steps} env steps, scratch {scratch_env_steps(args)} env steps (the same "
        f"updates); {args.jobs} runs at a time on {cpu_name()}; {out}",
        flush=True,
    )

    with ThreadPoolExecutor(args.jobs) as pool:
        datasets = {t: out / t / "datasets" / "bench" / "mixed" for t in tasks}
        jobs = {t: pool.submit(collect_mixed, t, datasets[t], args, out / t / "logs") for t in tasks}
        baseline_jobs = {
            (t, p): pool.submit(
                lambda t=t, p=p: json.loads(
                    run(
                        [sys.executable, "-c", BASELINE_SNIPPET, t, p, str(args.episodes)],
                        out / t / "logs" / "baselines.log",
                    )
                    .strip()
                    .splitlines()[-1]
                )
            )
            for t in tasks
            for p in ("random", "expert")
        }
        for job in jobs.values():
            job.result()
        print(f"datasets collected ({(time.time() - started) / 60:.1f} min)", flush=True)
        lanes = {}
        for t in tasks:
            for m in methods:
                lanes[(t, m, "pf")] = pool.submit(lane_pretrain_finetune, t, m, args, datasets[t], out / t / m)
                lanes[(t, m, "scratch")] = pool.submit(lane_scratch, t, m, args, out / t / m)
        results: dict = {t: {m: {} for m in methods} for t in tasks}
        for (t, m, lane), job in lanes.items():
            results[t][m].update(job.result())
            print(
                f"{t} {m} {'pretrain + finetune' if lane == 'pf' else 'from scratch'}: done "
                f"({(time.time() - started) / 60:.1f} min)",
                flush=True,
            )
        baselines = {t: {} for t in tasks}
        for (t, p), job in baseline_jobs.items():
            returns = job.result()
            mean = sum(returns) / len(returns)
            baselines[t][p] = {
                "mean": mean,
                "std": (sum((r - mean) ** 2 for r in returns) / len(returns)) ** 0.5,
                "returns": returns,
            }
    total = (time.time() - started) / 60

    print(
        f"\nlearning check ({' '.join([args.recipe, *args.set])}; {args.episodes} evaluation episodes, the same seeds for every row; "
        f"{total:.1f} min in all)"
    )
    print(f"wall-clock on {cpu_name()}, {args.jobs} one-thread runs at a time")
    print(
        f"{'task':14s} {'method':13s} {'stage':9s} {'return':>16s} {'env steps':>9s} {'updates':>8s} "
        f"{'minutes':>7s} {'s/update':>8s}"
    )
    for t in tasks:
        for p in ("random", "expert"):
            b = baselines[t][p]
            print(f"{t:14s} {p:13s} {'':9s} {fmt(b['mean'], b['std'])}")
        for m in methods:
            for stage in ("pretrain", "finetune", "scratch"):
                s = results[t][m][stage]
                c = s["counters"]
                print(
                    f"{t:14s} {m:13s} {stage:9s} {fmt(s['eval']['mean'], s['eval']['std'])} "
                    f"{c.get('env_steps', 0):9d} {c.get('updates', 0):8d} {s['minutes']:7.1f} "
                    f"{60 * s['minutes'] / max(1, c.get('updates', 0)):8.2f}"
                )

    from mvd_pipeline.runs.ridge import CV_FOLDS

    print(
        "\nprobe R^2 of the true state (ridge on the filtered latent; pretrain: fit on its training episodes, "
        f"scored on its held-out ones; finetune: it trained on every episode, so each is scored by {CV_FOLDS}-fold "
        "cross-validation)"
    )
    for t in tasks:
        for m in methods:
            for stage in ("pretrain", "finetune"):
                table = results[t][m][stage].get("probe")
                if not table:
                    continue
                for row in table["subsets"]:
                    cells = "  ".join(f"{g} {v:6.2f}" for g, v in row["r2"].items())
                    print(f"{t:14s} {m:13s} {stage:9s} {row['subset']:18s} {cells}  mean {row['mean']:6.2f}")

    from mvd_pipeline.envs import get_task_spec

    print("\ndiagnostics (last logged values)")
    for t in tasks:
        steps = get_task_spec(t).episode_steps
        for m in methods:
            for stage in ("pretrain", "finetune", "scratch"):
                d = diagnostics(results[t][m][stage], steps)
                print(
                    f"{t:14s} {m:13s} {stage:9s} "
                    + "  ".join(f"{k} {v:.4g}" for k, v in d.items() if isinstance(v, float))
                )
                results[t][m][stage]["diagnostics"] = d

    print("\ngoals (after pretrain + finetune)")
    for t in tasks:
        rand, expert = baselines[t]["random"]["mean"], baselines[t]["expert"]["mean"]
        ours = results[t][methods[0]]["finetune"]["eval"]["mean"]
        if t == "reacher_blind":
            met = ours - rand >= 300 and ours >= 0.5 * expert
        elif t == "pendulum_dual":
            met = ours - rand >= 100
        else:
            met = ours > rand
        print(
            f"{t}: {methods[0]} {ours:.1f} against random {rand:.1f}, expert {expert:.1f}: "
            f"{GOALS.get(t, 'beats random')}: {'met' if met else 'MISSED'}"
        )
        if len(methods) > 1:
            other = results[t][methods[1]]["finetune"]["eval"]["mean"]
            print(
                f"{t}: {methods[0]} {ours:.1f} against the stacked baseline {methods[1]} {other:.1f}: "
                f"{'not worse' if ours >= other else 'WORSE'}"
            )

    plot(results, baselines, train_every(args), out / "curves.png")
    for t in tasks:
        for m in methods:
            for stage in results[t][m].values():
                stage.pop("metrics", None)
    (out / "results.json").write_text(
        json.dumps(
            {
                "args": {k: str(v) for k, v in vars(args).items()},
                "minutes": total,
                "baselines": baselines,
                "results": results,
            },
            indent=1,
        )
    )
    print(f"\ncurves {out / 'curves.png'}, results {out / 'results.json'}")


if __name__ == "__main__":
    main()
