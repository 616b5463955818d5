"""Trained runs on the Hugging Face Hub: `mvd push RUN` writes a model repository, and every command
that takes a run also takes `USER/NAME[@revision]` (`resolve_run`).

A model repository is one checkpoint folder that `load_checkpoint` reads as it is, plus a config and
a card (docs/design.md, "Model repositories"):
  model.safetensors      the agent's weights
  state.json             the checkpoint's description (method, sizes, views, recipe, counters), without
                         the optimiser state unless `--with-optimizer`, and without machine paths
  training.safetensors   only with `--with-optimizer`: optimiser moments and the torch RNG
  config.json            what the model is (method, views, image size, action size, full recipe)
  README.md              the model card: the run's own measured tables, never an invented number
  curves.png             the run's learning curves, when `mvd plot RUN` drew them
The network calls are huggingface_hub's own (`HfApi.create_repo`/`upload_folder`, `snapshot_download`,
whose cache serves a model offline); everything up to them is ours and tested offline.
This module reads checkpoint folders with `runs.checkpoint_folder` (never `runs.checkpoint`, which
imports `resolve_run` from here).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
from pathlib import Path

import torch
from huggingface_hub import constants
from safetensors import safe_open

from mvd_pipeline import __version__
from mvd_pipeline.atomic import check_writable
from mvd_pipeline.data.hub import PAPER, network_error, push_dataset, require_online
from mvd_pipeline.data.location import is_repo_id, local_dataset_at, repo_id_of
from mvd_pipeline.errors import UserError
from mvd_pipeline.models import agent_config_from_dict, build_agent
from mvd_pipeline.models.methods import METHODS
from mvd_pipeline.runs.checkpoint_folder import FORMAT, Checkpoint, list_checkpoints, load_local_checkpoint

MODEL_FORMAT = "mvd-model/1"  # config.json's tag: what tells an mvd model repository from any other
LICENSE = "apache-2.0"  # mvd-pipeline's own
WEIGHTS, STATE, TRAINING, CONFIG, CARD, CURVES = (
    "model.safetensors",
    "state.json",
    "training.safetensors",
    "config.json",
    "README.md",
    "curves.png",
)
MODEL_FILES = [CONFIG, STATE, WEIGHTS, TRAINING, CARD, CURVES]  # all a model repository may hold
_COMMIT = re.compile(r"^[0-9a-f]{40}$")


# ---- which folder is what ---------------------------------------------------------------------------------


def is_run_folder(path: Path | str) -> bool:
    """A run folder (`checkpoints/`) or one checkpoint folder (`state.json`), not a dataset."""
    path = Path(path)
    return not (path / "meta" / "info.json").is_file() and ((path / "checkpoints").is_dir() or (path / STATE).is_file())


def parse_model_spec(spec: str) -> tuple[str, str | None] | None:
    """`USER/NAME[@revision]` -> (repo id, revision or None); None when `spec` is not of that form."""
    if not isinstance(spec, str):
        return None
    repo_id, at, revision = spec.partition("@")
    if not is_repo_id(repo_id) or (at and not revision.strip()):
        return None
    return repo_id, (revision if at else None)


# ---- USER/NAME[@revision] -> a local folder ---------------------------------------------------------------


def resolve_run(spec: str | Path) -> Path:
    """The one resolver of every command that takes a run: a local folder (a run, a checkpoint or a model
    repository folder) wins when it exists; otherwise `USER/NAME[@revision]` is a Hub model, fetched
    through huggingface_hub's cache (offline, a cached model loads as it is) and verified to be an mvd
    model whose weights fit its description, before anything else starts. Each failure is one line."""
    local = Path(spec).expanduser()
    if local.exists():
        return local
    parsed = parse_model_spec(str(spec))
    if parsed is None:
        raise UserError(
            f"{spec} is not an mvd checkpoint or run (no such folder), nor a Hub model id USER/NAME[@revision]; "
            "pass a run folder written by `mvd pretrain` or `mvd finetune`, or a model pushed with `mvd push`"
        )
    repo_id, revision = parsed
    first = _download(spec, repo_id, revision, [CONFIG])  # a repository that is no mvd model costs one file
    read_model_config(first, spec)
    commit = first.name if _COMMIT.match(first.name) else revision  # the rest from the very same commit
    folder = _download(spec, repo_id, commit, MODEL_FILES)
    verify_model_folder(folder, spec)
    return folder


def _download(spec: str, repo_id: str, revision: str | None, patterns: list[str]) -> Path:
    # lazy: huggingface_hub's download API and httpx add ~0.5-1.5 s to this module's import (measured), paid by
    # every command that loads a checkpoint; and tests patch `huggingface_hub.snapshot_download`
    import httpx
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import (
        GatedRepoError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    name = repo_id + (f"@{revision}" if revision else "")
    try:
        return Path(
            snapshot_download(
                repo_id,
                revision=revision,
                repo_type="model",
                allow_patterns=patterns,
                local_files_only=bool(constants.HF_HUB_OFFLINE),
                library_name="mvd-pipeline",
                library_version=__version__,
            )
        )
    except RevisionNotFoundError:
        raise UserError(
            f"the Hub model {repo_id} has no revision {revision!r}; name a branch, tag or commit it has "
            "(or drop @revision for its main branch)"
        ) from None
    except GatedRepoError:
        raise UserError(
            f"the Hub model {repo_id} is gated; request access on its page and log in (`hf auth login`)"
        ) from None
    except RepositoryNotFoundError:
        raise UserError(
            f"{str(spec)!r} is no local folder, and the Hub has no model repository {repo_id} (or it is "
            "private: log in with `hf auth login`); check the path or the repo id"
        ) from None
    except (LocalEntryNotFoundError, OfflineModeIsEnabled) as e:
        if constants.HF_HUB_OFFLINE:
            raise UserError(
                f"{str(spec)!r} is no local folder, and the Hub model {name} is not in the local Hugging Face "
                "cache while the Hub is offline (HF_HUB_OFFLINE=1); check the path, or fetch the model once "
                "with network access (unset HF_HUB_OFFLINE)"
            ) from None
        raise UserError(
            f"cannot fetch the Hub model {name}: the Hub cannot be reached and the model is not in the local "
            f"cache ({type(e).__name__}); check the network and try again"
        ) from None
    except (HfHubHTTPError, httpx.HTTPError, OSError) as e:
        raise network_error(f"fetch the Hub model {name}", e) from None


def read_model_config(folder: Path, spec: str) -> dict:
    """A model repository's config.json, checked to be an mvd model's."""
    try:
        config = json.loads((Path(folder) / CONFIG).read_text())
    except FileNotFoundError:
        config = None
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{spec}: its {CONFIG} is unreadable ({type(e).__name__}); it is not an mvd model") from None
    if not isinstance(config, dict) or config.get("format") != MODEL_FORMAT:
        found = "no config.json" if config is None else f"config.json format {config.get('format')!r}"
        raise UserError(
            f"{spec} is not an mvd model ({found}, expected {MODEL_FORMAT!r}); pass a model pushed with "
            "`mvd push RUN`, or a run folder"
        )
    return config


def verify_model_folder(folder: Path, spec: str) -> None:
    """Before any simulator starts: the config, the checkpoint's description and the weights' shapes agree,
    and the method is one of ours. The task is checked by each command against the model's cameras."""
    folder = Path(folder)
    config = read_model_config(folder, spec)
    checkpoint = load_local_checkpoint(folder)  # state.json's format, the safetensors files
    agent, views = checkpoint.agent_description, list(checkpoint.state["dataset"]["views"])
    stated = {k: config.get(k) for k in ("method", "views", "image_size", "action_dim")}
    actual = {"method": agent["method"], "views": views}
    actual |= {"image_size": agent["image_size"], "action_dim": agent["action_dim"]}
    differ = [f"{k} {stated[k]!r} (state.json: {actual[k]!r})" for k in stated if stated[k] != actual[k]]
    if differ:
        raise UserError(f"{spec}: its config.json and state.json disagree ({'; '.join(differ)}); push the run again")
    if agent["method"] not in METHODS:
        raise UserError(
            f"{spec} is a {agent['method']!r} model, which this mvd-pipeline does not know (known: "
            f"{', '.join(METHODS)}); update mvd-pipeline"
        )
    config_cpu = dataclasses.replace(agent_config_from_dict(agent["config"]), device="cpu", compile=False)
    with torch.random.fork_rng(devices=[]):  # building draws initial weights: the caller's RNG stays as it was
        model = build_agent(agent["method"], agent["num_views"], agent["action_dim"], agent["image_size"], config_cpu)
    wanted = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    with safe_open(str(folder / WEIGHTS), framework="pt") as f:
        stored = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    if stored != wanted:
        bad = sorted(set(stored) ^ set(wanted)) or sorted(k for k in wanted if stored[k] != wanted[k])
        raise UserError(
            f"{spec}: its weights do not fit the model its config describes (first: {bad[0]}); it is damaged "
            "or was not written by `mvd push`; push the run again"
        )


