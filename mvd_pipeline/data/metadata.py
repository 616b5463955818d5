"""A dataset's metadata as readers see it: where its sidecar folders are, whether a folder is a LeRobot
dataset, and its meta files read and checked (a damaged one is a one-line error naming the file and the
fix). The read side of `data/writer.py`, which every stage and the probe use without writing."""

from __future__ import annotations

import json
from pathlib import Path

from mvd_pipeline.errors import UserError


def sidecar(path: Path, kind: str) -> Path:
    return path.parent / f".{path.name}.mvd-{kind}"


def spool_dir(path: Path) -> Path:
    return sidecar(path, "spool")


def is_lerobot_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def _damaged(file: Path, reason: str) -> UserError:
    dataset = file.parent.parent if file.parent.name == "meta" else file.parents[3]
    return UserError(
        f"dataset metadata file {file} is damaged ({reason}), so lerobot cannot open {dataset}; "
        "restore the file (from a copy, or pull the dataset again with `mvd pull`), or use another "
        "--repo-id / dataset"
    )


def _read_json_object(file: Path) -> dict:
    try:
        data = json.loads(file.read_text())
    except UnicodeDecodeError as e:
        raise _damaged(file, f"not text: {e.reason}") from None
    except json.JSONDecodeError as e:
        raise _damaged(file, f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    if not isinstance(data, dict):
        raise _damaged(file, f"a JSON {type(data).__name__}, not an object")
    return data


def read_info(path: Path) -> dict:
    """meta/info.json of the dataset at `path`; a damaged file is a one-line UserError."""
    file = path / "meta" / "info.json"
    info = _read_json_object(file)
    for key, kind in (("features", dict), ("fps", (int, float)), ("total_episodes", int)):
        if not isinstance(info.get(key), kind) or isinstance(info.get(key), bool):
            raise _damaged(file, f"no valid {key!r} entry")
    return info


def committed_info(path: Path) -> dict:
    """info.json as last committed: during a half-written session (a writer was killed), the snapshot that
    the next writer restores, since lerobot rewrites info.json in place."""
    saved = sidecar(path, "txn") / "meta__info.json"
    return (
        _read_json_object(saved)
        if (sidecar(path, "txn") / "files.json").is_file() and saved.is_file()
        else read_info(path)
    )


def check_metadata(path: Path) -> None:
    """Every metadata file lerobot reads when it opens the dataset at `path` (info.json, stats.json,
    tasks.parquet, episodes/*/*.parquet) parses; else one UserError naming the file and the fix. A dataset
    with a half-written session is left to the writer, whose recovery restores these files first."""
    # lazy: pyarrow costs ~0.4 s (measured) and this light module is imported where no parquet is read
    import pyarrow as pa
    import pyarrow.parquet as pq

    if (sidecar(path, "txn") / "files.json").is_file():
        return
    read_info(path)
    stats = path / "meta" / "stats.json"
    if stats.is_file():
        _read_json_object(stats)
    for file in [path / "meta" / "tasks.parquet", *sorted((path / "meta" / "episodes").glob("*/*.parquet"))]:
        if file.is_file():
            try:
                pq.read_metadata(file)
            except (OSError, pa.ArrowException) as e:
                first = str(e).splitlines()[0][:160] if str(e) else type(e).__name__
                raise _damaged(file, f"not a readable parquet file: {first}") from None
