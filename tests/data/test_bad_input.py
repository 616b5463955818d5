"""Bad input to `mvd collect` / `push` / `pull`: one line, exit 2, nothing written."""

import os
import stat

import pytest
from conftest import one_line_error as _one_line_error

pytestmark = pytest.mark.slow  # out of make test-fast: each bad input goes through the real command line


@pytest.mark.parametrize(
    "args, needles",
    [
        (["collect", "no_such_task"], ["unknown task", "pendulum_dual", "reacher_blind", "lift"]),
        (["collect", "pendulum_dual", "--episodes", "0"], ["--episodes"]),
        (["collect", "pendulum_dual", "--episodes", "-3"], ["--episodes"]),
        (["collect", "pendulum_dual", "--views", "above,nadir"], ["nadir", "beside"]),
        (["collect", "pendulum_dual", "--repo-id", "no-slash"], ["USER/NAME"]),
        (["collect", "pendulum_dual", "--policy", "expert_typo"], ["unknown policy", "random", "expert"]),
    ],
)
def test_bad_collect_arguments(tmp_path, mvd, args, needles):
    result = mvd(*args, "--root", str(tmp_path / "root"), "--episode-steps", "5")
    _one_line_error(result, *needles)
    assert not (tmp_path / "root").exists() or not any((tmp_path / "root").rglob("*"))


def test_a_folder_that_is_not_a_lerobot_dataset_is_refused(tmp_path, mvd):
    target = tmp_path / "u" / "thing"
    target.mkdir(parents=True)
    (target / "notes.txt").write_text("mine")
    result = mvd("collect", "pendulum_dual", "--root", str(tmp_path), "--repo-id", "u/thing", "--episode-steps", "5")
    _one_line_error(result, "not a LeRobot dataset")
    assert sorted(p.name for p in target.iterdir()) == ["notes.txt"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_root_non_root(tmp_path, mvd):
    root = tmp_path / "ro"
    root.mkdir()
    root.chmod(stat.S_IRUSR | stat.S_IXUSR)
    _one_line_error(mvd("collect", "pendulum_dual", "--root", str(root / "x"), "--episode-steps", "5"), "writable")


def test_root_that_cannot_be_created(tmp_path, mvd):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    result = mvd("collect", "pendulum_dual", "--root", str(blocker / "datasets"), "--episode-steps", "5")
    _one_line_error(result, "--root")
    assert blocker.read_text() == "a file, not a folder"
