"""What clusters and users do to long runs (issue 10), against the real command line: SIGTERM to each
stage, checkpoints by wall-clock, damaged dataset metadata, recipe keys another input owns, resuming
with the run's own recipe, and two processes on one run folder."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, one_line_error

from mvd_pipeline.data.metadata import read_info, spool_dir
from mvd_pipeline.data.writer import spooled_files
from mvd_pipeline.runs.checkpoint import list_checkpoints, load_checkpoint
from mvd_pipeline.stages.collect import CollectConfig, collect

pytestmark = pytest.mark.slow  # real processes signalled, killed and locked out

SMOKE = ["--recipe", "smoke", "--device", "cpu", "--quiet"]
STEPS = 30  # agent steps per episode in these tests


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("faults")
    return collect(
        CollectConfig(task="pendulum_dual", episodes=3, repo_id="t/pend", root=root, episode_steps=STEPS, video=False),
        show_progress=False,
    ).path


def _copy(dataset: Path, tmp_path: Path) -> Path:
    target = tmp_path / "t" / dataset.name
    shutil.copytree(dataset, target)
    return target


def _digest(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def _start(*args: str) -> subprocess.Popen:
    """A real `mvd` process in its own process group (as a scheduler's job step is)."""
    return subprocess.Popen(
        [sys.executable, "-m", "mvd_pipeline.cli", *args],
        cwd=REPO,
        start_new_session=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_until(condition, proc: subprocess.Popen, timeout: float = 240) -> None:
    deadline = time.time() + timeout
    while not condition():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "no progress"
        time.sleep(0.1)


def _rows(run: Path) -> list[dict]:
    file = run / "metrics.jsonl"
    return [json.loads(line) for line in file.read_text().splitlines()] if file.is_file() else []


def _terminate(proc: subprocess.Popen, whole_group: bool) -> str:
    """SIGTERM to the process (`kill PID`, docker stop) or to its whole group (SLURM, systemd); returns
    stderr once it exited, after checking that no process of its group is left."""
    if whole_group:
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=180)
    deadline = time.time() + 30
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break  # nothing of the group is left
        assert time.time() < deadline, "a child process outlived the stage"
        time.sleep(0.2)
    for unwanted in ("leaked semaphore", "Traceback"):
        if unwanted in stderr:  # pytest.fail shows the whole stderr; an assert message is cut short
            pytest.fail(f"{unwanted!r} on stderr:\n{stderr}", pytrace=False)
    return stderr


def _dataset_frames(path: Path) -> tuple[int, int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(f"{path.parent.name}/{path.name}", root=path)
    return dataset.num_episodes, dataset.num_frames


# ---- 1. SIGTERM ends every stage like Ctrl-C: work saved, exit 143, nothing left running -----------------


@pytest.mark.timeout(600)
def test_sigterm_to_collect_keeps_every_finished_episode(tmp_path):
    path = tmp_path / "t" / "sig"
    proc = _start(
        "collect",
        "pendulum_dual",
        "--episodes",
        "200",
        "--episode-steps",
        str(STEPS),
        "--root",
        str(tmp_path),
        "--repo-id",
        "t/sig",
        "--no-video",
        "--quiet",
    )

    def finished() -> int:
        committed = read_info(path)["total_episodes"] if (path / "meta" / "info.json").is_file() else 0
        return committed + len(spooled_files(spool_dir(path)))

    _wait_until(lambda: finished() >= 2, proc)
    stderr = _terminate(proc, whole_group=True)  # the dataset writer gets it too
    assert proc.returncode == 143, stderr
    episodes, frames = _dataset_frames(path)
    assert episodes >= 2 and frames == STEPS * episodes  # no partial episode
    assert not spooled_files(spool_dir(path))  # the writer drained before the exit


@pytest.mark.timeout(600)
def test_sigterm_to_pretrain_writes_a_checkpoint_and_a_second_process_is_refused(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    proc = _start(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "dreamer",
        "--steps",
        "100000",
        "--out",
        str(run),
        "--set",
        "train.checkpoint_every=100000",
        "--set",
        "train.log_every=1",
        *SMOKE,
    )
    _wait_until(lambda: len(_rows(run)) >= 3, proc)
    # 6. the run folder is locked while the run lives
    second = mvd(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "dreamer",
        "--steps",
        "5",
        "--out",
        str(run),
        "--resume",
        *SMOKE,
    )
    one_line_error(second, str(run), "in use", f"pid {proc.pid}")
    stderr = _terminate(proc, whole_group=False)
    assert proc.returncode == 143, stderr
    logged = max(r["step"] for r in _rows(run) if r["split"] == "train")
    assert load_checkpoint(run).step >= logged >= 3  # written on the way out


@pytest.mark.timeout(600)
def test_sigterm_to_finetune_writes_a_checkpoint_of_the_finished_episodes(pendulum, tmp_path, mvd):
    dataset, run = _copy(pendulum, tmp_path), tmp_path / "ft"
    args = [
        "finetune",
        "--task",
        "pendulum_dual",
        "--dataset",
        str(dataset),
        "--out",
        str(run),
        "--from-scratch",
        "--method",
        "dreamer",
        "--env-steps",
        "100000",
        "--episode-steps",
        str(STEPS),
        "--set",
        "finetune.checkpoint_every=100000",
        "--set",
        "finetune.eval_every=100000",
        "--set",
        "finetune.train_every=5",
        *SMOKE,
    ]
    proc = _start(*args)
    _wait_until(lambda: len(_rows(run)) >= 2, proc)
    one_line_error(mvd(*args, "--resume"), "in use")
    stderr = _terminate(proc, whole_group=True)
    assert proc.returncode == 143, stderr
    counters = load_checkpoint(run).state["counters"]
    assert counters["updates"] > 0 and counters["episodes"] >= 2
    assert counters["env_steps"] == STEPS * counters["episodes"]  # the dropped episode is not claimed
    episodes, frames = _dataset_frames(dataset)
    # never claims an episode the dataset lacks (a signal between the writer's submit and the count can
    # leave the dataset one episode ahead of the counter, never behind)
    assert episodes - 3 in (counters["episodes"], counters["episodes"] + 1) and frames == STEPS * episodes


@pytest.mark.timeout(600)
def test_sigterm_to_reproduce_stops_its_stages(tmp_path):
    results = tmp_path / "results"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mvd_pipeline.stages.reproduce",
            "--profile",
            "smoke",
            "--jobs",
            "1",
            "--results",
            str(results),
            "--no-progress",
            "--cells",
            "pendulum_dual_dreamer",
        ],
        cwd=REPO,
        start_new_session=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_until(lambda: any(len(_rows(p.parent)) >= 2 for p in results.rglob("pretrain/metrics.jsonl")), proc)
    stderr = _terminate(proc, whole_group=False)  # the orchestrator passes it on to its stage
    assert proc.returncode == 143, stderr
    pretrain = next(results.rglob("pretrain/metrics.jsonl")).parent
    assert list_checkpoints(pretrain)  # the stage checkpointed on its way out


# ---- 2. checkpoints by wall-clock --------------------------------------------------------------------------


def test_checkpoints_by_wall_clock(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    result = mvd(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "dreamer",
        "--steps",
        "8",
        "--out",
        str(run),
        "--set",
        "train.checkpoint_every=1000",
        "--set",
        "train.keep_checkpoints=100",
        "--set",
        "train.checkpoint_minutes=1e-6",
        *SMOKE,
    )
    assert result.returncode == 0, result.stderr
    assert [c.name for c in list_checkpoints(run)] == [f"step-{s:09d}" for s in range(1, 9)]

    dataset, ft = _copy(pendulum, tmp_path), tmp_path / "ft"
    result = mvd(
        "finetune",
        "--task",
        "pendulum_dual",
        "--dataset",
        str(dataset),
        "--out",
        str(ft),
        "--from-scratch",
        "--method",
        "dreamer",
        "--env-steps",
        str(2 * STEPS),
        "--episode-steps",
        str(STEPS),
        "--set",
        "finetune.checkpoint_every=100000",
        "--set",
        "finetune.eval_every=100000",
        "--set",
        "finetune.train_every=10",
        "--set",
        "train.keep_checkpoints=100",
        "--set",
        "train.checkpoint_minutes=1e-6",
        *SMOKE,
    )
    assert result.returncode == 0, result.stderr
    stored = [load_checkpoint(c).state["counters"] for c in list_checkpoints(ft)]
    assert [c["updates"] for c in stored] == list(range(1, 7))  # one after every training phase
    # mid-episode checkpoints claim only the episodes already in the dataset
    assert [c["env_steps"] for c in stored] == [0, 0, 0, STEPS, STEPS, 2 * STEPS]  # the 3rd: at step 30, before its end


# ---- 3. damaged metadata: one line naming the file, exit 2, nothing changed ---------------------------------


def _damage(dataset: Path, which: str) -> Path:
    if which == "info":
        file = dataset / "meta" / "info.json"
        file.write_text("{not json")
    elif which == "stats":
        file = dataset / "meta" / "stats.json"
        file.write_text('{"action": ')
    else:
        file = (
            dataset / "meta" / "tasks.parquet"
            if which == "tasks"
            else next((dataset / "meta" / "episodes").rglob("*.parquet"))
        )
        file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
    return file


@pytest.mark.parametrize("which", ["info", "stats", "tasks", "episodes"])
def test_damaged_metadata_is_one_line_in_every_stage(pendulum, tmp_path, mvd, which):
    dataset = _copy(pendulum, tmp_path)
    file = _damage(dataset, which)
    before = _digest(dataset.parent)
    commands = {
        "collect": [
            "collect",
            "pendulum_dual",
            "--episodes",
            "1",
            "--episode-steps",
            str(STEPS),
            "--root",
            str(tmp_path),
            "--repo-id",
            f"t/{dataset.name}",
            "--no-video",
            "--quiet",
        ],
        "pretrain": ["pretrain", "--dataset", str(dataset), "--out", str(tmp_path / "run"), *SMOKE],
        "finetune": [
            "finetune",
            "--task",
            "pendulum_dual",
            "--dataset",
            str(dataset),
            "--out",
            str(tmp_path / "ft"),
            "--from-scratch",
            *SMOKE,
        ],
        "push": ["push", str(dataset), "--repo-id", "t/pend"],
    }
    for stage, args in commands.items():
        result = mvd(*args)
        one_line_error(result, str(file), "damaged")
        assert "rerun" not in result.stderr, stage  # rerunning would fail the same way
        assert _digest(dataset.parent) == before, stage
    assert not (tmp_path / "run").exists() and not (tmp_path / "ft").exists()


# ---- 4. recipe keys owned by --method and --device ---------------------------------------------------------


@pytest.mark.parametrize(
    "key, owner",
    [
        ("world_model.latent='gaussian'", "--method"),
        ("world_model.objective='contrastive'", "--method"),
        ("world_model.view_fusion='poe'", "--method"),
        ("agent.device='cuda'", "--device"),
    ],
)
def test_recipe_keys_that_another_input_sets_are_refused(pendulum, tmp_path, mvd, key, owner):
    result = mvd("pretrain", "--dataset", str(pendulum), "--out", str(tmp_path / "run"), "--set", key, *SMOKE)
    one_line_error(result, key.split("=")[0], owner)
    recipe = tmp_path / "mine.toml"
    section, rest = key.split(".", 1)
    recipe.write_text(f'extends = "smoke"\n[{section}]\n{rest.replace(chr(39), chr(34))}\n')
    result = mvd(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--out",
        str(tmp_path / "run"),
        "--recipe",
        str(recipe),
        "--device",
        "cpu",
        "--quiet",
    )
    one_line_error(result, key.split("=")[0], owner, str(recipe))
    assert not (tmp_path / "run").exists()


# ---- 5. a resumed run uses the recipe it was started with --------------------------------------------------


def test_resume_uses_the_stored_recipe_and_refuses_another(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    base = ["pretrain", "--dataset", str(pendulum), "--method", "dreamer", "--out", str(run)]
    first = mvd(*base, "--steps", "4", "--set", "world_model.deter=24", "--set", "world_model.lr=5e-4", *SMOKE)
    assert first.returncode == 0, first.stderr
    # no recipe given: the run's own (deter 24 and lr 5e-4, not smoke's or base's), with a longer budget
    resumed = mvd("pretrain", "--out", str(run), "--dataset", str(pendulum), "--resume", "--steps", "6", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    state = load_checkpoint(run).state
    assert state["recipe"]["agent"]["world_model"]["deter"] == 24
    assert state["recipe"]["agent"]["world_model"]["lr"] == 5e-4
    assert load_checkpoint(run).step == 6

    changed = mvd(*base, "--resume", "--steps", "8", "--set", "world_model.lr=1e-3", *SMOKE)
    one_line_error(changed, "world_model.lr", "--override")
    assert load_checkpoint(run).step == 6
    overridden = mvd(
        *base,
        "--resume",
        "--steps",
        "8",
        "--recipe",
        "smoke",
        "--set",
        "world_model.deter=24",
        "--set",
        "world_model.lr=1e-3",
        "--override",
        "--device",
        "cpu",
        "--quiet",
    )
    assert overridden.returncode == 0, overridden.stderr
    assert load_checkpoint(run).state["recipe"]["agent"]["world_model"]["lr"] == 1e-3
