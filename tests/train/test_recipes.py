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
