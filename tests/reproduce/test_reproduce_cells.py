"""Table 1 cells and profiles: the cells derived from the rows and the method table, one shared base."""

import tomllib

import pytest
from conftest import one_line_error

from mvd_pipeline.config import find_recipe, load_recipe
from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.reproduce.cells import (
    METHODS,
    PAPER,
    ROWS,
    TABLE_DIR,
    cell_names,
    load_cells,
    profiles,
    resolve_cell,
    select_cells,
)


def test_the_cells_are_the_rows_times_the_methods_the_cameras_allow_and_the_paper_reports():
    names = cell_names()
    expected = {f"{t}_{m}" for t in ROWS for m in METHODS if PAPER[t][m] is not None}
    assert set(names) == expected and len(names) == 22  # Lift (single-view) has the four baselines only
    assert sorted(p.name for p in TABLE_DIR.glob("*.toml")) == ["base.toml"]  # no file per cell
    for name in names:
        cell = resolve_cell(name, "paper")
        assert f"{cell.task}_{cell.method}" == name
        assert tomllib.loads(cell.recipe_toml)["method"] == cell.method


def test_profiles_resolve_every_cell_into_a_stage_recipe(tmp_path):
    assert {"paper", "smoke"} <= set(profiles())
    assert find_recipe("table1/base").name == "base.toml"  # names relative to recipes/ work
    paper, smoke = load_cells("paper"), load_cells("smoke")
    assert [c.name for c in paper] == [c.name for c in smoke]
    for p, s in zip(paper, smoke):
        assert (p.task, p.method) == (s.task, s.method)
        assert p.seeds == 3 and s.seeds == 1
        assert p.env_steps == 500_000 and s.env_steps <= 200 and s.pretrain_steps <= 50
        assert s.episode_steps and s.episode_steps <= 50
        assert p.digest != s.digest
        for cell in (p, s):  # the flat recipe is what every stage loads; it has no orchestrator keys
            path = tmp_path / f"{cell.name}.toml"
            path.write_text(cell.recipe_toml)
            recipe = load_recipe(path)
            assert recipe.method == cell.method and "reproduce" not in tomllib.loads(cell.recipe_toml)
    big, tiny = load_recipe_text(tmp_path, paper[0]), load_recipe_text(tmp_path, smoke[0])
    assert big.agent.world_model.deter == 200 and tiny.agent.world_model.deter == 32
    assert big.agent.world_model.lr == tiny.agent.world_model.lr  # the profile changes sizes, not the method


def load_recipe_text(tmp_path, cell):
    path = tmp_path / "r.toml"
    path.write_text(cell.recipe_toml)
    return load_recipe(path)


def test_table_order_and_cell_selection():
    cells = load_cells("smoke", ["pendulum_dual_dreamer,pendulum_dual_mvdreamingv2"])
    assert [c.name for c in cells] == ["pendulum_dual_mvdreamingv2", "pendulum_dual_dreamer"]  # paper's column order
    assert select_cells(["lift_single_*"]) == [f"lift_single_{m}" for m in sorted(METHODS[2:])]


@pytest.mark.parametrize(
    "call, needle",
    [
        (lambda: load_cells("gpu"), "no profile 'gpu'"),
        (lambda: select_cells(["nothing_*"]), "matches no cell"),
        (lambda: resolve_cell("pendulum_dual_nomethod", "smoke"), "no Table 1 cell"),
    ],
)
def test_bad_input_is_one_line(call, needle):
    with pytest.raises(UserError) as err:
        call()
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_entry_point_lists_cells_and_rejects_bad_input(capsys):
    from mvd_pipeline.stages.reproduce.__main__ import main

    assert main(["--profile", "smoke", "--list", "--cells", "lift_*v2", "lift_dreamer"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert len(listed) == 6 and all("task=lift" in line and "env_steps=90" in line for line in listed)
    assert main(["--profile", "gpu"]) == 2 and "error: no profile 'gpu'" in capsys.readouterr().err
    assert main(["--profile", "smoke", "--jobs", "0"]) == 2


def test_reproduce_is_a_command_of_the_main_cli(mvd):
    listed = mvd("reproduce", "--profile", "smoke", "--list", "--cells", "lift_dreamer")
    assert listed.returncode == 0, listed.stderr
    assert listed.stdout.splitlines()[0].startswith("lift_dreamer ") and "task=lift" in listed.stdout
    assert "--aggregate-only" in mvd("reproduce", "--help").stdout  # its own options, parsed by it
    one_line_error(mvd("reproduce", "--profile", "gpu"), "no profile 'gpu'")


def test_a_profile_extends_a_size_recipe_and_never_sets_the_method(tmp_path, monkeypatch):
    import mvd_pipeline.stages.reproduce.cells as cells

    smoke = load_recipe("smoke")
    recipe = load_recipe(find_recipe(_write(tmp_path / "r.toml", resolve_cell("lift_dreamer", "smoke").recipe_toml)))
    assert recipe.agent.world_model.deter == smoke.agent.world_model.deter  # the sizes come from smoke.toml
    assert recipe.train.steps == 10 != smoke.train.steps  # the profile's own budget wins
    assert recipe.method == "dreamer"

    monkeypatch.setattr(cells, "PROFILE_DIR", tmp_path)
    _write(tmp_path / "mine.toml", 'extends = "smoke"\nmethod = "dreamerv2"\n')
    with pytest.raises(UserError) as err:
        resolve_cell("lift_dreamer", "mine")
    assert "sets method" in str(err.value) and "\n" not in str(err.value)
    _write(tmp_path / "other.toml", 'extends = "smoke"\n[reproduce]\ntask = "pendulum_dual"\n')
    with pytest.raises(UserError) as err:
        resolve_cell("lift_dreamer", "other")
    assert "the task is the cell's" in str(err.value) and "\n" not in str(err.value)


def _write(path, text):
    path.write_text(text)
    return path
