"""SIGTERM ends a run the way Ctrl-C does.

Schedulers and supervisors (SLURM preemption, Kubernetes, `docker stop`, systemd) stop a process with
SIGTERM, then SIGKILL after a grace period. Every stage already turns Ctrl-C (KeyboardInterrupt) into a
clean stop: the open episode is finished or dropped, a checkpoint is written, the dataset writer is
drained. `stop_on_sigterm` makes SIGTERM take that same path; the exit status then says which signal
it was (130 for SIGINT, 143 for SIGTERM, the shell's 128 + signal number).

The helper processes (the dataset writer, finetune's actor) share the rest: how they leave stops and
cores to their parent, die with it, and hand it their messages and errors.
"""

from __future__ import annotations

import ctypes
import os
import queue
import signal
import sys
import threading

_terminated = False


def _raise_once(signum, frame) -> None:
    global _terminated
    if _terminated:
        return  # already stopping: let the checkpoint or the dataset commit finish
    _terminated = True
    raise KeyboardInterrupt


def stop_on_sigterm() -> None:
    """From now on, the first SIGTERM raises KeyboardInterrupt in the main thread; later ones are ignored."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_once)


def interrupted_exit_code() -> int:
    """The exit status of a run that was stopped: 143 after SIGTERM, else 130 (Ctrl-C)."""
    return 128 + signal.SIGTERM if _terminated else 130


def leave_stops_to_parent() -> None:
    """For a helper process whose parent stops it (the dataset writer): a Ctrl-C or a SIGTERM sent to
    the whole process group is the parent's to handle, and the parent then drains this process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


HELPER_NICENESS = 19


def leave_cores_to_parent() -> None:
    """For a helper process that runs beside the learner (the dataset writer, the actor): the lowest
    CPU priority, so it runs on what the learner leaves idle. Measured on 2 cores: an actor at normal
    priority beside a learn_small update made the update 2.3x slower; at niceness 19 the update kept
    its time and the actor still made 49 steps a second. Without such a helper's output the parent
    waits, and the helper then has the cores to itself."""
    try:
        os.nice(HELPER_NICENESS - os.nice(0))
    except OSError:
        pass


def die_with_parent(signum: int) -> None:
    """Ask Linux to send `signum` to this process when its parent dies (kill -9 included), so no helper
    is left running on its own. Elsewhere a no-op."""
    if not sys.platform.startswith("linux"):
        return
    try:
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def receive_from_helper(
    process, outbox, died: str, error: type[Exception] = RuntimeError, timeout: float | None = None
):
    """The next message a helper process put in `outbox`. Its ("error", text) raises `error(text)`; a
    helper that died raises RuntimeError(`died`); with a `timeout`, None when nothing came in time."""
    while True:
        try:
            message = outbox.get(timeout=1.0 if timeout is None else timeout)
        except queue.Empty:
            if not process.is_alive():
                raise RuntimeError(died) from None
            if timeout is not None:
                return None
            continue
        if message[0] == "error":
            process.join(timeout=10)
            raise error(message[1])
        return message
