"""Table 1 as data: its rows, columns and the paper's numbers; the cell recipes and the profiles.

A *cell* is one (task, method) pair of Table 1, named TASK_METHOD: every row of `ROWS` times every
method of the method table that the task's cameras allow (a multi-view method needs two), so Lift
(single-view) has the four baselines only. A cell has no file of its own: it is recipes/table1/base.toml
with its method and task. A *profile* is one layer `recipes/table1/profiles/PROFILE.toml` applied on
top of every cell (it may `extends` a size recipe such as `smoke`; its chain is merged into the one
layer). Besides the stage sections ([train], [finetune], [agent], [world_model], [behavior], `method`)
the chain may set a `[reproduce]` section, read only by the orchestrator:

    [reproduce]
    task = "pendulum_dual"   # the environment (the cell's)
    seeds = 3                # runs per cell, train.seed = 0 .. seeds-1
    collect_episodes = 5     # random prefill episodes collected per run
    episode_steps = 0        # agent steps per episode in every stage (0 = the task's own)
    eval_episodes = 10       # final evaluation episodes per run

`resolve_cell` merges base -> table1/base -> the cell's method and task -> profile, splits off
[reproduce], checks the rest through `mvd_pipeline.config.load_recipe` (unknown keys are one-line
errors) and returns the stage recipe as flat TOML text, which each run writes to RUN/recipe.toml
and hands to every stage.
"""

from __future__ import annotations

import copy
import fnmatch
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from mvd_pipeline.config import RECIPE_DIR, Recipe, _read_recipe_file, flat_recipe, load_recipe
from mvd_pipeline.envs import get_task_spec
from mvd_pipeline.errors import UserError
from mvd_pipeline.models.methods import METHODS as METHOD_TABLE
from mvd_pipeline.models.methods import get_method, min_views

TABLE_DIR = RECIPE_DIR / "table1"
TABLE_BASE = TABLE_DIR / "base.toml"  # what every cell shares: the paper profile's protocol
PROFILE_DIR = TABLE_DIR / "profiles"

# Table 1's columns in the paper's order, with the labels it prints: the method table's.
METHODS = tuple(METHOD_TABLE)
METHOD_LABELS = {name: m.label for name, m in METHOD_TABLE.items()}
# The runs Fig. 8 is drawn from: the multi-view methods, the default one (the recipe's) first.
MULTI_VIEW_METHODS = tuple(
    sorted((n for n, m in METHOD_TABLE.items() if m.multi_view), key=lambda n: n != Recipe().method)
)

# Table 1's rows (task -> the paper's row label), in the paper's order.
ROWS = {
    "reacher_blind": "Reacher (multi-view)",
    "pendulum_dual": "Pendulum (multi-view)",
    "lift_single": "Lift (single-view)",
    "lift": "Lift (multi-view)",
}

# The paper's Table 1 (Kinose et al. 2022), copied digit for digit: (mean, std) as printed; None = "---".
PAPER = {
    "reacher_blind": {
        "mvdreaming": ("588.6", "356.0"),
        "mvdreamingv2": ("936.1", "95.9"),
        "dreamer": ("685.0", "410.7"),
        "dreamerv2": ("42.2", "73.3"),
        "dreaming": ("841.3", "316.7"),
        "dreamingv2": ("860.9", "285.6"),
    },
    "pendulum_dual": {
        "mvdreaming": ("812.2", "130.4"),
        "mvdreamingv2": ("256.5", "304.5"),
        "dreamer": ("801.2", "110.4"),
        "dreamerv2": ("10.8", "24.5"),
        "dreaming": ("831.6", "126.4"),
        "dreamingv2": ("410.4", "413.99"),
    },
    "lift_single": {
        "mvdreaming": None,
        "mvdreamingv2": None,
        "dreamer": ("133.5", "64.28"),
        "dreamerv2": ("132.6", "62.4"),
        "dreaming": ("150.5", "78.5"),
        "dreamingv2": ("330.9", "113.6"),
    },
    "lift": {
        "mvdreaming": ("110.1", "44.6"),
        "mvdreamingv2": ("345.0", "133.6"),
        "dreamer": ("102.9", "82.8"),
        "dreamerv2": ("120.8", "51.58"),
        "dreaming": ("177.0", "80.9"),
        "dreamingv2": ("254.7", "104.2"),
    },
}

# Table 1's cells, name -> (task, method), in the table's order: a method the task's cameras allow.
CELLS = {
    f"{task}_{method}": (task, method)
    for task in ROWS
    for method in METHODS
    if len(get_task_spec(task).default_views) >= min_views(method)
}

REPRODUCE_DEFAULTS = {"task": "", "seeds": 3, "collect_episodes": 5, "episode_steps": 0, "eval_episodes": 10}
_REPRODUCE_TYPES = {"task": str, "seeds": int, "collect_episodes": int, "episode_steps": int, "eval_episodes": int}


@dataclass(frozen=True)
class Cell:
    """One resolved cell under one profile: what to run, and the stage recipe to run it with."""

    name: str  # file stem, e.g. pendulum_dual_dreamer
    task: str
    method: str
    seeds: int
    collect_episodes: int
    episode_steps: int
    eval_episodes: int
    pretrain_steps: int
    env_steps: int
    recipe_toml: str = field(repr=False)  # flat stage recipe (no extends, no [reproduce])
    digest: str = ""  # hash of the values the recipe files state: a changed one makes finished runs stale

    @property
    def row(self) -> str:
        return ROWS.get(self.task, self.task)


def profiles() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def cell_names() -> list[str]:
    return sorted(CELLS)


