"""`python -m mvd_pipeline.reproduce.launch PARENT_PID ARGS...`: exec `python -m mvd_pipeline.cli ARGS`
after asking Linux to send it SIGINT when the orchestrator dies (kill -9 included), so no stage is
left running on its own and the next `reproduce` never races an orphan for a run folder. SIGINT,
not SIGKILL: pretrain then writes a checkpoint before it exits. Elsewhere it just execs."""

from __future__ import annotations

import os
import signal
import sys


def main() -> None:
    parent, args = int(sys.argv[1]), sys.argv[2:]
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGINT), 0, 0, 0)
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent:  # the orchestrator died before the prctl took effect
            sys.exit(130)
    os.execv(sys.executable, [sys.executable, "-m", "mvd_pipeline.cli", *args])


if __name__ == "__main__":
    main()
