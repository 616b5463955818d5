"""`mvd push` / `mvd pull`: share datasets on the Hugging Face Hub through lerobot's own API.

Everything up to the network call is ours and tested offline (the checks, the dataset card); the
network calls are lerobot's `push_to_hub` and its download path. Offline, without a token, or
without a network, each command ends in one line naming the cause, never a traceback.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from huggingface_hub import constants

from mvd_pipeline.atomic import write_json_atomic
from mvd_pipeline.data.features import views_of
from mvd_pipeline.data.location import dataset_path, is_repo_id, local_dataset, local_dataset_at
from mvd_pipeline.data.metadata import check_metadata, is_lerobot_dataset, read_info, sidecar, spool_dir
from mvd_pipeline.data.writer import spooled_files
from mvd_pipeline.errors import UserError

PROVENANCE = "meta/mvd_provenance.json"  # our collection log inside the dataset (lerobot ignores it)
PAPER = "Kinose et al., Multi-View Dreaming: Multi-View World Model with Contrastive Learning (2022)"


def read_provenance(path: Path) -> list[dict]:
    file = path / PROVENANCE
    return json.loads(file.read_text()) if file.is_file() else []


def append_provenance(path: Path, entry: dict) -> None:
    """Add one collection run to the dataset's log (atomic rewrite of a small JSON file)."""
    write_json_atomic(path / PROVENANCE, read_provenance(path) + [entry])


def dataset_card_text(path: Path) -> str:
    """The description part of the dataset card: task, views, size and how it was collected."""
    info = read_info(path)
    tasks = _task_strings(path)
    views = views_of(info["features"])
    shape = info["features"][f"observation.images.{views[0]}"]["shape"] if views else None
    lines = [
        "Multi-view episodes recorded with mvd-pipeline, a LeRobot-native pipeline for Multi-View Dreaming.",
        "",
        f"- **Task:** {'; '.join(tasks) if tasks else 'unknown'}",
        f"- **Views:** {', '.join(views)} ({shape[0]}x{shape[1]} RGB)" if shape else "- **Views:** none",
        f"- **Episodes:** {info['total_episodes']}, **frames:** {info['total_frames']}, **fps:** {info['fps']}",
        f"- **Robot:** {info.get('robot_type')}",
        "- **Row convention:** observation at t, action taken at t, `next.reward`/`next.done` after it; "
        "`next.truncated` marks time-limit ends (bootstrap through them).",
    ]
    runs = read_provenance(path)
    if runs:
        lines += ["", "### How it was collected", ""]
        for run in runs:
            lines.append(
                f"- `{run.get('command', 'mvd collect')}`: {run.get('episodes_added', '?')} episodes, "
                f"policy `{run.get('policy', '?')}`{_noise_text(run)}, seed {run.get('seed', '?')}, "
                f"mvd-pipeline {run.get('version', '?')}"
            )
    return "\n".join(lines)


def _noise_text(run: dict) -> str:
    return f" with action noise {run['noise']:g}" if run.get("noise") else ""


def _task_strings(path: Path) -> list[str]:
    import pandas as pd  # lazy: pandas costs ~0.8-1 s beyond torch (measured); only the dataset card needs it

    tasks_file = path / "meta" / "tasks.parquet"
    if not tasks_file.is_file():
        return []
    return [str(t) for t in pd.read_parquet(tasks_file).index]


def require_online(action: str) -> None:
    if constants.HF_HUB_OFFLINE:
        raise UserError(
            f"cannot {action}: the Hub is offline (HF_HUB_OFFLINE=1); unset HF_HUB_OFFLINE "
            "on a machine with network access"
        )


def network_error(action: str, error: Exception) -> UserError:
    cause = str(error).splitlines()[0] if str(error) else type(error).__name__
    return UserError(
        f"cannot {action}: {type(error).__name__}: {cause}; check the network, the repo id "
        "and your token (`hf auth login`)"
    )


def push_dataset(root: Path | str, repo_id: str, private: bool = False) -> str:
    """Upload a local dataset with lerobot's `push_to_hub` and a card that says what it holds."""
    path = local_dataset(root, repo_id)
    if spooled_files(spool_dir(path)) or sidecar(path, "txn").exists():
        raise UserError(
            f"{path} has unfinished writes from an interrupted run; run the same `mvd collect` "
            "again (it finishes them) before pushing"
        )
    check_metadata(path)  # before any network: a damaged file is named here, not deep in lerobot
    require_online(f"push {repo_id}")
    # lazy: huggingface_hub's API ~0.5-1 s (measured), lerobot's dataset ~5 s beyond torch; tests patch get_token
    from huggingface_hub import get_token

    if not get_token():
        raise UserError(f"cannot push {repo_id}: no Hugging Face token; run `hf auth login` or set HF_TOKEN")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=path)
    info = read_info(path)
    tags = ["mvd-pipeline", "multi-view"] + [f"view:{v}" for v in views_of(info["features"])]
    try:
        dataset.push_to_hub(
            tags=tags,
            private=private,
            dataset_description=dataset_card_text(path),
            paper=PAPER,
            allow_patterns=["meta/**", "data/**", "videos/**"],
        )
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001 - every Hub failure becomes one line
        raise network_error(f"push {repo_id}", e) from e
    return f"https://huggingface.co/datasets/{repo_id}"


def pull_dataset(repo_id: str, root: Path | str = "datasets") -> Path:
    """Download a Hub dataset into `ROOT/USER/NAME` (into a temp folder first, then renamed)."""
    path = dataset_path(root, repo_id)
    if is_lerobot_dataset(path):
        return path  # already here: reading it needs no network
    if path.exists():
        raise UserError(f"{path} exists but is not a LeRobot dataset; remove it or choose another --root")
    require_online(f"pull {repo_id}")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # lazy: as push_dataset's

    staging = sidecar(path, "pull")
    try:
        staging.parent.mkdir(parents=True, exist_ok=True)
        LeRobotDataset(repo_id, root=staging)  # lerobot's own download of meta, data and videos
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001
        raise network_error(f"pull {repo_id}", e) from e
    os.replace(staging, path)
    return path


def open_dataset(spec: str | Path, root: str | Path = "datasets") -> Path:
    """A LeRobot dataset folder from a local path or a Hub repo id `USER/NAME` (pretrain, probe).

    A path that holds `meta/info.json` is used as it is; otherwise `spec` is taken as a repo id and
    the dataset is `ROOT/USER/NAME`, pulled from the Hub into it when not present (offline this is
    the one-line error of `mvd pull`).
    """
    path = Path(spec).expanduser()
    found = local_dataset_at(path, None) or (local_dataset_at(Path(root), spec) if isinstance(spec, str) else None)
    if found is not None:
        return found
    if path.exists():
        raise UserError(
            f"{path} is not a LeRobot dataset (no meta/info.json); pass a dataset folder or a Hub repo id USER/NAME"
        )
    if not is_repo_id(spec):
        raise UserError(
            f"dataset {str(spec)!r} not found: it is neither a folder nor a Hub repo id USER/NAME; check the path"
        )
    return pull_dataset(spec, root)
