"""Recipes: files in recipes/, inheritance, CLI overrides, one-line errors for unknown keys."""

import pytest

from mvd_pipeline.config import RECIPE_DIR, Recipe, load_recipe, parse_override
from mvd_pipeline.errors import UserError


def test_smoke_extends_base_and_overrides_win():
    base = load_recipe("base")
    smoke = load_recipe("smoke", ["world_model.deter=48", "train.device='cpu'", "recipe.method=dreamer"])
    assert smoke.agent.world_model.deter == 48 and base.agent.world_model.deter == 200
    assert smoke.agent.world_model.lr == base.agent.world_model.lr  # inherited, not restated
    assert smoke.train.steps < base.train.steps and smoke.train.device == "cpu" and smoke.method == "dreamer"


def test_every_recipe_file_loads():
    names = sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))
    assert {"base", "smoke"} <= set(names)
    for name in names:
        assert isinstance(load_recipe(name), Recipe)


def test_round_trip_through_a_dict():
    recipe = load_recipe("smoke", ["behavior.horizon=7"])
    assert Recipe.from_dict(recipe.to_dict()) == recipe


@pytest.mark.parametrize(
    "override, needle",
    [
        ("world_model.dter=3", "unknown recipe key world_model.dter"),
        ("trian.steps=3", "unknown recipe section 'trian'"),
        ("train.steps=many", "should be of type int"),
        ("steps=3", "section.key=value"),
    ],
)
def test_bad_overrides_are_one_line(override, needle):
    with pytest.raises(UserError) as err:
        load_recipe("smoke", [override])
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_unknown_recipe_lists_known_ones():
    with pytest.raises(UserError, match="smoke"):
        load_recipe("no_such_recipe")


def test_override_values_are_toml_literals():
    assert parse_override("train.seq_len=64") == ("train", "seq_len", 64)
    assert parse_override("agent.bf16=true") == ("agent", "bf16", True)
    assert parse_override("world_model.lr=1e-4") == ("world_model", "lr", 1e-4)
    assert parse_override("train.views=front,side") == ("train", "views", "front,side")


def test_views_are_one_typed_tuple_from_every_source(tmp_path):
    """--set (a comma string), a recipe file (a TOML list), a command flag (already a tuple) and a
    checkpoint's stored recipe (a JSON list, or "" from runs before the tuple) give the same value."""
    assert load_recipe("base", ["train.views=front,side"]).train.views == ("front", "side")
    recipe_file = tmp_path / "views.toml"
    recipe_file.write_text('extends = "base"\n[train]\nviews = ["side", "front"]\n')
    assert load_recipe(recipe_file).train.views == ("side", "front")
    assert load_recipe("base", settings={"train.views": ("above",)}).train.views == ("above",)
    assert load_recipe("base").train.views == ()
    stored = Recipe(train=load_recipe("base", ["train.views=a,b"]).train).to_dict()
    assert Recipe.from_dict(stored).train.views == ("a", "b")
    assert Recipe.from_dict({"train": {"views": ""}}).train.views == ()
    with pytest.raises(UserError, match="camera names"):
        load_recipe("base", ["train.views=[1, 2]"])


@pytest.mark.slow  # builds a wheel (about 9 s)
def test_an_installed_package_finds_its_recipes(tmp_path):
    """A wheel (what `pip install .` installs) carries every recipe, and the package loads them from
    its own folder, not from a checkout."""
    import subprocess
    import sys
    import zipfile

    repo = RECIPE_DIR.parents[1]
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp_path, repo],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("mvd_pipeline-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        shipped = {n for n in z.namelist() if n.endswith(".toml")}
        z.extractall(site)
    on_disk = {str(p.relative_to(repo)) for p in RECIPE_DIR.rglob("*.toml")}
    assert shipped == on_disk and "mvd_pipeline/recipes/table1/profiles/paper.toml" in shipped
    check = (
        "import mvd_pipeline, mvd_pipeline.config as c; from mvd_pipeline.stages.reproduce.cells import load_cells;"
        "print(mvd_pipeline.__file__); print(c.load_recipe('learn_small').train.batch_size, len(load_cells('smoke')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", check], cwd=tmp_path, env={"PYTHONPATH": str(site)}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    where, loaded = out.stdout.splitlines()
    assert where.startswith(str(site)) and loaded == "8 22"
