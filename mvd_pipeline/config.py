"""Recipes: typed dataclass configs filled from TOML files in `mvd_pipeline/recipes/` and CLI overrides.

A recipe file holds every hyperparameter in sections that mirror the dataclasses:

    extends = "base"            # optional: start from another recipe, then apply this file
    method = "mvdreamingv2"
    [train]        -> TrainConfig
    [finetune]     -> FinetuneConfig
    [agent]        -> AgentConfig's own fields (bf16, compile)
    [world_model]  -> WorldModelConfig
    [behavior]     -> BehaviorConfig

`--recipe NAME` finds `recipes/NAME.toml`; `--set section.key=value` (repeatable) overrides any value
after the files. An unknown section or key is a one-line error naming it.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from mvd_pipeline.errors import UserError
from mvd_pipeline.models.config import AgentConfig
from mvd_pipeline.views import parse_views

# Package data (pyproject's package-data), so an installed, non-editable package finds them too.
# setuptools installs packages unzipped, so the resource is a real folder.
RECIPE_DIR = Path(str(importlib.resources.files("mvd_pipeline") / "recipes"))
# Keys a recipe may carry for other readers: `extends` (the loader), `[reproduce]` (the Table 1
# orchestrator: task, seeds, collection budget). The training stages ignore them.
PASSIVE_SECTIONS = ("extends", "reproduce")


@dataclass
class TrainConfig:
    """Offline world-model (and actor-critic) training from a dataset."""

    steps: int = 100_000  # gradient updates
    batch_size: int = 16  # DreamerV2 DMC: 16 sequences of 50
    seq_len: int = 50
    train_behavior: bool = True  # also learn the actor-critic in imagination while pretraining
    # Contrastive methods, `mvd pretrain` only: the first this-many of `steps` train only the encoder, by an
    # InfoNCE between the views' embeddings (WorldModel.encoder_warmup_loss), so the RSSM starts from an
    # encoder that already tells frames apart (issue 25). 0: off, as the paper; on reacher it left the state's NCE
    # at chance 300 updates longer and read no more of the arm at 1,000 (docs/results.md).
    encoder_warmup: int = 0
    log_every: int = 100
    eval_every: int = 5_000  # held-out metrics and the Fig. 8 picture
    checkpoint_every: int = 5_000
    checkpoint_minutes: float = 10.0  # also a checkpoint after this much wall-clock since the last (pretrain and
    # finetune), so a kill -9 loses at most this much work whatever the step rate; 0 = by steps only
    keep_checkpoints: int = 3
    holdout_fraction: float = 0.1  # episodes kept out of training for the evaluation metrics
    probe_episodes: int = 8  # linear state probe at eval_every: fit on <= N train, score on <= N held-out; 0 = off
    prefetch: int = 2
    seed: int = 0
    max_minutes: float = 0.0  # > 0: also stop (with held-out metrics and a checkpoint) after this wall-clock time
    device: str = "auto"  # auto | cpu | cuda
    views: tuple[str, ...] = ()  # the dataset's cameras to train on, in this order; () = all of them


@dataclass
class FinetuneConfig:
    """Online training: act in the environment, append episodes, learn in imagination."""

    env_steps: int = 500_000  # budget in environment steps after action repeat (the paper's curves)
    prefill_episodes: int = 5  # random episodes first when starting from scratch
    train_every: int = 5  # environment steps between training phases (DreamerV2 DMC: train_every 5)
    updates_per_train: int = 1
    # At least this share of each batch from the episodes this run collects (0: uniform over the whole
    # dataset, as DreamerV2's replay). Offline-to-online: a model pretrained on the dataset is wrong
    # where the new actor goes, and uniform replay shows it those episodes rarely while they are few.
    online_fraction: float = 0.0
    exploration_noise: float = 0.0  # Gaussian noise on the sampled action (the actor samples already)
    eval_every: int = 10_000  # environment steps between evaluation episodes
    eval_episodes: int = 5
    checkpoint_every: int = 10_000  # environment steps between checkpoints (taken at episode ends)
    max_minutes: float = 0.0  # > 0: also stop at the first episode end after this wall-clock time
    episode_steps: int = 0  # 0 = the task's own episode length


@dataclass
class Recipe:
    method: str = "mvdreamingv2"
    train: TrainConfig = field(default_factory=TrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Recipe:
        recipe = cls()
        _apply(recipe, _sections_of(data), source="config")
        return recipe


def _section_targets(recipe: Recipe) -> dict[str, object]:
    return {
        "train": recipe.train,
        "finetune": recipe.finetune,
        "agent": recipe.agent,
        "world_model": recipe.agent.world_model,
        "behavior": recipe.agent.behavior,
    }


def _sections_of(data: dict) -> dict:
    """Accept both a recipe file's layout and `Recipe.to_dict()` (agent nests its parts)."""
    data = dict(data)
    agent = dict(data.get("agent", {}))
    for part in ("world_model", "behavior"):
        if isinstance(agent.get(part), dict):
            data[part] = {**agent.pop(part), **data.get(part, {})}
    data["agent"] = agent
    return data


def _coerce(value, annotation, where: str):
    if annotation == tuple[str, ...]:  # train.views: a TOML list, or "a,b" from --set
        return parse_views(value)
    kind = {"int": int, "float": float, "bool": bool, "str": str}.get(str(annotation), annotation)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind in (int, float, bool, str) and not (
        isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    ):
        raise UserError(f"recipe value {where} = {value!r} should be of type {kind.__name__}")
    return value


