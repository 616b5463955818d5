"""`mvd reproduce --profile smoke --jobs 2 [--cells 'pendulum_dual_*' ...]`
(also `python -m mvd_pipeline.stages.reproduce`).

Runs every Table 1 cell (stages/reproduce/cells.py) under a profile (recipes/table1/profiles/*.toml) and
writes results/<profile>/{table1.md, table1.tex, curves_<task>.png, reconstruction_<task>.png,
summary.json}. Start it again after a crash, a kill or Ctrl-C: finished runs are skipped and the
others continue from their checkpoints. Exit 0: every run finished; 1: some run failed (see
summary.json "failed" and each run's logs/); 2: bad input; 130: interrupted (143: by SIGTERM).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mvd_pipeline.errors import UserError
from mvd_pipeline.signals import interrupted_exit_code, stop_on_sigterm


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mvd reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--profile", default="paper", help="paper (GPU, paper-size) or smoke (tiny, CPU minutes)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel (each stage is its own process)")
    p.add_argument(
        "--cells",
        nargs="*",
        default=None,
        help="cell names or globs (e.g. 'pendulum_dual_*' lift_dreamer); default: all",
    )
    p.add_argument("--results", type=Path, default=Path("results"), help="results root; outputs in RESULTS/PROFILE")
    p.add_argument(
        "--aggregate-only", action="store_true", help="only rebuild the tables and figures from the runs on disk"
    )
    p.add_argument("--list", action="store_true", help="print the cells and their budgets, run nothing")
    p.add_argument("--no-progress", action="store_true", help="no live progress bars (events are still printed)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # lazy: the cells read the recipes, which load torch (~3 s, measured); `mvd reproduce --help` and the
    # `mvd` CLI (which imports this module) do not
    from mvd_pipeline.stages.reproduce.aggregate import aggregate
    from mvd_pipeline.stages.reproduce.cells import load_cells
    from mvd_pipeline.stages.reproduce.orchestrator import Orchestrator, console

    try:
        if args.jobs < 1:
            raise UserError(f"--jobs must be at least 1, not {args.jobs}")
        cells = load_cells(args.profile, args.cells)
        results = args.results / args.profile
        if args.list:
            for c in cells:
                print(
                    f"{c.name:30s} task={c.task:14s} method={c.method:13s} seeds={c.seeds} "
                    f"collect={c.collect_episodes} pretrain_steps={c.pretrain_steps} env_steps={c.env_steps} "
                    f"episode_steps={c.episode_steps or 'task'} eval_episodes={c.eval_episodes}"
                )
            return 0
        # The table always covers every cell of the profile; --cells only chooses what runs now.
        all_cells = load_cells(args.profile) if args.cells else cells
        if args.aggregate_only:
            aggregate(results, all_cells, args.profile)
            print(results / "table1.md")
            return 0

        last = [0.0]

        def refresh(_outcome) -> None:  # partial tables while long runs go on, at most once a minute
            if time.monotonic() - last[0] > 60:
                last[0] = time.monotonic()
                aggregate(results, all_cells, args.profile)

        stop_on_sigterm()
        orchestrator = Orchestrator(results, cells, jobs=args.jobs, progress=not args.no_progress, on_finished=refresh)
        console.print(
            f"reproduce Table 1, profile {args.profile}: {len(cells)} cells, "
            f"{len(orchestrator.runs())} runs, {args.jobs} at a time -> {results}"
        )
        interrupted = False
        try:
            outcomes = orchestrator.run()
        except KeyboardInterrupt:
            interrupted, outcomes = True, []
        summary = aggregate(results, all_cells, args.profile)
        print((results / "table1.md").read_text(), flush=True)
        failed = summary["failed"]
        for f in failed:
            console.print(
                f"[red]failed[/] {f['cell']} seed {f['seed']} in {f['stage']} (exit {f['returncode']}): {f['log']}"
            )
        console.print(f"outputs in {results}: table1.md, table1.tex, curves_*.png, reconstruction_*.png, summary.json")
        if interrupted:
            return interrupted_exit_code()
        return 1 if any(o.status == "failed" for o in outcomes) else 0
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
