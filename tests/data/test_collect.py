"""`mvd collect`: LeRobot datasets that reload, match the simulator, append, and survive signals."""

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mvd_pipeline.data.metadata import read_info, spool_dir
from mvd_pipeline.data.writer import spooled_files
from mvd_pipeline.envs import make_env
from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.collect import CollectConfig, collect
from mvd_pipeline.stages.policies import RandomPolicy
from mvd_pipeline.stages.rollout import play_episode

pytestmark = pytest.mark.slow  # end to end through simulators and the dataset writer

STEPS = 12


def _load(path: Path, repo_id: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=path)


def _tree_digest(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def _frames(dataset, episode: int, key: str) -> np.ndarray:
    start = dataset.meta.episodes[episode]["dataset_from_index"]
    stop = dataset.meta.episodes[episode]["dataset_to_index"]
    return np.stack(
        [(dataset[i][key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8) for i in range(start, stop)]
    )


@pytest.mark.parametrize("video", [False, True], ids=["images", "video"])
def test_collected_dataset_reloads_and_matches_the_simulator(tmp_path, video):
    cfg = CollectConfig(
        task="pendulum_dual", episodes=2, repo_id="test/pend", root=tmp_path, episode_steps=STEPS, video=video, seed=3
    )
    result = collect(cfg, show_progress=False)
    assert result.total_episodes == 2 and result.frames == 2 * STEPS
    dataset = _load(result.path, "test/pend")
    assert dataset.num_episodes == 2 and dataset.num_frames == 2 * STEPS
    assert dataset.fps == 25  # DMC control step 0.02 s x action repeat 2
    assert {
        "observation.images.above",
        "observation.images.beside",
        "observation.state",
        "action",
        "next.reward",
        "next.done",
    } <= set(dataset.features)

    env = make_env("pendulum_dual", episode_steps=STEPS)
    policy = RandomPolicy(env)
    for episode in range(2):
        expected = play_episode(env, policy, seed=3 + episode)  # episode i is played with seed + i
        start = dataset.meta.episodes[episode]["dataset_from_index"]
        # lerobot stores a (1,)-shaped feature as a scalar column: a 1-dim action comes back as ().
        actions = np.stack([np.atleast_1d(dataset[start + t]["action"].numpy()) for t in range(STEPS)])
        np.testing.assert_allclose(actions, expected.action)
        rewards = np.array([float(dataset[start + t]["next.reward"]) for t in range(STEPS)])
        np.testing.assert_allclose(rewards, expected.reward, rtol=1e-6)
        assert bool(dataset[start + STEPS - 1]["next.done"]) and not bool(dataset[start]["next.done"])
        for view in ("above", "beside"):
            got = _frames(dataset, episode, f"observation.images.{view}")
            want = expected.images[view]
            if video:
                mse = np.mean((got.astype(np.float64) - want) ** 2)
                psnr = 10 * np.log10(255**2 / mse)
                assert psnr > 27.0, f"{view}: video PSNR {psnr:.1f} dB"  # measured ~32 dB (bench)
            else:
                np.testing.assert_array_equal(got, want)
    env.close()


def test_rerun_appends_and_a_mismatched_dataset_is_refused_untouched(tmp_path):
    cfg = CollectConfig(
        task="pendulum_dual", episodes=1, repo_id="test/pend", root=tmp_path, episode_steps=STEPS, video=False
    )
    collect(cfg, show_progress=False)
    second = collect(cfg, show_progress=False)
    assert second.total_episodes == 2
    dataset = _load(second.path, "test/pend")
    assert dataset.num_episodes == 2
    # The appended episode continues the seed sequence: it is not a copy of the first.
    first_actions = dataset[0]["action"].numpy()
    second_actions = dataset[dataset.meta.episodes[1]["dataset_from_index"]]["action"].numpy()
    assert not np.allclose(first_actions, second_actions)

    before = _tree_digest(second.path)
    for change in ({"size": 32}, {"views": ["above"]}, {"video": True}, {"action_repeat": 1}):
        bad = CollectConfig(**{**cfg.__dict__, **change})
        with pytest.raises(UserError, match="cannot append"):
            collect(bad, show_progress=False)
    assert _tree_digest(second.path) == before


def test_two_workers_give_the_same_dataset_as_one(tmp_path):
    common = dict(task="pendulum_dual", episodes=3, episode_steps=STEPS, video=False, root=tmp_path)
    one = collect(CollectConfig(repo_id="test/one", **common), show_progress=False)
    two = collect(CollectConfig(repo_id="test/two", workers=2, **common), show_progress=False)
    assert two.total_episodes == 3 and two.frames == 3 * STEPS
    a, b = _load(one.path, "test/one"), _load(two.path, "test/two")
    assert b.num_episodes == 3 and b.num_frames == a.num_frames
    for i in range(0, a.num_frames, 5):
        np.testing.assert_allclose(a[i]["action"].numpy(), b[i]["action"].numpy())
        np.testing.assert_array_equal(
            a[i]["observation.images.beside"].numpy(), b[i]["observation.images.beside"].numpy()
        )
    assert not (tmp_path / "test" / ".two.mvd-shards").exists()


def test_workers_append_to_a_dataset_that_workers_merged(tmp_path):
    # Two one-writer runs leave two episode-metadata files; the first merge puts them in one file, and
    # lerobot 0.6.1's aggregate_datasets keeps their old file indices there, so the second merge (which
    # reads the episode files by those indices) failed on a file that does not exist.
    common = dict(task="pendulum_dual", episodes=2, episode_steps=STEPS, video=False, root=tmp_path)
    one = collect(CollectConfig(repo_id="test/one", **{**common, "episodes": 8}), show_progress=False)
    for run, workers in enumerate((1, 1, 2, 2)):
        two = collect(CollectConfig(repo_id="test/two", workers=workers, **common), show_progress=False)
        assert two.total_episodes == 2 * (run + 1)
    a, b = _load(one.path, "test/one"), _load(two.path, "test/two")
    assert b.num_episodes == 8 and b.num_frames == a.num_frames
    for i in range(0, a.num_frames, 5):  # the appended episodes continue the seeds, as one writer's do
        np.testing.assert_allclose(a[i]["action"].numpy(), b[i]["action"].numpy())


def test_lerobot_aggregate_accepts_collected_datasets(tmp_path):
    from lerobot.datasets.aggregate import aggregate_datasets

    paths = []
    for seed, name in ((0, "test/a"), (100, "test/b")):
        paths.append(
            collect(
                CollectConfig(
                    task="reacher_blind", episodes=1, repo_id=name, root=tmp_path, episode_steps=STEPS, seed=seed
                ),
                show_progress=False,
            ).path
        )
    aggregate_datasets(
        repo_ids=["test/a", "test/b"], aggr_repo_id="test/ab", roots=paths, aggr_root=tmp_path / "test" / "ab"
    )
    merged = _load(tmp_path / "test" / "ab", "test/ab")
    assert merged.num_episodes == 2 and merged.num_frames == 2 * STEPS


def _start_collect(root: Path, episodes: int, steps: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mvd_pipeline.cli",
            "collect",
            "pendulum_dual",
            "--episodes",
            str(episodes),
            "--episode-steps",
            str(steps),
            "--root",
            str(root),
            "--repo-id",
            "test/sig",
            "--no-video",
            "--quiet",
            *extra,
        ],
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finished_episodes(path: Path) -> int:
    committed = read_info(path)["total_episodes"] if (path / "meta" / "info.json").is_file() else 0
    return committed + len(spooled_files(spool_dir(path)))


def _wait_for_episodes(path: Path, proc: subprocess.Popen, n: int, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while _finished_episodes(path) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "collect made no progress"
        time.sleep(0.05)


def test_kill_9_loses_at_most_the_episode_in_progress(tmp_path, mvd):
    path = tmp_path / "test" / "sig"
    proc = _start_collect(tmp_path, episodes=200, steps=40)
    _wait_for_episodes(path, proc, 3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = _finished_episodes(path)  # spooled or committed when the process died
    assert finished >= 3
    if (path / "meta" / "info.json").is_file():  # what was committed loads as it is
        assert _load(path, "test/sig").num_episodes == read_info(path)["total_episodes"]
    time.sleep(0.5)  # the writer child dies with its parent (PDEATHSIG)
    rerun = mvd(
        "collect",
        "pendulum_dual",
        "--episodes",
        "2",
        "--episode-steps",
        "40",
        "--root",
        str(tmp_path),
        "--repo-id",
        "test/sig",
        "--no-video",
        "--quiet",
    )
    assert rerun.returncode == 0, rerun.stderr
    dataset = _load(path, "test/sig")
    assert dataset.num_episodes == finished + 2
    assert dataset.num_frames == 40 * (finished + 2)
    assert not spooled_files(spool_dir(path)) and not (tmp_path / "test" / ".sig.mvd-txn").exists()


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process tree from /proc")
def test_a_worker_killed_ends_the_run_with_one_line_and_the_rerun_keeps_its_episodes(tmp_path, mvd):
    path = tmp_path / "test" / "sig"
    # The other worker has 1,000 episodes left, minutes of work: the parent must notice the killed one while
    # the survivor's episodes keep arriving, not once the queue goes quiet.
    proc = _start_collect(tmp_path, 2000, 40, "--workers", "2")
    shards = [tmp_path / "test" / ".sig.mvd-shards" / f"shard-{k}" / "data" for k in range(2)]
    _wait_for_episodes(shards[0], proc, 1)
    worker = next(c for c in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes())
    os.kill(worker, signal.SIGKILL)
    try:
        _, stderr = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        for child in _children(proc.pid):
            os.kill(child, signal.SIGKILL)
        proc.kill()
        proc.communicate()
        pytest.fail("the parent went on collecting after a worker was killed", pytrace=False)
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    # After it, Python's resource tracker reports (and removes) the semaphores the killed worker held.
    ours = [line for line in lines if "resource_tracker" not in line and "warnings.warn" not in line]
    assert proc.returncode == 2 and len(ours) == 1 and lines[0] == ours[0], stderr
    assert ours[0].startswith("error: a collect worker ended without finishing (exit code -9)")
    kept = sum(_finished_episodes(shard) for shard in shards if shard.parent.exists())
    assert kept >= 1
    time.sleep(0.5)  # the writer children die with their worker (PDEATHSIG)
    common = ["--episode-steps", "40", "--root", str(tmp_path), "--repo-id", "test/sig", "--no-video", "--quiet"]
    rerun = mvd("collect", "pendulum_dual", "--episodes", "2", "--workers", "2", *common)
    assert rerun.returncode == 0, rerun.stderr
    dataset = _load(path, "test/sig")
    assert dataset.num_episodes >= kept + 2 and dataset.num_frames == 40 * dataset.num_episodes
    assert not (tmp_path / "test" / ".sig.mvd-shards").exists()


def test_ctrl_c_saves_every_finished_episode_and_exits_130(tmp_path):
    path = tmp_path / "test" / "sig"
    proc = _start_collect(tmp_path, episodes=200, steps=40)
    _wait_for_episodes(path, proc, 2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    dataset = _load(path, "test/sig")
    assert dataset.num_episodes >= 2
    assert dataset.num_frames == 40 * dataset.num_episodes  # no partial episode
    assert not spooled_files(spool_dir(path))
