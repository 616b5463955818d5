"""Aggregation: Table 1 from per-seed scores (hand-computed), bold per row, the paper beside ours."""

import dataclasses
import json
import math

import pytest

from mvd_pipeline.atomic import write_json_atomic
from mvd_pipeline.stages.reproduce.aggregate import (
    CellResult,
    aggregate,
    curve_over_seeds,
    eval_curve,
    mean_std,
    render_latex,
    render_markdown,
    table_rows,
)
from mvd_pipeline.stages.reproduce.cells import load_cells
from mvd_pipeline.stages.reproduce.layout import RunPaths


def test_mean_std_by_hand():
    assert mean_std([100.0, 200.0, 300.0]) == (200.0, math.sqrt(20000 / 3))  # population std: 81.65
    assert mean_std([5.0]) == (5.0, 0.0)
    assert all(math.isnan(x) for x in mean_std([]))


def _finish(results, cell, seed, returns):
    paths = RunPaths(results, cell.name, seed)
    write_json_atomic(paths.done, {"digest": cell.digest, "mean": sum(returns) / len(returns), "returns": returns})
    paths.finetune.mkdir(parents=True, exist_ok=True)
    rows = [{"step": s, "split": "eval", "return": r} for s, r in ((30, 0.0), (60, returns[0]))]
    (paths.finetune / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


@pytest.fixture
def three_seed_cells():
    return [dataclasses.replace(c, seeds=3) for c in load_cells("smoke", ["reacher_blind_*"])]


def test_table_against_hand_computed_values(tmp_path, three_seed_cells):
    cells = {c.method: c for c in three_seed_cells}
    # mvdreamingv2: seed scores 100, 200, 300 -> 200.0 +- 81.6 (each seed's score = mean of its episodes)
    for seed, returns in enumerate(([90.0, 110.0], [200.0], [300.0, 300.0])):
        _finish(tmp_path, cells["mvdreamingv2"], seed, returns)
    # dreamer: 10, 30 (2 of 3 seeds) -> 20.0 +- 10.0
    _finish(tmp_path, cells["dreamer"], 0, [10.0])
    _finish(tmp_path, cells["dreamer"], 1, [30.0])
    # dreaming: one seed failed, none finished
    write_json_atomic(
        RunPaths(tmp_path, cells["dreaming"].name, 0).failed,
        {"stage": "pretrain", "returncode": 1, "log": "x.log", "tail": "boom"},
    )
    # a run finished under another recipe (stale digest) does not count
    write_json_atomic(RunPaths(tmp_path, cells["dreamerv2"].name, 0).done, {"digest": "old", "mean": 999.0})

    summary = aggregate(tmp_path, three_seed_cells, "smoke")
    md = (tmp_path / "table1.md").read_text()
    tex = (tmp_path / "table1.tex").read_text()
    ours = next(line for line in md.splitlines() if line.startswith("| Reacher (multi-view) | ours"))
    cols = [c.strip() for c in ours.strip("|").split("|")][2:]
    assert cols == ["not run", "**200.0 ± 81.6**", "20.0 ± 10.0 (2/3 seeds)", "not run", "failed", "not run"]
    paper = md.splitlines()[md.splitlines().index(ours) + 1]
    assert "588.6 ± 356.0" in paper and "**936.1 ± 95.9**" in paper and "860.9 ± 285.6" in paper
    assert "| Lift (single-view) | ours | --- | --- |" in md and "**330.9 ± 113.6**" in md and "410.4 ± 413.99" in md
    assert r"\textbf{200.0$\pm$81.6}" in tex and r"20.0$\pm$10.0 (2/3 seeds)" in tex
    assert r"\textbf{936.1$\pm$95.9}" in tex and r"\toprule" in tex and tex.count(r"\\") >= 8

    cell = summary["cells"][cells["mvdreamingv2"].name]
    assert cell["status"] == "done" and cell["mean"] == 200.0 and cell["std"] == pytest.approx(81.6497, abs=1e-4)
    assert cell["paper"] == {"mean": 936.1, "std": 95.9} and cell["per_seed"]["0"]["returns"] == [90.0, 110.0]
    assert cell["curve"]["steps"] == [30, 60] and cell["curve"]["mean"] == pytest.approx([0.0, (90 + 200 + 300) / 3])
    assert summary["cells"][cells["dreamer"].name]["status"] == "partial"
    assert summary["failed"] == [
        {"cell": cells["dreaming"].name, "seed": 0, "stage": "pretrain", "returncode": 1, "log": "x.log"}
    ]
    assert summary["cells"][cells["dreamerv2"].name]["status"] == "pending"
    assert (tmp_path / "curves_reacher_blind.png").stat().st_size > 1000
    assert json.loads((tmp_path / "summary.json").read_text())["profile"] == "smoke"
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temp files


def test_ties_are_all_bold():
    cells = [
        CellResult("a", "pendulum_dual", "dreamer", 1, scores={0: 5.0}),
        CellResult("b", "pendulum_dual", "dreaming", 1, scores={0: 5.0}),
        CellResult("c", "pendulum_dual", "dreamerv2", 1, scores={0: 1.0}),
    ]
    rows = table_rows(cells)
    row = next(r for r in rows if r["task"] == "pendulum_dual")
    assert row["best_ours"] == ["dreamer", "dreaming"] and row["best_paper"] == ["dreaming"]
    md = render_markdown(rows, ["dreamer", "dreamerv2", "dreaming"], "smoke", 1, 2)
    assert "| Pendulum (multi-view) | ours | **5.0 ± 0.0** | 1.0 ± 0.0 | **5.0 ± 0.0** |" in md
    assert r"\textbf{5.0$\pm$0.0}" in render_latex(rows, ["dreamer", "dreamerv2", "dreaming"], "smoke", 1, 2)


def test_curves_resumed_runs_and_seed_spread():
    # a run resumed from its env-step-60 checkpoint logs 90 and 120 again: the second pass wins
    rows = [{"split": "eval", "step": s, "return": r} for s, r in ((30, 1), (60, 2), (90, 3), (120, 4))]
    rows += [{"split": "train", "step": 100, "model_loss": 1.0}]
    rows += [{"split": "eval", "step": s, "return": r} for s, r in ((90, 30), (120, 40))]
    assert eval_curve(rows) == [(30, 1.0), (60, 2.0), (90, 30.0), (120, 40.0)]
    steps, mean, std, count = curve_over_seeds([[(0, 0.0), (10, 10.0)], [(0, 2.0), (10, 30.0)], [(0, 4.0), (5, 5.0)]])
    assert steps == [0, 5, 10] and count == [3, 3, 2]
    assert mean == pytest.approx([2.0, (5 + 16 + 5) / 3, 20.0])
    assert std[0] == pytest.approx(math.sqrt(8 / 3)) and std[2] == pytest.approx(10.0)
