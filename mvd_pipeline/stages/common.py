"""What the stages share: the device, checkpoint timing, the finite-loss guard, the progress line,
and the dataset schema an environment's episodes are written with (collect and finetune)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch

from mvd_pipeline.data.features import dataset_features
from mvd_pipeline.data.metadata import committed_info, is_lerobot_dataset
from mvd_pipeline.data.writer import DatasetSpec
from mvd_pipeline.envs import get_task_spec
from mvd_pipeline.errors import UserError


class NonFiniteLoss(UserError):
    pass


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("--device cuda was asked for but no CUDA device is available; use --device cpu or auto")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise UserError(f"unknown device {name!r}; use auto, cpu or cuda")
    return torch.device(name)


def precision_note(agent) -> str:
    """What the start line says when agent.bf16 is asked for on a device that would only emulate it."""
    if agent.config.bf16 and not agent.bf16:
        return f"; agent.bf16 asked for, but this {agent.device.type} has no native bf16, so fp32 (faster here)"
    return ""


def checkpoint_due(minutes: float, since: float) -> bool:
    """True when `minutes` > 0 of wall-clock have passed since `since` (a time.perf_counter())."""
    return minutes > 0 and time.perf_counter() - since >= 60 * minutes


def check_finite(metrics: dict[str, float], step: int, last_checkpoint: Path | None) -> None:
    for name, value in metrics.items():
        if not math.isfinite(value):
            kept = (
                f"the last good checkpoint is {last_checkpoint}" if last_checkpoint else "no checkpoint was written yet"
            )
            raise NonFiniteLoss(
                f"loss term {name} became {value} at step {step}; the run stopped and {kept} "
                "(try a lower world_model.lr or --set agent.bf16=false)"
            )


def progress_info(metrics: dict[str, float]) -> dict[str, float]:
    keys = ("model_loss", "nce_accuracy", "image_loss", "kl", "reward_loss", "actor_loss", "critic_loss")
    return {k: metrics[k] for k in keys if k in metrics}


def dataset_spec_for_env(task_name: str, env, path: Path, repo_id: str, video: bool = True) -> DatasetSpec:
    """The dataset schema an env's episodes are written with (collect and finetune share it)."""
    task = get_task_spec(task_name)
    fps = task.fps(env.action_repeat)
    if abs(fps - round(fps)) > 1e-6:
        raise UserError(
            f"action repeat {env.action_repeat} gives {fps:.3f} fps; LeRobot needs an "
            "integer fps, choose another --action-repeat"
        )
    # Per-dimension state names ("arm_angles.0", ...); an existing dataset keeps the ones it has.
    names = (
        committed_info(path)["features"].get("observation.state", {}).get("names")
        if is_lerobot_dataset(path)
        else task.state_names(env.state_dim)
    )
    features = dataset_features(
        env.views,
        env.size,
        env.state_dim,
        task.action_dim,
        video,
        state_names=names if isinstance(names, list) and len(names) == env.state_dim else None,
    )
    return DatasetSpec(
        path=path,
        repo_id=repo_id,
        features=features,
        fps=int(round(fps)),
        task=f"{task_name}: {task.description}",
        robot_type=task.robot_type,
        use_videos=video,
    )