def results_dir(spec: str | Path, checkpoint: Path) -> Path:
    """Where `mvd eval`/`mvd probe` write by default: a run folder's own; a local model repository folder's
    own; for a Hub model `runs/hub/USER/NAME[@revision]` here, never inside the Hugging Face cache."""
    local = Path(spec).expanduser()
    if local.exists():
        if (local / "checkpoints").is_dir():
            return local
        checkpoint = Path(checkpoint)
        return checkpoint.parents[1] if checkpoint.parent.name == "checkpoints" else checkpoint
    repo_id, revision = parse_model_spec(str(spec))
    return Path("runs") / "hub" / (repo_id + (f"@{revision.replace('/', '--')}" if revision else ""))


# ---- mvd push RUN -----------------------------------------------------------------------------------------


def _choose_checkpoint(run: Path, which: str | None) -> tuple[Path, Path]:
    """(run folder, checkpoint folder): the run's newest, `--checkpoint step-N` (or N), or `run` itself when
    it is a checkpoint folder."""
    if (run / STATE).is_file():
        if which is not None:
            raise UserError(f"{run} is one checkpoint already; drop --checkpoint, or pass its run folder")
        return (run.parents[1] if run.parent.name == "checkpoints" else run), run
    found = list_checkpoints(run)
    if not found:
        raise UserError(
            f"{run} holds no checkpoint yet (no checkpoints/step-*/state.json); push it after its first checkpoint"
        )
    if which is None:
        return run, found[-1]
    text = which.removeprefix("step-")
    if not text.isdigit():
        raise UserError(f"--checkpoint {which!r} is not a step; use step-N or N, e.g. --checkpoint {found[-1].name}")
    chosen = [c for c in found if int(c.name.removeprefix("step-")) == int(text)]
    if not chosen:
        have = ", ".join(c.name for c in found)
        raise UserError(f"{run} has no checkpoint at step {int(text)}; it has {have}")
    return run, chosen[0]


