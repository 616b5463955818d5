"""`python -m mvd_pipeline.stages.reproduce.launch PARENT_PID ARGS...`: exec `python -m mvd_pipeline.cli ARGS`
after asking Linux to send it SIGINT when the orchestrator dies (kill -9 included), so no stage is
left running on its own and the next `reproduce` never races an orphan for a run folder. SIGINT,
not SIGKILL: pretrain then writes a checkpoint before it exits. Elsewhere it just execs."""

from __future__ import annotations

import os
import signal
import sys

from mvd_pipeline.signals import die_with_parent


def main() -> None:
    parent, args = int(sys.argv[1]), sys.argv[2:]
    if sys.platform.startswith("linux"):
        die_with_parent(signal.SIGINT)
        if os.getppid() != parent:  # the orchestrator died before the prctl took effect
            sys.exit(130)
    os.execv(sys.executable, [sys.executable, "-m", "mvd_pipeline.cli", *args])


if __name__ == "__main__":
    main()
