"""Where a dataset lives: LeRobot's home layout `ROOT/USER/NAME`, or a folder given as it is. Storage
only, no network: `hub.open_dataset` adds the Hub repo id pulled into the layout."""

from __future__ import annotations

import re
from pathlib import Path

from mvd_pipeline.data.metadata import is_lerobot_dataset
from mvd_pipeline.errors import UserError

REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")


def is_repo_id(text) -> bool:
    return isinstance(text, str) and REPO_ID.match(text) is not None


def dataset_path(root: Path | str, repo_id: str) -> Path:
    """LeRobot's home layout: the dataset `USER/NAME` lives at `ROOT/USER/NAME`."""
    if not is_repo_id(repo_id):
        raise UserError(f"repo id {repo_id!r} is not of the form USER/NAME (letters, digits, '.', '_', '-')")
    return Path(root) / repo_id


def repo_id_of(path: Path) -> str:
    """`ROOT/USER/NAME` -> `USER/NAME` (the inverse of `dataset_path`)."""
    return f"{path.parent.name}/{path.name}"


def local_dataset_at(folder: Path, repo_id: str | None) -> Path | None:
    """`folder` itself if it is a dataset, else `folder/USER/NAME` if that is one."""
    if is_lerobot_dataset(folder):
        return folder
    if repo_id and is_lerobot_dataset(folder / repo_id):
        return folder / repo_id
    return None


def local_dataset(root: Path | str, repo_id: str | None = None) -> Path:
    """An existing dataset folder given either itself or a datasets root plus `USER/NAME` (push)."""
    found = local_dataset_at(Path(root), repo_id)
    if found is None:
        where = Path(root) / repo_id if repo_id else Path(root)
        raise UserError(
            f"{where} is not a LeRobot dataset (no meta/info.json); pass the dataset folder "
            "or the datasets root with --repo-id USER/NAME"
        )
    return found
