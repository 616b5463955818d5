"""One checkpoint folder on disk, read as it is: its format tag, `state.json` and safetensors files, and
the listing of a run's checkpoints. Nothing here resolves a Hub model id: `runs.checkpoint` does that
through `runs.hub.resolve_run`, and `runs.hub` reads what it fetched with this module, so the two
depend on it and neither on the other's functions (checkpoint -> hub -> checkpoint_folder)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file

from mvd_pipeline.errors import UserError

FORMAT = "mvd-checkpoint/1"
PREFIX = "step-"


@dataclass
class Checkpoint:
    path: Path
    state: dict  # state.json
    model: dict[str, torch.Tensor]
    training: dict[str, torch.Tensor]

    @property
    def step(self) -> int:
        return int(self.state["step"])

    @property
    def agent_description(self) -> dict:
        return self.state["agent"]


def list_checkpoints(run_dir: Path) -> list[Path]:
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(
        p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and (p / "state.json").is_file()
    )


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def find_checkpoint(path: Path) -> Path | None:
    """`path` if it is a checkpoint folder, else a run folder's newest checkpoint (None before its first)."""
    return path if (path / "state.json").is_file() else latest_checkpoint(path)


def local_checkpoint(path: Path | str) -> Path:
    """A local checkpoint folder, run folder (its newest checkpoint) or model repository folder -> the
    checkpoint folder; a UserError when it holds none."""
    path = Path(path).expanduser()
    newest = find_checkpoint(path)
    if newest is None:
        raise UserError(
            f"{path} is not an mvd checkpoint or run (no checkpoints/step-*/state.json); "
            "pass a run folder written by `mvd pretrain` or `mvd finetune`, or a Hub model USER/NAME[@revision]"
        )
    return newest


def read_state(path: Path) -> dict:
    """A checkpoint folder's state.json, checked to be an mvd checkpoint's."""
    try:
        state = json.loads((path / "state.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}/state.json is unreadable ({e}); it is not an mvd checkpoint") from None
    if state.get("format") != FORMAT:
        raise UserError(f"{path} is not an mvd checkpoint (format {state.get('format')!r}, expected {FORMAT!r})")
    return state


def read_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint in the checkpoint folder `path` (state.json and the safetensors files)."""
    state = read_state(path)
    try:
        model = load_file(path / "model.safetensors")
        # A model pushed without its optimiser state (`mvd push`) has none: state.json says so ("optimizers": {}).
        has_training = (path / "training.safetensors").exists() or state.get("optimizers") != {}
        training = load_file(path / "training.safetensors") if has_training else {}
    except Exception as e:  # noqa: BLE001 - a corrupt file is bad input, one line
        raise UserError(f"checkpoint {path} is corrupt ({type(e).__name__}: {e}); use an older one") from None
    return Checkpoint(path=path, state=state, model=model, training=training)


def load_local_checkpoint(path: Path | str) -> Checkpoint:
    """`read_checkpoint(local_checkpoint(path))`: a local folder's checkpoint, no Hub id resolved."""
    return read_checkpoint(local_checkpoint(path))