def _newest(folder: Path, pattern: str) -> Path | None:
    files = [p for p in folder.glob(pattern) if p.is_file() and not p.name.startswith(".")]
    return max(files, key=lambda p: (p.stat().st_mtime, p.name)) if files else None


def _read_json(path: Path | None) -> dict | None:
    if path is None:
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def model_state(state: dict, with_optimizer: bool) -> dict:
    """The checkpoint's state.json as pushed: the optimiser state only when asked, and no machine path
    (the dataset is named by its repo id)."""
    state = json.loads(json.dumps(state))
    if not with_optimizer:
        state["optimizers"] = {}
    dataset = state.get("dataset") or {}
    if "path" in dataset:
        dataset["repo_id"] = dataset.get("repo_id") or repo_id_of(Path(dataset.pop("path")))
    return state


def model_config(state: dict, checkpoint_name: str, with_optimizer: bool) -> dict:
    agent, dataset = state["agent"], state.get("dataset") or {}
    return {
        "format": MODEL_FORMAT,
        "library_name": "mvd-pipeline",
        "mvd_pipeline_version": __version__,
        "checkpoint_format": state.get("format", FORMAT),
        "checkpoint": checkpoint_name,
        "method": agent["method"],
        "views": list(dataset.get("views", [])),
        "num_views": agent["num_views"],
        "image_size": agent["image_size"],
        "action_dim": agent["action_dim"],
        "kind": state.get("kind"),
        "task": state.get("task"),
        "step": state.get("step"),
        "counters": state.get("counters"),
        "env": state.get("env"),
        "dataset": {k: dataset.get(k) for k in ("repo_id", "revision", "episodes", "frames", "fps") if k in dataset},
        "optimizer_state": with_optimizer,
        "recipe": state.get("recipe"),
        "agent_config": agent.get("config"),
    }


