"""Runs -> Table 1 (markdown and LaTeX, the paper's numbers beside ours), learning curves, Fig. 8 and
summary.json. Reads only files the runs left (done.json, finetune/metrics.jsonl, pretrain/pictures),
so it can be rerun at any time, also while runs are still going (`--aggregate-only`).

Numbers: a run's final score is the mean return of its `mvd eval` episodes; a cell's entry is the
mean +- standard deviation of those scores over its finished seeds (population std, ddof = 0, so one
seed gives +- 0.0). Bold marks the best mean of a row (ties all bold), ours and the paper's apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from mvd_pipeline.atomic import save_figure_atomic, write_json_atomic, write_text_atomic
from mvd_pipeline.runs.metrics_log import read_metrics
from mvd_pipeline.stages.reproduce.cells import (
    METHOD_LABELS,
    METHODS,
    MULTI_VIEW_METHODS,
    PAPER,
    ROWS,
    Cell,
    table_order,
)
from mvd_pipeline.stages.reproduce.layout import RunPaths, read_json

PAPER_CITATION = "Kinose et al. 2022, Multi-View Dreaming, Table 1"


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and population standard deviation (ddof 0)."""
    if not values:
        return math.nan, math.nan
    mean = sum(values) / len(values)
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))


@dataclass
class CellResult:
    name: str
    task: str
    method: str
    seeds_planned: int
    scores: dict[int, float] = field(default_factory=dict)  # seed -> final mean return
    returns: dict[int, list[float]] = field(default_factory=dict)  # seed -> episode returns
    failed: dict[int, dict] = field(default_factory=dict)  # seed -> failed.json
    curves: dict[int, list[tuple[int, float]]] = field(default_factory=dict)  # seed -> [(env step, return)]

    @property
    def mean(self) -> float:
        return mean_std(list(self.scores.values()))[0]

    @property
    def std(self) -> float:
        return mean_std(list(self.scores.values()))[1]

    @property
    def status(self) -> str:
        if len(self.scores) >= self.seeds_planned:
            return "done"
        if self.failed:
            return "failed"
        return "partial" if self.scores else "pending"


def eval_curve(rows: list[dict]) -> list[tuple[int, float]]:
    """(env step, return) of a finetune run's eval rows in file order. A resumed run rewinds to its
    checkpoint and logs again from there: a row at or before the last kept step drops the kept rows
    from that step on, so the curve is the one of the run that finished."""
    points: list[tuple[int, float]] = []
    for row in rows:
        if row.get("split") != "eval" or not isinstance(row.get("return"), (int, float)):
            continue
        step = int(row["step"])
        while points and points[-1][0] >= step:
            points.pop()
        points.append((step, float(row["return"])))
    return points


def collect_results(results: Path, cells: list[Cell]) -> list[CellResult]:
    out = []
    for cell in cells:
        res = CellResult(cell.name, cell.task, cell.method, cell.seeds)
        for seed in range(cell.seeds):
            paths = RunPaths(results, cell.name, seed)
            done = read_json(paths.done)
            if done and done.get("digest") == cell.digest:
                res.scores[seed] = float(done["mean"])
                res.returns[seed] = [float(r) for r in done.get("returns", [])]
            else:
                failed = read_json(paths.failed)
                if failed:
                    res.failed[seed] = failed
            if seed in res.scores:  # finished runs only: a curve still growing would bias the mean
                curve = eval_curve(read_metrics(paths.finetune))
                if curve:
                    res.curves[seed] = curve
        out.append(res)
    return out


# ---------------------------------------------------------------------------------------------
# Table 1


def _tasks_and_methods(cells: list[CellResult]) -> tuple[list[str], list[str]]:
    tasks = list(ROWS) + sorted({c.task for c in cells} - set(ROWS))
    methods = list(METHODS) + sorted({c.method for c in cells} - set(METHODS))
    return tasks, methods


def _best(values: dict[str, float]) -> set[str]:
    finite = {k: v for k, v in values.items() if v is not None and math.isfinite(v)}
    if not finite:
        return set()
    top = max(finite.values())
    return {k for k, v in finite.items() if v == top}


def _paper_float(entry) -> float | None:
    return None if entry is None else float(entry[0])


