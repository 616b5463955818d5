"""The orchestrator: every cell x seed through collect -> pretrain -> finetune -> eval, `jobs` at a time.

It is a process runner: every stage is its own `mvd` subprocess (dm_control and robosuite never
render in one process; a crashed stage takes nothing else with it), its output in the run's
`logs/<stage>.log`. State lives only in files (see `layout.py`), so a killed or crashed
reproduction continues where it stopped when started again:

- a run with `done.json` (written atomically after eval) and the cell's current recipe digest is
  skipped; a run whose recipe changed since is moved aside to `seed<k>.stale-<digest>` and rerun;
- a stage with `stages/<stage>.done` is skipped; an unfinished collect starts its dataset over (a
  random prefill is cheap and must be exactly its command line); pretrain and finetune always run
  with `--resume` (from their newest checkpoint, or from the start when they have none);
- a failed stage writes `failed.json` (stage, exit code, the log's tail) and the run stops there;
  the other runs go on; the next start retries it.
Ctrl-C or SIGTERM: each running stage gets one SIGINT (pretrain checkpoints), nothing new starts,
the tables are written from what finished, exit 130.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from mvd_pipeline.atomic import write_json_atomic, write_text_atomic
from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.reproduce.cells import Cell
from mvd_pipeline.stages.reproduce.layout import STAGES, RunPaths, read_json

console = Console(stderr=True)
LOG_TAIL_LINES = 40

# A stage runner: (stage, mvd argv, log path, child env, stop event, run paths) -> exit code.
StageRunner = Callable[[str, list[str], Path, dict, threading.Event, RunPaths], int]


def subprocess_runner(stage: str, argv: list[str], log: Path, env: dict, stop: threading.Event, paths: RunPaths) -> int:
    """`python -m mvd_pipeline.cli ARGV` (through the launcher) with output to `log`; one SIGINT on stop."""
    log.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "mvd_pipeline.stages.reproduce.launch", str(os.getpid()), *argv]
    with open(log, "ab") as out:
        out.write(f"\n$ mvd {' '.join(argv)}\n".encode())
        out.flush()
        child = subprocess.Popen(
            command, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True
        )  # Ctrl-C reaches us; we forward it once
        signalled_at = None
        while True:
            try:
                return child.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                pass
            if stop.is_set() and signalled_at is None:
                child.send_signal(signal.SIGINT)
                signalled_at = time.monotonic()
            elif signalled_at is not None and time.monotonic() - signalled_at > 120:
                child.kill()


@dataclass
class RunOutcome:
    cell: str
    seed: int
    status: str  # done | skipped | failed | interrupted
    stage: str | None = None
    message: str = ""


@dataclass
class Orchestrator:
    results: Path  # results/<profile>
    cells: list[Cell]
    jobs: int = 1
    runner: StageRunner = subprocess_runner
    progress: bool = True
    stop: threading.Event = field(default_factory=threading.Event)
    on_finished: Callable[[RunOutcome], None] | None = None

    # ------------------------------------------------------------------ plan
    def runs(self) -> list[tuple[Cell, int]]:
        """Seed-major: a whole first table before any second seed."""
        most = max((c.seeds for c in self.cells), default=0)
        return [(c, s) for s in range(most) for c in self.cells if s < c.seeds]

    def is_done(self, cell: Cell, seed: int) -> bool:
        done = read_json(RunPaths(self.results, cell.name, seed).done)
        return bool(done) and done.get("digest") == cell.digest

    # ------------------------------------------------------------------ one run
    def _child_env(self) -> dict:
        env = dict(os.environ)
        threads = str(max(1, (os.cpu_count() or 1) // max(1, self.jobs)))
        for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(key, threads)
        env.setdefault("HF_HUB_OFFLINE", "1")
        env.setdefault("TOKENIZERS_PARALLELISM", "false")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def stage_commands(self, cell: Cell, seed: int, paths: RunPaths) -> list[tuple[str, list[str]]]:
        steps = ["--episode-steps", str(cell.episode_steps)] if cell.episode_steps else []
        recipe = str(paths.recipe)
        return [
            (
                "collect",
                [
                    "collect",
                    cell.task,
                    "--episodes",
                    str(cell.collect_episodes),
                    *steps,
                    "--root",
                    str(paths.data_root),
                    "--repo-id",
                    paths.repo_id,
                    "--seed",
                    str(100_000 * seed),
                    "--quiet",
                ],
            ),
            (
                "pretrain",
                [
                    "pretrain",
                    "--dataset",
                    str(paths.dataset),
                    "--recipe",
                    recipe,
                    "--out",
                    str(paths.pretrain),
                    "--seed",
                    str(seed),
                    "--resume",
                    "--quiet",
                ],
            ),
            (
                "finetune",
                [
                    "finetune",
                    "--task",
                    cell.task,
                    "--from",
                    str(paths.pretrain),
                    "--dataset",
                    str(paths.dataset),
                    "--recipe",
                    recipe,
                    "--out",
                    str(paths.finetune),
                    "--seed",
                    str(seed),
                    *steps,
                    "--resume",
                    "--quiet",
                ],
            ),
            (
                "eval",
                [
                    "eval",
                    str(paths.finetune),
                    "--task",
                    cell.task,
                    "--episodes",
                    str(cell.eval_episodes),
                    *steps,
                    "--json",
                    str(paths.eval_json),
                ],
            ),
        ]

    def _prepare(self, cell: Cell, seed: int, paths: RunPaths) -> None:
        meta = read_json(paths.meta)
        if paths.root.exists() and (meta is None or meta.get("digest") != cell.digest):
            old = (meta or {}).get("digest", "unknown")
            target = paths.root.with_name(f"{paths.root.name}.stale-{old}")
            if target.exists():
                target = target.with_name(f"{target.name}-{int(time.time())}")
            console.print(
                f"[yellow]{cell.name} seed {seed}: its recipe changed since the run started; the old run "
                f"moves to {target} and a fresh one starts"
            )
            paths.root.rename(target)
        paths.root.mkdir(parents=True, exist_ok=True)
        if paths.failed.exists():
            paths.failed.unlink()
        write_text_atomic(paths.recipe, cell.recipe_toml)
        write_json_atomic(
            paths.meta,
            {"cell": cell.name, "task": cell.task, "method": cell.method, "seed": seed, "digest": cell.digest},
        )

    def run_one(self, cell: Cell, seed: int, report: Callable[[str, int | None, int | None], None]) -> RunOutcome:
        paths = RunPaths(self.results, cell.name, seed)
        if self.is_done(cell, seed):
            return RunOutcome(cell.name, seed, "skipped")
        if self.stop.is_set():
            return RunOutcome(cell.name, seed, "interrupted")
        self._prepare(cell, seed, paths)
        env = self._child_env()
        totals = {
            "collect": cell.collect_episodes,
            "pretrain": cell.pretrain_steps,
            "finetune": cell.env_steps,
            "eval": None,
        }
        for stage, argv in self.stage_commands(cell, seed, paths):
            if self.stop.is_set():
                return RunOutcome(cell.name, seed, "interrupted", stage)
            marker = paths.stage_marker(stage)
            if marker.exists():
                continue
            if stage == "collect":  # an unfinished prefill starts over: it must be exactly its command line
                shutil.rmtree(paths.data_root, ignore_errors=True)
            report(stage, 0, totals[stage])
            paths.log(stage).parent.mkdir(parents=True, exist_ok=True)
            start = time.monotonic()
            try:
                code = self.runner(stage, argv, paths.log(stage), env, self.stop, paths)
            except Exception as e:  # a runner that cannot start the stage: record it like a failed stage
                code = -1
                with open(paths.log(stage), "a") as f:
                    f.write(f"\norchestrator: could not run the stage: {type(e).__name__}: {e}\n")
            if code == 0 and stage == "eval":
                summary = read_json(paths.eval_json)
                if not summary or not summary.get("results"):
                    code = -2
                    with open(paths.log(stage), "a") as f:
                        f.write(f"\norchestrator: {paths.eval_json} is missing or has no results\n")
            if code != 0:
                if self.stop.is_set() or code in (130, -signal.SIGINT):
                    return RunOutcome(cell.name, seed, "interrupted", stage)
                tail = _tail(paths.log(stage), LOG_TAIL_LINES)
                write_json_atomic(
                    paths.failed,
                    {
                        "cell": cell.name,
                        "seed": seed,
                        "stage": stage,
                        "returncode": code,
                        "command": "mvd " + " ".join(argv),
                        "log": str(paths.log(stage)),
                        "tail": tail,
                        "time": time.time(),
                    },
                )
                last = next((line for line in reversed(tail.splitlines()) if line.strip()), "")
                return RunOutcome(cell.name, seed, "failed", stage, last)
            write_json_atomic(
                marker, {"seconds": round(time.monotonic() - start, 1), "command": "mvd " + " ".join(argv)}
            )
        summary = read_json(paths.eval_json)
        first = summary["results"][0]
        write_json_atomic(
            paths.done,
            {
                "cell": cell.name,
                "task": cell.task,
                "method": cell.method,
                "seed": seed,
                "digest": cell.digest,
                "mean": float(first["mean"]),
                "std": float(first["std"]),
                "returns": first.get("returns", []),
                "stage_seconds": {s: (read_json(paths.stage_marker(s)) or {}).get("seconds") for s in STAGES},
                "finished": time.time(),
            },
        )
        return RunOutcome(cell.name, seed, "done", None, f"return {float(first['mean']):.1f}")

    # ------------------------------------------------------------------ all runs
    def run(self) -> list[RunOutcome]:
        self.results.mkdir(parents=True, exist_ok=True)
        lock = open(self.results / ".lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(
                f"another reproduction is running on {self.results} (it holds {self.results / '.lock'}); "
                "wait for it or stop it first"
            ) from None
        try:
            return self._run_all()
        finally:
            lock.close()

    def _run_all(self) -> list[RunOutcome]:
        plan = self.runs()
        done_before = [(c, s) for c, s in plan if self.is_done(c, s)]
        todo = [(c, s) for c, s in plan if not self.is_done(c, s)]
        outcomes = [RunOutcome(c.name, s, "skipped") for c, s in done_before]
        if done_before:
            console.print(f"{len(done_before)} of {len(plan)} runs already finished: skipped")
        columns = (
            SpinnerColumn(),
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
        )
        with Progress(*columns, console=console, disable=not self.progress, refresh_per_second=2) as bar:
            overall = bar.add_task("runs", total=len(plan), completed=len(done_before), info="")
            failed = 0

            def work(cell: Cell, seed: int) -> RunOutcome:
                task = bar.add_task(f"{cell.name} s{seed}", total=None, info="")
                paths = RunPaths(self.results, cell.name, seed)
                watcher = {"stage": None, "total": None}

                def report(stage: str, completed: int | None, total: int | None) -> None:
                    watcher.update(stage=stage, total=total)
                    bar.update(task, info=stage, completed=completed or 0, total=total)

                stop_watch = threading.Event()

                def watch() -> None:  # the stage's own progress, from the tail of its metrics.jsonl
                    while not stop_watch.wait(2.0):
                        stage = watcher["stage"]
                        folder = {"pretrain": paths.pretrain, "finetune": paths.finetune}.get(stage)
                        step = _last_step(folder / "metrics.jsonl") if folder else None
                        if step is not None and not stop_watch.is_set():
                            try:
                                bar.update(task, completed=min(step, watcher["total"] or step))
                            except KeyError:  # the run ended meanwhile and its bar is gone
                                return

                thread = threading.Thread(target=watch, daemon=True)
                thread.start()
                try:
                    return self.run_one(cell, seed, report)
                except Exception as e:  # an orchestrator bug in one run must not stop the others
                    write_json_atomic(
                        paths.failed,
                        {
                            "cell": cell.name,
                            "seed": seed,
                            "stage": "orchestrator",
                            "returncode": -3,
                            "log": None,
                            "tail": f"{type(e).__name__}: {e}",
                            "time": time.time(),
                        },
                    )
                    return RunOutcome(cell.name, seed, "failed", "orchestrator", f"{type(e).__name__}: {e}")
                finally:
                    stop_watch.set()
                    thread.join(timeout=5)
                    bar.remove_task(task)

            pool = ThreadPoolExecutor(max_workers=max(1, self.jobs), thread_name_prefix="run")
            futures = {pool.submit(work, c, s): (c, s) for c, s in todo}
            pending = set(futures)
            try:
                while pending:
                    finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    for future in finished:
                        if future.cancelled():
                            continue
                        outcome = future.result()
                        outcomes.append(outcome)
                        if outcome.status == "done":
                            bar.advance(overall)
                            console.print(f"[green]done[/] {outcome.cell} seed {outcome.seed}: {outcome.message}")
                        elif outcome.status == "failed":
                            failed += 1
                            bar.advance(overall)
                            log = RunPaths(self.results, outcome.cell, outcome.seed).log(outcome.stage or "eval")
                            console.print(
                                f"[red]failed[/] {outcome.cell} seed {outcome.seed} in {outcome.stage}: "
                                f"{outcome.message}  (log: {log})"
                            )
                        bar.update(overall, info=f"{failed} failed" if failed else "")
                        if self.on_finished is not None:
                            self.on_finished(outcome)
            except KeyboardInterrupt:
                self.stop.set()
                console.print(
                    "[yellow]interrupted: stopping the running stages (they checkpoint); start the same "
                    "command again to continue"
                )
                for future in pending:
                    future.cancel()
                for future in pending:
                    if not future.cancelled():
                        try:
                            outcomes.append(future.result())
                        except Exception:  # pragma: no cover - reported by the run itself
                            pass
                raise
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
        return outcomes


def _tail(path: Path, lines: int) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 64 * 1024))
            text = f.read().decode(errors="replace")
    except OSError:
        return ""
    text = text.replace("\r", "\n")
    return "\n".join(line for line in text.splitlines()[-lines:])


def _last_step(path: Path) -> int | None:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            return int(json.loads(line)["step"])
        except (ValueError, KeyError, TypeError):
            continue
    return None