def _fmt(value, digits: int) -> str:
    return "n/a" if not isinstance(value, (int, float)) or value != value else f"{value:.{digits}f}"


def _eval_section(run: Path, step: int) -> list[str]:
    file = _newest(run / "eval", "*.json")
    summary = _read_json(file)
    lines = ["## Evaluation (`mvd eval`)", ""]
    if not summary or not summary.get("results"):
        return lines + ["Not measured: the run has no `mvd eval` summary (`RUN/eval/*.json`).", ""]
    results = summary["results"]
    first = results[0]
    lines.append(
        f"From `eval/{file.name}`: task `{summary.get('task')}`, the deterministic actor of step {first.get('step')}, "
        f"{first.get('episodes', len(first.get('returns', [])))} episodes on `mvd eval`'s evaluation seeds; "
        "the reference policies played the same seeds."
    )
    if first.get("step") != step:
        lines.append(f"(Measured at step {first.get('step')}; this repository holds step {step}.)")
    lines += ["", "| policy | cameras | return (mean +- std) | episodes | state probe R^2 (mean) |"]
    lines += ["|---|---|---|---|---|"]
    for r in results:
        r2 = (r.get("probe_r2") or {}).get("mean")
        lines.append(
            f"| {r.get('method')} | {', '.join(r.get('present', []))} | {_fmt(r.get('mean'), 1)} +- "
            f"{_fmt(r.get('std'), 1)} | {r.get('episodes', len(r.get('returns', [])))} | {_fmt(r2, 3)} |"
        )
    for name, b in (summary.get("baselines") or {}).items():
        lines.append(
            f"| {name} | {', '.join(first.get('views', []))} | {_fmt(b.get('mean'), 1)} +- {_fmt(b.get('std'), 1)} "
            f"| {len(b.get('returns', []))} | |"
        )
    return lines + [""]


def _probe_section(run: Path, step: int) -> list[str]:
    file = _newest(run / "probe", "*.json")
    summary = _read_json(file)
    lines = ["## Linear probe of the true state (`mvd probe`)", ""]
    if not summary or not summary.get("subsets"):
        return lines + ["Not measured: the run has no `mvd probe` summary (`RUN/probe/*.json`).", ""]
    groups = [g["name"] for g in summary.get("groups", [])]
    split = summary.get("split") or {}
    lines.append(
        f"From `probe/{file.name}`: R^2 per state group of a ridge regression from the model's features to the "
        f"simulator's state, dataset `{Path(str(summary.get('dataset', '?'))).name}`, step {summary.get('step')}; "
        f"{split.get('source', 'split not recorded')}."
    )
    if summary.get("step") != step:
        lines.append(f"(Measured at step {summary.get('step')}; this repository holds step {step}.)")
    lines += ["", "| cameras | " + " | ".join(groups + ["mean"]) + " |", "|---" * (len(groups) + 2) + "|"]
    for row in summary["subsets"]:
        values = [(row.get("r2") or {}).get(g) for g in groups] + [row.get("mean")]
        lines.append(f"| {row.get('subset')} | " + " | ".join(_fmt(v, 3) for v in values) + " |")
    return lines + [""]