def table_rows(cells: list[CellResult]) -> list[dict]:
    """Per task: our entries and the paper's, with the best of each marked. What md and tex print."""
    by_key = {(c.task, c.method): c for c in cells}
    tasks, methods = _tasks_and_methods(cells)
    rows = []
    for task in tasks:
        ours: dict[str, dict] = {}
        for method in methods:
            c = by_key.get((task, method))
            if c is None:
                ours[method] = {"kind": "absent"}
            elif c.scores:
                ours[method] = {
                    "kind": "value",
                    "mean": c.mean,
                    "std": c.std,
                    "seeds": len(c.scores),
                    "planned": c.seeds_planned,
                    "failed": len(c.failed),
                }
            elif c.failed:
                ours[method] = {"kind": "failed", "failed": len(c.failed), "planned": c.seeds_planned}
            else:
                ours[method] = {"kind": "pending"}
        paper = {m: PAPER.get(task, {}).get(m, "absent") for m in methods}
        if task not in PAPER and not any(v["kind"] != "absent" for v in ours.values()):
            continue
        if all(v["kind"] == "absent" for v in ours.values()) and task not in ROWS:
            continue
        best_ours = _best({m: v.get("mean") for m, v in ours.items() if v["kind"] == "value"})
        best_paper = _best({m: _paper_float(p) for m, p in paper.items() if p not in ("absent", None)})
        rows.append(
            {
                "task": task,
                "label": ROWS.get(task, task),
                "ours": ours,
                "paper": paper,
                "best_ours": sorted(best_ours),
                "best_paper": sorted(best_paper),
            }
        )
    return rows


def _fmt_ours(entry: dict, tex: bool) -> str:
    pm = r"$\pm$" if tex else " ± "
    kind = entry["kind"]
    if kind == "absent":
        return "---"
    if kind == "pending":
        return "not run"
    if kind == "failed":
        return "failed"
    text = f"{entry['mean']:.1f}{pm}{entry['std']:.1f}"
    notes = []
    if entry["seeds"] < entry["planned"]:
        notes.append(f"{entry['seeds']}/{entry['planned']} seeds")
    if entry.get("failed"):
        notes.append(f"{entry['failed']} failed")
    return text + (f" ({', '.join(notes)})" if notes else "")


def _fmt_paper(entry, tex: bool) -> str:
    if entry == "absent":
        return ""
    if entry is None:
        return "---"
    pm = r"$\pm$" if tex else " ± "
    return f"{entry[0]}{pm}{entry[1]}"


def _bold(text: str, on: bool, tex: bool) -> str:
    if not on or text in ("", "---"):
        return text
    if tex:
        head, sep, tail = text.partition(" (")
        return rf"\textbf{{{head}}}" + (f" ({tail}" if sep else "")
    return f"**{text}**"


def _caption(profile: str, seeds: int, eval_episodes: int) -> str:
    return (
        f"Final evaluation return, mean ± std over {seeds} seed(s) of each seed's mean over "
        f"{eval_episodes} evaluation episodes (profile `{profile}`); bold = best of the row. "
        f"Rows *paper*: {PAPER_CITATION}, as printed (bold = the paper's best)."
    )


def render_markdown(rows: list[dict], methods: list[str], profile: str, seeds: int, eval_episodes: int) -> str:
    head = "| Task | | " + " | ".join(METHOD_LABELS.get(m, m) for m in methods) + " |"
    lines = [
        f"# Table 1 ({profile} profile)",
        "",
        _caption(profile, seeds, eval_episodes),
        "",
        head,
        "|---|---|" + "---|" * len(methods),
    ]
    for row in rows:
        ours = [_bold(_fmt_ours(row["ours"][m], False), m in row["best_ours"], False) for m in methods]
        paper = [_bold(_fmt_paper(row["paper"][m], False), m in row["best_paper"], False) for m in methods]
        lines.append(f"| {row['label']} | ours | " + " | ".join(ours) + " |")
        lines.append("| | paper | " + " | ".join(paper) + " |")
    if profile != "paper":
        lines += [
            "",
            f"The `{profile}` profile runs tiny models for minutes: its returns test the code path and "
            "say nothing about the methods.",
        ]
    return "\n".join(lines) + "\n"


def _tex_escape(text: str) -> str:
    return text.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&").replace("#", r"\#")


