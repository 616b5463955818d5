"""The `mvd` command line as a user meets it."""

import subprocess
import sys

import pytest

from mvd_pipeline.envs import TASKS


def test_help_lists_every_subcommand(mvd):
    result = mvd("--help")
    assert result.returncode == 0
    for command in ("collect", "push", "pull", "tasks"):
        assert command in result.stdout


def test_console_script_is_installed():
    bin_dir = subprocess.run(
        [sys.executable, "-c", "import sys, os; print(os.path.dirname(sys.executable))"], capture_output=True, text=True
    ).stdout.strip()
    result = subprocess.run([f"{bin_dir}/mvd", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "collect" in result.stdout


def test_tasks_lists_the_registry(mvd):
    result = mvd("tasks")
    assert result.returncode == 0
    for name in TASKS:
        assert name in result.stdout


@pytest.mark.slow
def test_collect_lift_through_the_cli(tmp_path, mvd):
    # robosuite renders in its own process (the CLI), never beside dm_control.
    result = mvd(
        "collect",
        "lift",
        "--episodes",
        "1",
        "--episode-steps",
        "5",
        "--root",
        str(tmp_path),
        "--repo-id",
        "test/lift",
        "--quiet",
        timeout=900,
    )
    assert result.returncode == 0, result.stderr
    assert "1 episodes (+1)" in result.stdout
    check = subprocess.run(
        [
            sys.executable,
            "-c",
            (
                "from lerobot.datasets.lerobot_dataset import LeRobotDataset as D;"
                f"d = D('test/lift', root='{tmp_path}/test/lift');"
                "print(d.num_episodes, d.num_frames, d.fps, d[0]['action'].shape[0],"
                " d[0]['observation.images.side'].shape)"
            ),
        ],
        capture_output=True,
        text=True,
        env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin"},
    )
    assert check.returncode == 0, check.stderr
    assert check.stdout.split()[:4] == ["1", "5", "20", "7"]
