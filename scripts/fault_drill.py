"""Fault drill: what clusters and users do to runs, against the real `mvd` command line, and what each
loses. Runs in a scratch folder (about 2 minutes on 2 cores) and prints one line per fault.

    .venv/bin/python scripts/fault_drill.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SMOKE = ["--recipe", "smoke", "--device", "cpu", "--quiet"]
STEPS = 30
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def mvd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mvd_pipeline.cli", *args],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        timeout=600,
    )


def start(*args: str, module: str = "mvd_pipeline.cli") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        cwd=REPO,
        env=ENV,
        start_new_session=True,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def start_long_pretrain(dataset: Path, run: Path, *settings: str) -> subprocess.Popen:
    """A pretrain that would run for hours, logging every update, checkpointing only by time if at all."""
    extra = [x for setting in settings for x in ("--set", setting)]
    return start(
        "pretrain",
        "--dataset",
        str(dataset),
        "--method",
        "dreamer",
        "--steps",
        "100000",
        "--out",
        str(run),
        "--set",
        "train.checkpoint_every=100000",
        "--set",
        "train.log_every=1",
        *extra,
        *SMOKE,
    )


def wait_until(condition, proc, timeout=300) -> None:
    deadline = time.time() + timeout
    while not condition():
        if proc.poll() is not None or time.time() > deadline:
            raise SystemExit(f"drill setup failed: {proc.communicate()[1][-2000:]}")
        time.sleep(0.1)


def rows(run: Path) -> list[dict]:
    file = run / "metrics.jsonl"
    return [json.loads(x) for x in file.read_text().splitlines()] if file.is_file() else []


def checkpoints(run: Path) -> list[Path]:
    return sorted((run / "checkpoints").glob("step-*/state.json"))


def info(path: Path) -> dict:
    return json.loads((path / "meta" / "info.json").read_text())


def finished_episodes(path: Path) -> int:
    spool = path.parent / f".{path.name}.mvd-spool"
    committed = info(path)["total_episodes"] if (path / "meta" / "info.json").is_file() else 0
    return committed + (len(list(spool.glob("ep-*.npz"))) if spool.is_dir() else 0)


def stop(proc: subprocess.Popen, how: signal.Signals, group: bool) -> tuple[int, str, bool]:
    """Signal it; returns (exit code, stderr, whether anything of its process group outlived it)."""
    (os.killpg if group else os.kill)(proc.pid, how)
    _, stderr = proc.communicate(timeout=300)
    deadline = time.time() + 15  # multiprocessing's resource tracker exits a moment after its parent
    while time.time() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return proc.returncode, stderr, False
        time.sleep(0.2)
    return proc.returncode, stderr, True


def extras(stderr: str, orphans: bool) -> str:
    notes = []
    if "leaked semaphore" in stderr:
        notes.append("LEAKED SEMAPHORES")
    if "Traceback" in stderr:
        notes.append("TRACEBACK")
    if orphans:
        notes.append("A PROCESS OUTLIVED IT BY 15 S")
    return "; " + ", ".join(notes) if notes else "; no traceback, no leaked semaphore, no orphan"


def digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(path)).encode() + p.read_bytes())
    return h.hexdigest()[:12]


def report(fault: str, outcome: str) -> None:
    print(f"{fault:<46} {outcome}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="work in this folder and keep it (default: a temp folder)")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="mvd-drill-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        drill(work)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


def drill(work: Path) -> None:
    base = work / "d" / "base"
    made = mvd(
        "collect",
        "pendulum_dual",
        "--episodes",
        "3",
        "--episode-steps",
        str(STEPS),
        "--root",
        str(work),
        "--repo-id",
        "d/base",
        "--no-video",
        "--quiet",
    )
    if made.returncode != 0:
        raise SystemExit(made.stderr)
    print(f"fault drill in {work} (pendulum_dual, {STEPS}-step episodes, smoke recipe)\n")

    # SIGTERM to collect's whole process group (SLURM, systemd): the writer child gets it too.
    path = work / "d" / "sig"
    proc = start(
        "collect",
        "pendulum_dual",
        "--episodes",
        "500",
        "--episode-steps",
        str(STEPS),
        "--root",
        str(work),
        "--repo-id",
        "d/sig",
        "--no-video",
        "--quiet",
    )
    wait_until(lambda: finished_episodes(path) >= 2, proc)
    finished = finished_episodes(path)
    code, stderr, orphans = stop(proc, signal.SIGTERM, group=True)
    stored = info(path)["total_episodes"]
    frames = info(path)["total_frames"]
    report(
        "SIGTERM to collect (process group)",
        f"exit {code}; {stored} episodes stored of {finished} finished before the signal "
        f"({frames} frames = {STEPS} x {frames // STEPS}: the episode in progress dropped)" + extras(stderr, orphans),
    )

    # SIGTERM to pretrain (kill PID, docker stop), and a second process on its run folder meanwhile.
    run = work / "runs" / "pre"
    proc = start_long_pretrain(base, run)
    wait_until(lambda: len(rows(run)) >= 5, proc)
    second = mvd("pretrain", "--dataset", str(base), "--method", "dreamer", "--out", str(run), "--resume", *SMOKE)
    report("second pretrain on the same --out", f"exit {second.returncode}: {second.stderr.strip()}")
    code, stderr, orphans = stop(proc, signal.SIGTERM, group=False)
    logged = max(r["step"] for r in rows(run) if r["split"] == "train")
    saved = json.loads(checkpoints(run)[-1].read_text())["step"]
    report(
        "SIGTERM to pretrain",
        f"exit {code}; checkpoint at update {saved}, last logged {logged}: "
        f"{max(0, logged - saved)} updates lost" + extras(stderr, orphans),
    )

    # kill -9 (no chance to save): the wall-clock checkpoints bound the loss.
    run = work / "runs" / "nine"
    proc = start_long_pretrain(base, run, "train.checkpoint_minutes=0.05")
    wait_until(lambda: len(checkpoints(run)) >= 2, proc)
    time.sleep(2.0)
    stop(proc, signal.SIGKILL, group=True)
    logged = max(r["step"] for r in rows(run) if r["split"] == "train")
    newest = checkpoints(run)[-1]
    saved = json.loads(newest.read_text())["step"]
    age = time.time() - newest.stat().st_mtime
    report(
        "kill -9 to pretrain, checkpoint_minutes 0.05",
        f"newest checkpoint at update {saved}, last logged {logged}: {logged - saved} updates lost "
        f"(the checkpoint was {age:.1f} s old; the bound is 3 s plus one update)",
    )
    resumed = mvd(
        "pretrain", "--dataset", str(base), "--out", str(run), "--resume", "--steps", str(saved + 2), "--quiet"
    )
    report(
        "  ... then --resume (no recipe given)",
        f"exit {resumed.returncode}; the run's own recipe, to update {saved + 2}"
        if resumed.returncode == 0
        else f"exit {resumed.returncode}: {resumed.stderr.strip()}",
    )

    # SIGTERM to finetune's process group: the episode in progress dropped, a checkpoint of the rest.
    dataset, run = work / "d" / "ft", work / "runs" / "ft"
    shutil.copytree(base, dataset)
    proc = start(
        "finetune",
        "--task",
        "pendulum_dual",
        "--dataset",
        str(dataset),
        "--out",
        str(run),
        "--from-scratch",
        "--method",
        "dreamer",
        "--env-steps",
        "100000",
        "--episode-steps",
        str(STEPS),
        "--set",
        "finetune.checkpoint_every=100000",
        "--set",
        "finetune.eval_every=100000",
        "--set",
        "finetune.train_every=5",
        *SMOKE,
    )
    wait_until(lambda: len(rows(run)) >= 2, proc)
    code, stderr, orphans = stop(proc, signal.SIGTERM, group=True)
    counters = json.loads(checkpoints(run)[-1].read_text())["counters"]
    report(
        "SIGTERM to finetune (process group)",
        f"exit {code}; checkpoint after {counters['updates']} updates claims {counters['episodes']} episodes "
        f"({counters['env_steps']} env steps); dataset holds 3 + {info(dataset)['total_episodes'] - 3}"
        + extras(stderr, orphans),
    )

    # SIGTERM to the orchestrator: it stops its stages, which checkpoint.
    results = work / "results"
    proc = start(
        "--profile",
        "smoke",
        "--jobs",
        "1",
        "--results",
        str(results),
        "--no-progress",
        "--cells",
        "pendulum_dual_dreamer",
        module="mvd_pipeline.stages.reproduce",
    )
    wait_until(lambda: any(len(rows(p.parent)) >= 2 for p in results.rglob("pretrain/metrics.jsonl")), proc)
    code, stderr, orphans = stop(proc, signal.SIGTERM, group=False)
    pre = next(results.rglob("pretrain/metrics.jsonl")).parent
    report(
        "SIGTERM to reproduce",
        f"exit {code}; its pretrain stage left {len(checkpoints(pre))} checkpoint(s)" + extras(stderr, orphans),
    )

    # Damaged metadata: one line, exit 2, nothing changed.
    for name, damage in (
        ("meta/info.json", lambda f: f.write_text("{not json")),
        ("meta/stats.json", lambda f: f.write_text('{"action": ')),
        ("meta/tasks.parquet", lambda f: f.write_bytes(f.read_bytes()[:40])),
    ):
        broken = work / "d" / "broken"
        shutil.rmtree(broken, ignore_errors=True)
        shutil.copytree(base, broken)
        damage(broken / name)
        before = digest(broken)
        for stage, argv in (
            (
                "collect",
                [
                    "collect",
                    "pendulum_dual",
                    "--episodes",
                    "1",
                    "--root",
                    str(work),
                    "--repo-id",
                    "d/broken",
                    "--no-video",
                    "--quiet",
                ],
            ),
            ("pretrain", ["pretrain", "--dataset", str(broken), "--out", str(work / "runs" / "x"), *SMOKE]),
            ("push", ["push", str(broken), "--repo-id", "d/broken"]),
        ):
            result = mvd(*argv)
            lines = result.stderr.strip().splitlines()
            report(
                f"{name} damaged, {stage}",
                f"exit {result.returncode}, {len(lines)} line(s), dataset "
                f"{'unchanged' if digest(broken) == before else 'CHANGED'}: {lines[-1] if lines else ''}"[:400],
            )

    # Settings that would be silently ignored, and a resume with other settings.
    result = mvd(
        "pretrain",
        "--dataset",
        str(base),
        "--out",
        str(work / "runs" / "y"),
        "--set",
        "world_model.latent='gaussian'",
        *SMOKE,
    )
    report("--set world_model.latent=...", f"exit {result.returncode}: {result.stderr.strip()}")
    result = mvd(
        "pretrain",
        "--dataset",
        str(base),
        "--out",
        str(work / "runs" / "nine"),
        "--resume",
        "--set",
        "world_model.lr=1e-3",
        "--quiet",
    )
    report("--resume with another --set", f"exit {result.returncode}: {result.stderr.strip()}")


if __name__ == "__main__":
    main()