def render_latex(rows: list[dict], methods: list[str], profile: str, seeds: int, eval_episodes: int) -> str:
    cols = "ll" + "c" * len(methods)
    caption = (
        f"Final evaluation return, mean $\\pm$ std over {seeds} seed(s) of each seed's mean over "
        f"{eval_episodes} evaluation episodes (profile \\texttt{{{_tex_escape(profile)}}}); bold: best of "
        f"the row. Rows \\emph{{paper}}: {PAPER_CITATION}, as printed."
    )
    lines = [
        r"% Generated by python -m mvd_pipeline.stages.reproduce; needs \usepackage{booktabs}.",
        r"\begin{table*}[ht]",
        r"\centering",
        rf"\caption{{{caption}}}",
        r"\label{tab:table1-" + _tex_escape(profile) + "}",
        r"\begin{small}",
        rf"\begin{{tabular}}{{{cols}}}",
        r"\toprule",
        " & & " + " & ".join(METHOD_LABELS.get(m, _tex_escape(m)) for m in methods) + r" \\",
        r"\midrule",
    ]
    for i, row in enumerate(rows):
        ours = [_bold(_tex_escape(_fmt_ours(row["ours"][m], True)), m in row["best_ours"], True) for m in methods]
        paper = [_bold(_fmt_paper(row["paper"][m], True), m in row["best_paper"], True) for m in methods]
        lines.append(f"{_tex_escape(row['label'])} & ours & " + " & ".join(ours) + r" \\")
        lines.append(r" & \emph{paper} & " + " & ".join(paper) + r" \\")
        if i < len(rows) - 1:
            lines.append(r"\midrule")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{small}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Curves (Figs. 5-7) and Fig. 8


def curve_over_seeds(curves: list[list[tuple[int, float]]]) -> tuple[list[int], list[float], list[float], list[int]]:
    """Mean and std over seeds on the union of their evaluation steps; a seed contributes (linearly
    interpolated) only inside the range of steps it reached."""
    curves = [c for c in curves if c]
    if not curves:
        return [], [], [], []
    grid = sorted({s for c in curves for s, _ in c})
    stack = np.full((len(curves), len(grid)), np.nan)
    for i, c in enumerate(curves):
        xs = np.array([s for s, _ in c], float)
        ys = np.array([v for _, v in c], float)
        g = np.array(grid, float)
        inside = (g >= xs[0]) & (g <= xs[-1])
        stack[i, inside] = np.interp(g[inside], xs, ys)
    count = (~np.isnan(stack)).sum(0)
    mean = np.nanmean(stack, 0)
    std = np.sqrt(np.nanmean((stack - mean) ** 2, 0))
    return grid, mean.tolist(), std.tolist(), count.tolist()


