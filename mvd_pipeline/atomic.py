"""Write a file so that a reader (or a kill -9) sees the old content or the new, never half of it:
write a temp file beside it, then rename it over the target (atomic on one filesystem)."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from mvd_pipeline.errors import UserError


@contextlib.contextmanager
def replacing(path: Path):
    """Yields a temp path beside `path` (same suffix, so writers that go by it still work); renamed over
    `path` when the block ends without an error, removed when it raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    with replacing(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())  # the data is on disk before the rename makes it the file
    return Path(path)


def write_text_atomic(path: Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: Path, data) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def check_writable(path: Path, fix: str) -> None:
    """A UserError unless `path` can be created (its nearest existing folder is writable): checked
    before the work that would end in writing it, so bad input costs nothing. `fix`: what to do."""
    path = Path(path)
    parent = next(p for p in [path.parent, *path.parent.parents] if p.exists())
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"cannot write {path}: {parent} is not writable; {fix}")


def save_figure_atomic(fig, path: Path, dpi: int = 110) -> Path:
    """A matplotlib figure as a PNG (or whatever `path`'s suffix says); the figure is closed."""
    import matplotlib.pyplot as plt  # lazy: ~0.8-1.3 s (measured); this base module is imported by the CLI

    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    return Path(path)
