"""Orchestrator with a fake stage runner: order of stages, resume skips finished work, a failing
cell is recorded while the others finish, a changed recipe makes a run stale."""

import dataclasses
import json
import sys

import pytest

from mvd_pipeline.stages.reproduce.aggregate import aggregate
from mvd_pipeline.stages.reproduce.cells import load_cells
from mvd_pipeline.stages.reproduce.layout import RunPaths
from mvd_pipeline.stages.reproduce.orchestrator import Orchestrator

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from helpers_reproduce import FakeRunner, fake_score  # noqa: E402

CELLS = ["pendulum_dual_mvdreamingv2", "pendulum_dual_dreamer", "reacher_blind_dreaming"]


@pytest.fixture
def cells():
    return [dataclasses.replace(c, seeds=2) for c in load_cells("smoke", CELLS)]


def _orchestrator(tmp_path, cells, runner, jobs=2):
    return Orchestrator(tmp_path, cells, jobs=jobs, runner=runner, progress=False)


def test_every_run_goes_through_the_four_stages_then_resume_skips_it(tmp_path, cells):
    runner = FakeRunner()
    outcomes = _orchestrator(tmp_path, cells, runner).run()
    assert sorted((o.cell, o.seed, o.status) for o in outcomes) == sorted(
        (c.name, s, "done") for c in cells for s in range(2)
    )
    for cell in cells:
        for seed in range(2):
            stages = [st for c, s, st in runner.stages_run(cell.name) if s == seed]
            assert stages == ["collect", "pretrain", "finetune", "eval"]
            done = json.loads(RunPaths(tmp_path, cell.name, seed).done.read_text())
            assert done["mean"] == fake_score(cell.name, seed) and done["digest"] == cell.digest
    argv = {st: a for c, s, st, a in runner.calls if (c, s) == (cells[1].name, 1)}
    assert "--resume" in argv["pretrain"] and "--resume" in argv["finetune"]
    assert argv["pretrain"][argv["pretrain"].index("--seed") + 1] == "1"
    assert argv["collect"][argv["collect"].index("--seed") + 1] == "100000"
    assert argv["finetune"][argv["finetune"].index("--episode-steps") + 1] == str(cells[1].episode_steps)
    assert argv["pretrain"][argv["pretrain"].index("--recipe") + 1].endswith("seed1/recipe.toml")

    again = FakeRunner()
    outcomes = _orchestrator(tmp_path, cells, again).run()
    assert again.calls == [] and {o.status for o in outcomes} == {"skipped"}


def test_an_interrupted_run_continues_from_its_unfinished_stage(tmp_path, cells):
    cells = cells[:1]
    first = FakeRunner(interrupt=(cells[0].name, "finetune"))
    outcomes = _orchestrator(tmp_path, cells, first, jobs=1).run()
    assert {(o.seed, o.status, o.stage) for o in outcomes} == {(0, "interrupted", "finetune"), (1, "interrupted", None)}
    assert {s for _, s, _ in first.stages_run()} == {0}  # nothing new starts after the interruption
    assert not RunPaths(tmp_path, cells[0].name, 0).done.exists()
    assert not RunPaths(tmp_path, cells[0].name, 0).failed.exists()  # an interruption is not a failure

    second = FakeRunner()
    outcomes = _orchestrator(tmp_path, cells, second, jobs=1).run()
    assert {o.status for o in outcomes} == {"done"}
    assert second.stages_run() == [
        (cells[0].name, 0, "finetune"),
        (cells[0].name, 0, "eval"),
        (cells[0].name, 1, "collect"),
        (cells[0].name, 1, "pretrain"),
        (cells[0].name, 1, "finetune"),
        (cells[0].name, 1, "eval"),
    ]


def test_a_failing_cell_is_recorded_and_the_others_finish(tmp_path, cells):
    bad = "pendulum_dual_dreamer"
    runner = FakeRunner(fail={(bad, "pretrain"): 1})
    outcomes = _orchestrator(tmp_path, cells, runner).run()
    status = {(o.cell, o.seed): o.status for o in outcomes}
    assert all(status[(c.name, s)] == ("failed" if c.name == bad else "done") for c in cells for s in range(2))
    assert not [st for c, s, st in runner.stages_run(bad) if st in ("finetune", "eval")]
    failed = json.loads(RunPaths(tmp_path, bad, 0).failed.read_text())
    assert (
        failed["stage"] == "pretrain"
        and failed["returncode"] == 1
        and "RuntimeError: boom in pretrain" in failed["tail"]
    )
    assert next(o for o in outcomes if o.cell == bad).message == "RuntimeError: boom in pretrain"

    summary = aggregate(tmp_path, cells, "smoke")
    assert {(f["cell"], f["seed"], f["stage"]) for f in summary["failed"]} == {
        (bad, 0, "pretrain"),
        (bad, 1, "pretrain"),
    }
    md = (tmp_path / "table1.md").read_text()
    assert "failed" in next(line for line in md.splitlines() if line.startswith("| Pendulum (multi-view) | ours"))
    assert (tmp_path / "reconstruction_pendulum_dual.png").is_file()  # from the MVDreamingV2 run
    assert not (tmp_path / "reconstruction_reacher_blind.png").exists()  # no multi-view method ran there

    retry = FakeRunner()  # the next start retries the failed runs only, from the stage that failed
    _orchestrator(tmp_path, cells, retry).run()
    assert sorted(retry.stages_run()) == sorted(
        (bad, s, st) for s in range(2) for st in ("pretrain", "finetune", "eval")
    )
    assert not RunPaths(tmp_path, bad, 0).failed.exists()


def test_a_changed_recipe_reruns_the_cell_and_keeps_the_old_run(tmp_path, cells):
    cells = cells[:1]
    _orchestrator(tmp_path, cells, FakeRunner()).run()
    changed = [dataclasses.replace(cells[0], digest="0123456789abcdef")]
    runner = FakeRunner()
    _orchestrator(tmp_path, changed, runner).run()
    assert len(runner.calls) == 8
    stale = sorted(p.name for p in (tmp_path / "runs" / cells[0].name).iterdir())
    assert stale == ["seed0", f"seed0.stale-{cells[0].digest}", "seed1", f"seed1.stale-{cells[0].digest}"]


def test_a_runner_that_raises_is_a_failed_stage(tmp_path, cells):
    def broken(stage, argv, log, env, stop, paths):
        raise FileNotFoundError("no python")

    outcomes = _orchestrator(tmp_path, cells[:1], broken).run()
    assert {o.status for o in outcomes} == {"failed"}
    failed = json.loads(RunPaths(tmp_path, cells[0].name, 0).failed.read_text())
    assert failed["stage"] == "collect" and "no python" in failed["tail"]


def test_child_environment_splits_the_cores(tmp_path, cells, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 8)
    env = Orchestrator(tmp_path, cells, jobs=4)._child_env()
    assert env["OMP_NUM_THREADS"] == "2" and env["PYTHONUNBUFFERED"] == "1"
