"""Checkpoints: safetensors for every tensor, JSON for everything else; never a pickle.

Layout of one checkpoint (`RUN/checkpoints/step-000001000/`):
  model.safetensors      the agent's state dict (world model + actor-critic)
  training.safetensors   optimiser moments and step counts, the torch RNG state
  state.json             format tag, step counters, the agent's description (method, sizes, views),
                         the recipe, the dataset id, optimiser hyperparameters, the sampler RNG
A checkpoint is written into a temp folder and renamed into place, so a kill never leaves a
half-written one; the newest `keep` are kept. Reading one folder as it is lives in `runs/checkpoint_folder.py`
(re-exported here); what is added here is that a run may also be a Hub model `USER/NAME[@revision]`
(`runs.hub.resolve_run`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import save_file

from mvd_pipeline.envs import get_task_spec
from mvd_pipeline.errors import UserError
from mvd_pipeline.locks import hold_exclusive
from mvd_pipeline.models import agent_config_from_dict, build_agent
from mvd_pipeline.runs.checkpoint_folder import (  # re-exported: the names every caller imports from here
    FORMAT,
    PREFIX,
    Checkpoint,
    find_checkpoint,
    latest_checkpoint,
    list_checkpoints,
    local_checkpoint,
    read_checkpoint,
    read_state,
)
from mvd_pipeline.runs.hub import resolve_run
from mvd_pipeline.views import check_views


def _split_optimizer(name: str, state: dict, tensors: dict[str, torch.Tensor]) -> dict:
    """Optimiser state dict -> tensors (into `tensors`) + a JSON-able remainder."""
    meta = {"param_groups": state["param_groups"], "state": {}}
    for pid, slots in state["state"].items():
        meta["state"][str(pid)] = {}
        for slot, value in slots.items():
            if torch.is_tensor(value):
                tensors[f"{name}/{pid}/{slot}"] = value.detach().cpu().contiguous()
                meta["state"][str(pid)][slot] = {"tensor": f"{name}/{pid}/{slot}"}
            else:
                meta["state"][str(pid)][slot] = {"value": value}
    return meta


def _join_optimizer(meta: dict, tensors: dict[str, torch.Tensor]) -> dict:
    state = {}
    for pid, slots in meta["state"].items():
        state[int(pid)] = {slot: (tensors[v["tensor"]] if "tensor" in v else v["value"]) for slot, v in slots.items()}
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(run_dir: Path, step: int, learner, extra: dict, keep: int = 3) -> Path:
    """Write `RUN/checkpoints/step-N/` atomically; prune all but the newest `keep`."""
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{PREFIX}{step:09d}"
    tmp = root / f".{final.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    model = {k: v.detach().cpu().contiguous() for k, v in learner.agent.state_dict().items()}
    training: dict[str, torch.Tensor] = {"rng/torch": torch.get_rng_state()}
    optimizers = {name: _split_optimizer(name, opt.state_dict(), training) for name, opt in learner.optimizers.items()}
    save_file(model, tmp / "model.safetensors")
    save_file(training, tmp / "training.safetensors")
    state = {"format": FORMAT, "step": step, "agent": learner.agent.describe(), "optimizers": optimizers, **extra}
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    if final.exists():  # the same step saved again (e.g. Ctrl-C right after a periodic save)
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old)
    return final


def resume_point(run_dir: Path, resume: bool) -> Path | None:
    """The checkpoint a run continues from: never overwrite a run unless --resume says so."""
    previous = latest_checkpoint(run_dir)
    if previous is not None and not resume:
        raise UserError(
            f"{run_dir} already holds a run (newest checkpoint {previous.name}); pass --resume to "
            "continue it or choose another --out"
        )
    return previous


@contextlib.contextmanager
def run_folder_lock(run_dir: Path):
    """Held for the whole of a pretrain or finetune run, so two processes never write one run folder.
    Under torchrun only rank 0 takes it (every rank of one run shares the folder)."""
    if os.environ.get("RANK", "0") != "0":
        yield
        return
    run_dir = Path(run_dir)  # the lock sits beside the folder (as a dataset's), so bad input creates no folder
    handle = hold_exclusive(
        run_dir.parent / f".{run_dir.name}.mvd-lock",
        f"run folder {run_dir} is in use by another mvd process",
        "wait for it to finish or choose another --out",
    )
    try:
        yield
    finally:
        handle.close()


def stored_recipe(run: Path | str, hub: bool = False) -> dict | None:
    """The recipe (`Recipe.to_dict()`) stored with a checkpoint, or with a run's newest one; None for a
    run before its first checkpoint. `hub`: `run` may also be a Hub model USER/NAME[@revision] (finetune
    --from; a resumed --out is always local)."""
    newest = find_checkpoint(resolve_run(run) if hub else Path(run))
    if newest is None:
        return None
    state = read_state(newest)  # the weights are not needed to read the recipe
    if "recipe" not in state:
        raise UserError(
            f"{newest} stores no recipe, so it cannot tell what the run was made with; "
            "start a new run with another --out (or finetune with --from-scratch)"
        )
    return state["recipe"]


def env_settings(checkpoint: Checkpoint, task: str) -> dict:
    """How to build `task`'s environment for this model: at the image size it was trained at, and with
    the action repeat of its data (a finetune run's own env, else the training dataset's fps)."""
    repeat = checkpoint.state.get("env", {}).get("action_repeat")
    fps = checkpoint.state.get("dataset", {}).get("fps")
    if repeat is None and fps:
        repeat = max(1, round(1.0 / (get_task_spec(task).sim_dt * fps)))
    return {"size": int(checkpoint.agent_description["image_size"]), "action_repeat": repeat}


def resolve_checkpoint(path: Path | str) -> Path:
    """A checkpoint folder, a run folder (its newest checkpoint), a model repository folder, or a Hub model
    `USER/NAME[@revision]` (`runs.hub.resolve_run`, the one resolver: a local folder wins when it exists)."""
    return local_checkpoint(resolve_run(path))


def load_checkpoint(path: Path | str) -> Checkpoint:
    return read_checkpoint(resolve_checkpoint(path))


def check_same_model(
    agent,
    checkpoint: Checkpoint,
    action: str,
    fix: str = "resume with the same --recipe, --set values and dataset views",
) -> None:
    """A UserError unless `agent` has the checkpoint's method, inputs and every tensor's shape; it names
    the world-model sizes that differ. `action`: what cannot be done ("resume runs/x"); `fix`: how."""
    theirs, mine = checkpoint.agent_description, agent.describe()
    keys = ("method", "num_views", "action_dim", "image_size")
    shapes = {k: tuple(v.shape) for k, v in agent.state_dict().items()}
    if any(theirs[k] != mine[k] for k in keys) or shapes != {k: tuple(v.shape) for k, v in checkpoint.model.items()}:
        stored, given = theirs["config"], mine["config"]
        differ = [
            f"{part}.{k} = {given[part][k]!r} (the checkpoint's {stored[part].get(k)!r})"
            for part in ("world_model", "behavior")
            for k in given[part]
            if stored[part].get(k) != given[part][k]
        ]
        what = "; ".join(differ[:3]) if differ else "other cameras, actions or image size"
        raise UserError(f"cannot {action}: the recipe gives another model than its checkpoint ({what}); {fix}")


def restore_learner(learner, checkpoint: Checkpoint) -> None:
    """Load weights, optimiser moments and the torch RNG into a learner built with the same shapes. The
    optimisers keep the learner's own settings (lr, eps, decay: a resume with --override applies them)."""
    learner.agent.load_state_dict(checkpoint.model)
    for name, opt in learner.optimizers.items():
        if name in checkpoint.state["optimizers"]:  # a checkpoint from before the decoder had its own starts it fresh
            settings = [{k: v for k, v in group.items() if k != "params"} for group in opt.param_groups]
            opt.load_state_dict(_join_optimizer(checkpoint.state["optimizers"][name], checkpoint.training))
            for group, own in zip(opt.param_groups, settings):
                group.update(own)
    if "rng/torch" in checkpoint.training:  # a model pushed without its optimiser state keeps the caller's RNG
        torch.set_rng_state(checkpoint.training["rng/torch"])