# Values another input owns: a recipe or --set that names them would be silently overwritten.
OWNED_KEYS = {
    "world_model.latent": "the method (--method, or the recipe's top-level method = ...)",
    "world_model.objective": "the method (--method, or the recipe's top-level method = ...)",
    "world_model.view_fusion": "the method (--method, or the recipe's top-level method = ...)",
    "agent.device": "--device (train.device)",
}


def _apply(recipe: Recipe, data: dict, source: str) -> None:
    """Fill `recipe` from a recipe file's (or --set's) sections; source "config" is a stored
    `Recipe.to_dict()`, which also holds the owned values and may set them."""
    targets = _section_targets(recipe)
    for key, value in data.items():
        if key in PASSIVE_SECTIONS:
            continue
        if key == "method":
            recipe.method = _coerce(value, str, "method")
            continue
        if key not in targets or not isinstance(value, dict):
            raise UserError(f"unknown recipe section {key!r} in {source}; known: method, {', '.join(targets)}")
        target = targets[key]
        fields = {f.name: f for f in dataclasses.fields(target) if f.name not in ("world_model", "behavior")}
        hints = typing.get_type_hints(type(target))
        for name, item in value.items():
            if name not in fields:
                raise UserError(
                    f"unknown recipe key {key}.{name} in {source}; known keys in [{key}]: {', '.join(fields)}"
                )
            if f"{key}.{name}" in OWNED_KEYS and source != "config":
                raise UserError(
                    f"recipe key {key}.{name} in {source} is set by {OWNED_KEYS[f'{key}.{name}']}; "
                    f"remove it from {source}"
                )
            setattr(target, name, _coerce(item, hints[name], f"{key}.{name}"))


def find_recipe(name: str | Path) -> Path:
    path = Path(name)
    candidates = [path, RECIPE_DIR / path, RECIPE_DIR / f"{name}.toml"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    known = ", ".join(sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))) if RECIPE_DIR.is_dir() else "none"
    raise UserError(f"no recipe {str(name)!r}; known recipes in {RECIPE_DIR}: {known}")


def _read_recipe_file(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[Path, dict]]:
    if path in seen:
        raise UserError(f"recipe {path} extends itself (through {' -> '.join(map(str, seen))})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"recipe {path} is not valid TOML: {e}") from None
    chain = []
    if "extends" in data:
        chain = _read_recipe_file(find_recipe(data["extends"]), seen + (path,))
    return chain + [(path, data)]


def parse_override(text: str) -> tuple[str, str, object]:
    """`section.key=value` (value as a TOML literal, else a string) -> (section, key, value)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise UserError(f"override {text!r} is not of the form section.key=value (e.g. world_model.deter=512)")
    dotted, raw = text.split("=", 1)
    section, key = dotted.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


def load_recipe(
    name: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    base: Recipe | None = None,
    settings: dict[str, object] | None = None,
) -> Recipe:
    """Defaults (or a copy of `base`), then the recipe file chain (base first), then `section.key=value`
    overrides, then `settings` ({"section.key": value}, already typed: a command's dedicated flags)."""
    recipe = Recipe() if base is None else Recipe.from_dict(base.to_dict())
    if name is not None:
        for path, data in _read_recipe_file(find_recipe(name)):
            _apply(recipe, data, source=str(path))
    for text in overrides:
        section, key, value = parse_override(text)
        data = {"method": value} if (section, key) == ("recipe", "method") else {section: {key: value}}
        _apply(recipe, data, source="--set")
    for dotted, value in (settings or {}).items():
        section, key = dotted.split(".", 1)
        _apply(recipe, {section: {key: value}}, source=f"--{key.replace('_', '-')}")
    return recipe


# What a resumed run may change without --override: its budget and where it runs, not how it learns.
RESUME_FREE_KEYS = ("train.steps", "train.max_minutes", "train.device", "finetune.env_steps", "finetune.max_minutes")


def flat_recipe(recipe: Recipe) -> dict[str, object]:
    """{"method": ..., "section.key": value} over every section (agent's parts as their own sections)."""
    values: dict[str, object] = {"method": recipe.method}
    for section, target in _section_targets(recipe).items():
        for f in dataclasses.fields(target):
            if f.name not in ("world_model", "behavior"):
                values[f"{section}.{f.name}"] = getattr(target, f.name)
    return values


def resume_recipe(stored: dict, requested: Recipe | None, override: bool, run: Path) -> Recipe:
    """The recipe a resumed run goes on with: the one it was started with (`stored`, from its checkpoint).
    `requested` is the command's own (None when it names no recipe, --set or setting flag); it may change
    the budget and the device (RESUME_FREE_KEYS); any other difference is refused unless `override`."""
    started = Recipe.from_dict(stored)
    if requested is None:
        return started
    before, after = flat_recipe(started), flat_recipe(requested)
    changed = [k for k in before if before[k] != after[k] and k not in RESUME_FREE_KEYS and k not in OWNED_KEYS]
    if changed and not override:
        key = changed[0]
        more = (
            f" (and {len(changed) - 1} more: {', '.join(changed[1:4])}{', ...' if len(changed) > 4 else ''})"
            if len(changed) > 1
            else ""
        )
        raise UserError(
            f"cannot resume {run} with other settings: it was started with {key} = {before[key]!r}, "
            f"this command gives {after[key]!r}{more}; drop the --recipe/--set values that differ "
            "(a resumed run uses its own recipe), or pass --override to apply them"
        )
    return requested
