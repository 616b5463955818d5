"""Where a dataset lives, resolved in one place: LeRobot's home layout `ROOT/USER/NAME`, a folder
given as it is, or a Hub repo id pulled into the layout."""

from __future__ import annotations

import re
from pathlib import Path

from mvd_pipeline.data.writer import is_lerobot_dataset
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


def _local(folder: Path, repo_id: str | None) -> Path | None:
    """`folder` itself if it is a dataset, else `folder/USER/NAME` if that is one."""
    if is_lerobot_dataset(folder):
        return folder
    if repo_id and is_lerobot_dataset(folder / repo_id):
        return folder / repo_id
    return None


def local_dataset(root: Path | str, repo_id: str | None = None) -> Path:
    """An existing dataset folder given either itself or a datasets root plus `USER/NAME` (push)."""
    found = _local(Path(root), repo_id)
    if found is None:
        where = Path(root) / repo_id if repo_id else Path(root)
        raise UserError(
            f"{where} is not a LeRobot dataset (no meta/info.json); pass the dataset folder "
            "or the datasets root with --repo-id USER/NAME"
        )
    return found


def open_dataset(spec: str | Path, root: str | Path = "datasets") -> Path:
    """A LeRobot dataset folder from a local path or a Hub repo id `USER/NAME` (pretrain, probe).

    A path that holds `meta/info.json` is used as it is; otherwise `spec` is taken as a repo id and
    the dataset is `ROOT/USER/NAME`, pulled from the Hub into it when not present (offline this is
    the one-line error of `mvd pull`).
    """
    path = Path(spec).expanduser()
    found = _local(path, None) or (_local(Path(root), spec) if isinstance(spec, str) else None)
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
    from mvd_pipeline.data.hub import pull_dataset

    return pull_dataset(spec, root)