def agent_from_checkpoint(checkpoint: Checkpoint, device: str = "cpu"):
    """Rebuild the agent a checkpoint describes and load its weights."""
    description = checkpoint.agent_description
    config = dataclasses.replace(agent_config_from_dict(description["config"]), device=str(device))
    agent = build_agent(
        description["method"], description["num_views"], description["action_dim"], description["image_size"], config
    )
    try:
        agent.load_state_dict(checkpoint.model)
    except RuntimeError as e:  # weights that do not fit their description: a damaged or foreign checkpoint
        cause = str(e).splitlines()[1].strip() if len(str(e).splitlines()) > 1 else str(e)
        raise UserError(
            f"checkpoint {checkpoint.path}: its weights do not fit the model it describes ({cause})"
        ) from None
    return agent


def check_model_task(checkpoint: Checkpoint, task: str, fix: str = "use the task the model was trained for") -> None:
    """Before any simulator starts: the task has every camera of the model and its action size."""
    spec = get_task_spec(task)
    check_views(list(checkpoint.state["dataset"]["views"]), spec.views, f"task {task!r}", fix)
    if checkpoint.agent_description["action_dim"] != spec.action_dim:
        raise UserError(
            f"the model at {checkpoint.path} acts in {checkpoint.agent_description['action_dim']} dimensions, "
            f"task {task!r} in {spec.action_dim}: {fix}"
        )
