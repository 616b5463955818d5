"""One writer per folder: an advisory `flock` that the kernel releases when its holder exits (kill -9 too)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import IO

from mvd_pipeline.errors import UserError


def hold_exclusive(lock_path: Path, busy: str, fix: str) -> IO:
    """Take the lock at `lock_path` without waiting; returns its open file (closing it releases the lock).
    If another process holds it: UserError "`busy` (pid N); `fix`"."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    handle = open(lock_path, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip()
        handle.close()
        raise UserError(busy + (f" (pid {holder})" if holder.isdigit() else "") + f"; {fix}") from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    return handle