def model_card_text(run: Path, state: dict, repo_id: str, license: str, has_curves: bool, with_optimizer: bool) -> str:
    """The model card: YAML front matter, then what the model is, how it was trained, the run's own eval
    and probe tables ("not measured" where the run has none), its curves, the commands, how to use it."""
    agent, dataset = state["agent"], state.get("dataset") or {}
    method = agent["method"]
    row = METHODS.get(method)
    views = list(dataset.get("views", []))
    counters = state.get("counters") or {}
    step = int(state["step"])
    data_id = dataset.get("repo_id")
    task = state.get("task")
    tags = ["mvd-pipeline", "reinforcement-learning", "world-model", "multi-view", method]
    tags += [f"view:{v}" for v in views] + ([f"task:{task}"] if task else [])
    from huggingface_hub import ModelCardData  # lazy: as _download's (the card's part of it, ~0.25 s)

    metadata = ModelCardData(
        library_name="mvd-pipeline",
        license=license,
        tags=tags,
        datasets=[data_id] if data_id and not data_id.startswith("local/") else None,  # local/: never on the Hub
        pipeline_tag="reinforcement-learning",
    )
    front = ["---", metadata.to_yaml(), "---", ""]
    kind = state.get("kind")
    if kind == "finetune":
        trained = (
            f"finetuned online in `{task}`: {counters.get('updates', step)} updates, "
            f"{counters.get('env_steps', 'n/a')} environment steps, {counters.get('episodes', 'n/a')} episodes"
        )
    else:
        trained = (
            f"pretrained offline: {step} updates, no environment steps (on {dataset.get('episodes', '?')} "
            f"recorded episodes, {dataset.get('frames', '?')} frames)"
        )
    lines = front + [
        f"# {repo_id}",
        "",
        f"A world model and actor-critic of the method `{method}`, trained with mvd-pipeline {__version__} (a "
        "LeRobot-native pipeline for Multi-View Dreaming) and loaded by it; it is not a LeRobot policy.",
        "",
        f"- **Method:** `{method}`"
        + (
            f" ({row.summary}; latent {row.latent}, objective {row.objective}, "
            f"views {'PoE-fused' if row.multi_view else 'stacked'})"
            if row
            else ""
        ),
        f"- **Paper:** {PAPER}",
        f"- **Cameras:** {', '.join(views)}; **image size:** {agent['image_size']}x{agent['image_size']} RGB; "
        f"**action size:** {agent['action_dim']}",
        f"- **Training dataset:** `{data_id or 'not recorded'}`, revision "
        f"{dataset.get('revision') or 'not recorded (trained from a local folder)'}",
        f"- **Training:** {trained}; checkpoint `step-{step:09d}`",
        "- **Optimiser state:** " + ("included (`training.safetensors`)" if with_optimizer else "not included"),
        "",
    ]
    lines += _eval_section(run, step) + _probe_section(run, step)
    lines += ["## Learning curves", ""]
    lines += (
        [f"![learning curves]({CURVES})", ""]
        if has_curves
        else ["Not drawn: the run has no `curves.png` (`mvd plot RUN`).", ""]
    )
    commands = state.get("commands") or []
    lines += ["## How it was made", ""]
    lines += ["```", *commands, "```", ""] if commands else ["The commands were not recorded with this run.", ""]
    measured = _read_json(_newest(run / "eval", "*.json")) or {}
    example = task or measured.get("task") or "TASK"
    lines += [
        "## Use",
        "",
        "```bash",
        f"mvd eval {repo_id} --task {example} --episodes 10",
        f"mvd probe {repo_id} --dataset {data_id or 'USER/DATASET'}",
        f"mvd finetune --from {repo_id} --task {example} --dataset datasets/USER/NAME --out runs/NAME-ft",
        f"mvd collect {example} --policy {repo_id} --episodes 10 --repo-id USER/NAME",
        "```",
        "",
        f"`{repo_id}@REVISION` names a branch, tag or commit. The files: `{WEIGHTS}` (safetensors), `{STATE}` "
        f"(the checkpoint's description), `{CONFIG}`"
        + (f", `{TRAINING}`" if with_optimizer else "")
        + "; nothing is unpickled.",
        "",
        "## License",
        "",
        f"The weights: {license}. The training data keeps its own license.",
        "",
    ]
    return "\n".join(lines)


def build_model_folder(
    run: Path, ckpt: Checkpoint, target: Path, repo_id: str, with_optimizer: bool, license: str
) -> list[str]:
    """Write the model repository's files into the empty folder `target`; returns their names."""
    state = model_state(ckpt.state, with_optimizer)
    shutil.copyfile(ckpt.path / WEIGHTS, target / WEIGHTS)
    if with_optimizer:
        shutil.copyfile(ckpt.path / TRAINING, target / TRAINING)
    (target / STATE).write_text(json.dumps(state, indent=1))
    (target / CONFIG).write_text(json.dumps(model_config(state, ckpt.path.name, with_optimizer), indent=2) + "\n")
    curves = run / CURVES
    if curves.is_file():
        shutil.copyfile(curves, target / CURVES)
    (target / CARD).write_text(model_card_text(run, state, repo_id, license, curves.is_file(), with_optimizer))
    return sorted(p.name for p in target.iterdir())