def plot_curves(results: list[CellResult], task: str, path: Path, profile: str) -> Path | None:
    # lazy: matplotlib.pyplot costs ~0.8-1.3 s (measured); only the figures need it, not the tables
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = sorted(
        [c for c in results if c.task == task and c.curves], key=lambda c: table_order(c.name, c.task, c.method)
    )
    if not cells:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for c in cells:
        steps, mean, std, _ = curve_over_seeds(list(c.curves.values()))
        label = f"{METHOD_LABELS.get(c.method, c.method)} ({len(c.curves)} seed{'s' if len(c.curves) != 1 else ''})"
        (line,) = ax.plot(steps, mean, lw=1.6, label=label, marker="o" if len(steps) < 12 else None, ms=3)
        lo = [m - s for m, s in zip(mean, std)]
        hi = [m + s for m, s in zip(mean, std)]
        ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.18, lw=0)
    ax.set_title(f"{ROWS.get(task, task)}: evaluation return while training ({profile} profile)", fontsize=10)
    ax.set_xlabel("environment steps (agent steps, after action repeat)")
    ax.set_ylabel("evaluation return (mean ± std over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path


def reconstruction_source(results_dir: Path, cells: list[Cell], task: str) -> tuple[Cell, int, Path] | None:
    """The newest pretrain picture of the task's multi-view run (MVDreamingV2 first), lowest seed first."""
    for method in MULTI_VIEW_METHODS:
        for cell in cells:
            if cell.task != task or cell.method != method:
                continue
            for seed in range(cell.seeds):
                pictures = sorted((RunPaths(results_dir, cell.name, seed).pretrain / "pictures").glob("step-*.png"))
                if pictures:
                    return cell, seed, pictures[-1]
    return None


def plot_reconstruction(source: tuple[Cell, int, Path], path: Path, profile: str) -> Path:
    # lazy: as plot_curves'
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    cell, seed, picture = source
    image = mpimg.imread(str(picture))
    h, w = image.shape[:2]
    step = picture.stem.split("-")[-1].lstrip("0") or "0"
    caption = [
        f"Fig. 8 ({profile}): {ROWS.get(cell.task, cell.task)}",
        f"{METHOD_LABELS.get(cell.method, cell.method)}, seed {seed}, pretrain step {step}",
        "columns: each camera | each view decoded from the fused latent",
        "rows 'rec': filtered posterior; rows 'pred': open-loop from the prior",
    ]
    top = 16 * len(caption) + 8
    fig = plt.figure(figsize=(w / 100, (h + top) / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, h / (h + top)))
    ax.imshow(image, interpolation="nearest")
    ax.axis("off")
    for i, line in enumerate(caption):
        fig.text(
            0.01, 1 - (16 * i + 14) / (h + top), line, fontsize=8 if i else 9, fontweight="bold" if i == 0 else "normal"
        )
    save_figure_atomic(fig, path, dpi=100)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------


def aggregate(results_dir: Path, cells: list[Cell], profile: str) -> dict:
    """Write table1.md, table1.tex, curves_<task>.png, reconstruction_<task>.png, summary.json."""
    results_dir = Path(results_dir)
    results = collect_results(results_dir, cells)
    rows = table_rows(results)
    _, methods = _tasks_and_methods(results)
    seeds = max((c.seeds for c in cells), default=0)
    eval_episodes = max((c.eval_episodes for c in cells), default=0)
    write_text_atomic(results_dir / "table1.md", render_markdown(rows, methods, profile, seeds, eval_episodes))
    write_text_atomic(results_dir / "table1.tex", render_latex(rows, methods, profile, seeds, eval_episodes))
    figures = {}
    for task in sorted({c.task for c in cells}, key=lambda t: (list(ROWS).index(t) if t in ROWS else 99, t)):
        curve = plot_curves(results, task, results_dir / f"curves_{task}.png", profile)
        if curve:
            figures[f"curves_{task}"] = curve.name
        source = reconstruction_source(results_dir, cells, task)
        if source is not None:
            figures[f"reconstruction_{task}"] = plot_reconstruction(
                source, results_dir / f"reconstruction_{task}.png", profile
            ).name
    by_name = {c.name: c for c in cells}
    summary = {
        "profile": profile,
        "generated": datetime.now(UTC).isoformat(timespec="seconds"),
        "paper": PAPER_CITATION,
        "statistic": "per seed: mean return over the final mvd eval episodes; per cell: mean and population "
        "std (ddof 0) over finished seeds",
        "cells": {
            r.name: {
                "task": r.task,
                "row": ROWS.get(r.task, r.task),
                "method": r.method,
                "status": r.status,
                "seeds_planned": r.seeds_planned,
                "seeds_done": sorted(r.scores),
                "mean": r.mean if r.scores else None,
                "std": r.std if r.scores else None,
                "per_seed": {str(s): {"mean": v, "returns": r.returns.get(s, [])} for s, v in sorted(r.scores.items())},
                "paper": (
                    None
                    if PAPER.get(r.task, {}).get(r.method) is None
                    else {"mean": float(PAPER[r.task][r.method][0]), "std": float(PAPER[r.task][r.method][1])}
                ),
                "budget": {
                    "pretrain_steps": by_name[r.name].pretrain_steps,
                    "env_steps": by_name[r.name].env_steps,
                    "collect_episodes": by_name[r.name].collect_episodes,
                    "episode_steps": by_name[r.name].episode_steps,
                    "eval_episodes": by_name[r.name].eval_episodes,
                },
                "digest": by_name[r.name].digest,
                "curve": dict(zip(("steps", "mean", "std", "seeds"), curve_over_seeds(list(r.curves.values())))),
                "failed": {
                    str(s): {k: f.get(k) for k in ("stage", "returncode", "log", "tail")}
                    for s, f in sorted(r.failed.items())
                },
            }
            for r in results
        },
        "table": rows,
        "figures": figures,
        "failed": [
            {"cell": r.name, "seed": s, "stage": f.get("stage"), "returncode": f.get("returncode"), "log": f.get("log")}
            for r in results
            for s, f in sorted(r.failed.items())
        ],
    }
    write_json_atomic(results_dir / "summary.json", summary)
    return summary