def table_order(name: str, task: str, method: str) -> tuple:
    row = list(ROWS).index(task) if task in ROWS else len(ROWS)
    col = METHODS.index(method) if method in METHODS else len(METHODS)
    return (row, task, col, method, name)


def _merge(into: dict, data: dict) -> None:
    for key, value in data.items():
        if key == "extends":
            continue
        if isinstance(value, dict):
            into.setdefault(key, {})
            if not isinstance(into[key], dict):
                raise UserError(f"recipe key {key!r} is a section in one file and a value in another")
            into[key].update(value)
        else:
            into[key] = value


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    raise UserError(f"recipe value {value!r} is not a number, bool or string; the table recipes hold scalars only")


def dump_toml(data: dict, header: str = "") -> str:
    """Flat TOML: top-level scalars, then one table per section of scalars (all a recipe holds)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, values in data.items():
        if isinstance(values, dict):
            lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def _profile_path(profile: str) -> Path:
    path = PROFILE_DIR / f"{profile}.toml"
    if not path.is_file():
        raise UserError(f"no profile {profile!r}; known profiles in {PROFILE_DIR}: {', '.join(profiles()) or 'none'}")
    return path


def _profile_layer(path: Path) -> dict:
    """The profile as one layer of sections: its own, over those of the recipes it `extends` (e.g. the
    sizes of recipes/smoke.toml, written there once). A cell's method and task stay the cell's."""
    try:
        chain = _read_recipe_file(path)
    except UserError as e:
        raise UserError(f"profile {path}: {e}") from None
    if "method" in chain[-1][1]:
        raise UserError(f"profile {path} sets method; the method is the cell's (the name TASK_METHOD)")
    layer: dict = {}
    for _, data in chain:
        _merge(layer, {k: copy.deepcopy(v) for k, v in data.items() if k not in ("extends", "method")})
    return layer


def resolve_cell(name: str, profile: str) -> Cell:
    if name not in CELLS:
        raise UserError(f"no Table 1 cell {name!r}; known cells: {', '.join(cell_names())}")
    task, method = CELLS[name]
    path = TABLE_BASE
    merged: dict = {}
    for _, data in _read_recipe_file(path):
        _merge(merged, copy.deepcopy(data))
    _merge(merged, {"method": method, "reproduce": {"task": task}})
    _merge(merged, _profile_layer(_profile_path(profile)))

    repro = {**REPRODUCE_DEFAULTS, **merged.pop("reproduce", {})}
    for key, value in repro.items():
        kind = _REPRODUCE_TYPES.get(key)
        if kind is None:
            raise UserError(f"unknown key reproduce.{key} in the chain of {path}; known: {', '.join(_REPRODUCE_TYPES)}")
        if not isinstance(value, kind) or isinstance(value, bool):
            raise UserError(f"reproduce.{key} = {value!r} in the chain of {path} should be of type {kind.__name__}")
    if repro["task"] != task:
        raise UserError(f"reproduce.task is set in the chain of {path} or profile {profile}; the task is the cell's")
    for key in ("seeds", "collect_episodes", "eval_episodes"):
        if repro[key] < 1:
            raise UserError(f"reproduce.{key} must be at least 1 (cell {name}, profile {profile})")
    if repro["episode_steps"] < 0:
        raise UserError(f"reproduce.episode_steps must be >= 0 (cell {name}, profile {profile})")

    text = dump_toml(
        merged,
        header=f"Table 1 cell {name}, profile {profile}: the stage recipe, resolved from\n"
        f"recipes/table1/base.toml (and what it extends) + method {method}, task {task} + profiles/{profile}.toml.",
    )
    recipe = _check_stage_recipe(text, name, profile)
    # The values that differ from the code's defaults: a new config field does not make finished runs
    # stale, nor does moving a value between the files and the defaults; a changed value does.
    effective, defaults = flat_recipe(recipe), flat_recipe(Recipe())
    stated = {k: v for k, v in effective.items() if v != defaults[k]}
    digest = hashlib.sha256(json.dumps({"recipe": stated, "reproduce": repro}, sort_keys=True).encode()).hexdigest()[
        :16
    ]
    return Cell(
        name=name,
        task=repro["task"],
        method=recipe.method,
        seeds=repro["seeds"],
        collect_episodes=repro["collect_episodes"],
        episode_steps=repro["episode_steps"],
        eval_episodes=repro["eval_episodes"],
        pretrain_steps=recipe.train.steps,
        env_steps=recipe.finetune.env_steps,
        recipe_toml=text,
        digest=digest,
    )


def _check_stage_recipe(text: str, name: str, profile: str):
    """Load the flat recipe exactly as the stages will (via a temporary file)."""
    fd, tmp = tempfile.mkstemp(suffix=".toml", prefix=f"{name}-{profile}-")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        recipe = load_recipe(tmp)
    finally:
        os.unlink(tmp)
    get_method(recipe.method)
    return recipe


def select_cells(patterns: list[str] | None) -> list[str]:
    """Cell names matching any of the patterns (names or shell globs; commas or spaces separate too)."""
    names = cell_names()
    if not patterns:
        return names
    wanted = [p for item in patterns for p in item.replace(",", " ").split()]
    chosen = []
    for pattern in wanted:
        hits = [n for n in names if fnmatch.fnmatchcase(n, pattern)]
        if not hits:
            raise UserError(f"--cells {pattern!r} matches no cell; cells: {', '.join(names)}")
        chosen += [h for h in hits if h not in chosen]
    return chosen


def load_cells(profile: str, patterns: list[str] | None = None) -> list[Cell]:
    _profile_path(profile)
    cells = [resolve_cell(n, profile) for n in select_cells(patterns)]
    return sorted(cells, key=lambda c: table_order(c.name, c.task, c.method))
