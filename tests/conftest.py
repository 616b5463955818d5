import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

# Tests never reach the Hub, and render headless, with the package's own rendering settings (a user's
# MVD_RENDER_SAMPLES would change every frame the tests compare).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.pop("MVD_RENDER_SAMPLES", None)

# A suite started in the background (`make test &`, nohup) inherits SIGINT ignored, and so would every
# command it starts: the Ctrl-C tests would then test nothing. A handled signal is reset to the
# default in a child at exec, so this gives the children a terminal's Ctrl-C.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

REPO = Path(__file__).resolve().parents[1]


def run_mvd(
    *args: str,
    timeout: float = 600,
    env: dict | None = None,
    cwd: Path | None = None,
) -> subprocess.CompletedProcess:
    """Run the real `mvd` command line in a fresh process (as a user would)."""
    full_env = {**os.environ, "HF_HUB_OFFLINE": "1", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "mvd_pipeline.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
        cwd=cwd or REPO,
        stdin=subprocess.DEVNULL,
    )


@pytest.fixture
def mvd():
    return run_mvd


def one_line_error(result, *needles):
    """Bad input ends in exit 2 and one stderr line `error: ...` naming each needle."""
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