def push_model(
    run: Path | str,
    repo_id: str,
    checkpoint: str | None = None,
    private: bool = False,
    dry_run: Path | None = None,
    with_optimizer: bool = False,
    license: str = LICENSE,
) -> str:
    """`mvd push RUN`: one checkpoint as a model repository, uploaded with huggingface_hub's `upload_folder`
    in one commit that also removes any file an earlier push left; `dry_run`: write that exact folder
    there instead and upload nothing. Every check comes before anything is written or sent."""
    run = Path(run)
    if not is_repo_id(repo_id):
        raise UserError(f"--repo-id {repo_id!r} is not of the form USER/NAME (letters, digits, '.', '_', '-')")
    run_dir, chosen = _choose_checkpoint(run, checkpoint)
    ckpt = load_local_checkpoint(chosen)  # a damaged checkpoint: one line, nothing written
    if with_optimizer and not (chosen / TRAINING).is_file():
        raise UserError(f"{chosen} has no optimiser state ({TRAINING}); drop --with-optimizer")
    if dry_run is not None:
        return _write_dry_run(run_dir, ckpt, Path(dry_run), repo_id, with_optimizer, license)
    require_online(f"push {repo_id}")
    from huggingface_hub import HfApi, get_token  # lazy: as _download's; tests patch both

    token = get_token()
    if not token:
        raise UserError(f"cannot push {repo_id}: no Hugging Face token; run `hf auth login` or set HF_TOKEN")
    with tempfile.TemporaryDirectory(prefix="mvd-push-") as staging:
        build_model_folder(run_dir, ckpt, Path(staging), repo_id, with_optimizer, license)
        api = HfApi(token=token, library_name="mvd-pipeline", library_version=__version__)
        try:
            api.create_repo(repo_id=repo_id, repo_type="model", private=private, exist_ok=True)
            api.upload_folder(
                repo_id=repo_id,
                repo_type="model",
                folder_path=staging,
                commit_message=f"mvd push {run_dir.name} ({chosen.name})",
                delete_patterns="*",  # the repository holds this push's files only (.gitattributes stays)
            )
        except UserError:
            raise
        except Exception as e:  # noqa: BLE001 - every Hub failure becomes one line
            raise network_error(f"push {repo_id}", e) from e
    return f"https://huggingface.co/{repo_id}"


def _write_dry_run(run: Path, ckpt: Checkpoint, target: Path, repo_id: str, with_optimizer: bool, license: str) -> str:
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise UserError(f"--dry-run {target} exists and is not an empty folder; name a new folder")
    check_writable(target, "pass another --dry-run folder")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.mvd-push-", dir=target.parent))
    umask = os.umask(0)
    os.umask(umask)
    staging.chmod(0o777 & ~umask)  # a folder like any other, not mkdtemp's private one
    try:
        files = build_model_folder(run, ckpt, staging, repo_id, with_optimizer, license)
        if target.exists():
            target.rmdir()
        os.replace(staging, target)  # the whole folder appears at once
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return f"{target}: {', '.join(files)} (the folder `mvd push` would upload to {repo_id}; nothing uploaded)"


def push(
    root: Path | str,
    repo_id: str,
    private: bool = False,
    checkpoint: str | None = None,
    dry_run: Path | None = None,
    with_optimizer: bool = False,
    license: str | None = None,
) -> str:
    """`mvd push`: a run folder becomes a model repository (`push_model`), a dataset a dataset repository
    (`data.hub.push_dataset`, unchanged); anything else is one line."""
    root = Path(root)
    if is_run_folder(root):
        return push_model(root, repo_id, checkpoint, private, dry_run, with_optimizer, license or LICENSE)
    if local_dataset_at(root, repo_id if is_repo_id(repo_id) else None) is None:
        raise UserError(
            f"{root} is neither an mvd run (checkpoints/step-*/state.json) nor a LeRobot dataset (meta/info.json); "
            "pass a run folder, a dataset folder, or the datasets root with --repo-id USER/NAME"
        )
    given = {"--checkpoint": checkpoint, "--dry-run": dry_run, "--with-optimizer": with_optimizer or None}
    given["--license"] = license
    for option, value in given.items():
        if value is not None:
            raise UserError(f"{option} applies to a run folder; {root} is a dataset: drop {option}")
    return push_dataset(root, repo_id, private=private)
