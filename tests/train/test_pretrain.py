"""`mvd pretrain` end to end on a tiny collected dataset: metrics, pictures, checkpoints, resume,
kill -9, two gloo processes, a non-finite loss, and bad input."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mvd_pipeline.config import load_recipe
from mvd_pipeline.errors import UserError
from mvd_pipeline.runs.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from mvd_pipeline.stages.collect import CollectConfig, collect
from mvd_pipeline.stages.pretrain import pretrain

pytestmark = pytest.mark.slow  # end to end through the CLI, subprocesses and training

SMOKE = ["--recipe", "smoke", "--device", "cpu", "--quiet"]


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ds")
    return collect(
        CollectConfig(task="pendulum_dual", episodes=4, repo_id="t/pend", root=root, episode_steps=30, video=False),
        show_progress=False,
    ).path


def _rows(run: Path, split: str) -> list[dict]:
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["split"] == split]


def test_short_run_writes_metrics_picture_checkpoint_and_resumes(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    first = mvd(
        "pretrain", "--dataset", str(pendulum), "--method", "mvdreamingv2", "--steps", "10", "--out", str(run), *SMOKE
    )
    assert first.returncode == 0, first.stderr
    assert latest_checkpoint(run).name == "step-000000010"
    train_rows, eval_rows = _rows(run, "train"), _rows(run, "eval")
    assert [r["step"] for r in train_rows] == [5, 10]
    assert {"model_loss", "nce_accuracy", "kl", "reward_loss", "actor_loss", "critic_loss"} <= set(train_rows[0])
    assert {"cross_view_retrieval", "reward_mse", "kl"} <= set(eval_rows[-1])
    picture = run / "pictures" / "step-000000010.png"
    assert picture.is_file() and picture.stat().st_size > 1000
    assert any((run / "tensorboard").iterdir())
    state = load_checkpoint(run).state
    assert state["agent"]["method"] == "mvdreamingv2" and state["dataset"]["views"] == ["above", "beside"]

    again = mvd(
        "pretrain", "--dataset", str(pendulum), "--method", "mvdreamingv2", "--steps", "14", "--out", str(run), *SMOKE
    )
    assert again.returncode != 0 and "--resume" in again.stderr  # never silently overwrites a run
    resumed = mvd(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "mvdreamingv2",
        "--steps",
        "14",
        "--out",
        str(run),
        "--resume",
        *SMOKE,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert latest_checkpoint(run).name == "step-000000014"
    assert [r["step"] for r in _rows(run, "train")] == [5, 10, 14]


def test_an_encoder_warm_start_trains_the_encoder_first_then_the_whole_model(pendulum, tmp_path):
    recipe = load_recipe("smoke", ["train.steps=6", "train.encoder_warmup=3", "train.log_every=1"])
    result = pretrain(pendulum, recipe, tmp_path / "run", show_progress=False)
    assert result.step == 6
    rows = _rows(tmp_path / "run", "train")
    warm, full = rows[:3], rows[3:]
    assert all("warmup_nce" in r and "kl" not in r and "actor_loss" not in r for r in warm), warm
    assert all("nce" in r and "kl" in r and "actor_loss" in r and "warmup_nce" not in r for r in full), full
    assert load_checkpoint(tmp_path / "run").state["recipe"]["train"]["encoder_warmup"] == 3


def test_resume_with_another_method_is_refused(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    assert (
        mvd(
            "pretrain", "--dataset", str(pendulum), "--method", "dreamer", "--steps", "2", "--out", str(run), *SMOKE
        ).returncode
        == 0
    )
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    result = mvd(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "mvdreaming",
        "--steps",
        "4",
        "--out",
        str(run),
        "--resume",
        *SMOKE,
    )
    assert (
        result.returncode == 2 and "started with method = 'dreamer', this command gives 'mvdreaming'" in result.stderr
    )
    assert len(result.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before


def test_kill_9_then_resume_continues_from_the_last_checkpoint(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mvd_pipeline.cli",
            "pretrain",
            "--dataset",
            str(pendulum),
            "--method",
            "dreamingv2",
            "--steps",
            "100000",
            "--out",
            str(run),
            "--set",
            "train.checkpoint_every=3",
            "--set",
            "train.eval_every=1000",
            *SMOKE,
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    deadline = time.time() + 180
    while not list_checkpoints(run) or load_checkpoint(run).step < 6:
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(run).step  # the newest complete checkpoint survived the kill
    assert killed_at >= 6
    # --resume goes on with the run's own recipe: only the longer budget is given
    result = mvd(
        "pretrain", "--dataset", str(pendulum), "--steps", str(killed_at + 2), "--out", str(run), "--resume", "--quiet"
    )
    assert result.returncode == 0, result.stderr
    assert load_checkpoint(run).step == killed_at + 2


def test_two_gloo_processes_keep_the_same_weights(pendulum, tmp_path):
    run = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        "29517",
        "-m",
        "mvd_pipeline.cli",
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "mvdreamingv2",
        "--steps",
        "4",
        "--out",
        str(run),
        *SMOKE,
    ]
    result = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=600,
        stdin=subprocess.DEVNULL,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    sync = _rows(run, "dist")
    assert len(sync) == 1
    checksums = sync[0]["param_checksums"]
    assert len(checksums) == 2 and checksums[0] == checksums[1]
    assert sync[0]["world_size"] == 2.0
    assert latest_checkpoint(run).name == "step-000000004"


def test_non_finite_loss_stops_naming_the_term_and_keeps_the_checkpoint(pendulum, tmp_path, monkeypatch):
    from mvd_pipeline.models import Learner

    real_update = Learner.update
    calls = {"n": 0}

    def update(self, batch):
        metrics = real_update(self, batch)
        calls["n"] += 1
        if calls["n"] == 7:
            metrics["kl"] = float("nan")
        return metrics

    monkeypatch.setattr(Learner, "update", update)
    recipe = load_recipe(
        "smoke", ["train.steps=20", "train.checkpoint_every=5", "train.device='cpu'", "recipe.method=mvdreaming"]
    )
    with pytest.raises(UserError) as err:
        pretrain(pendulum, recipe, tmp_path / "run", show_progress=False)
    assert "loss term kl became nan at step 7" in str(err.value)
    assert "step-000000005" in str(err.value)
    assert load_checkpoint(tmp_path / "run").step == 5


def _one_line(result, needle):
    assert result.returncode == 2, (result.stdout, result.stderr[-2000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], result.stderr


def test_bad_input_is_one_line_and_writes_nothing(pendulum, tmp_path, mvd):
    run = tmp_path / "run"
    base = ["--out", str(run), *SMOKE]
    _one_line(mvd("pretrain", "--dataset", str(pendulum), "--method", "planet", *base), "unknown method")
    _one_line(mvd("pretrain", "--dataset", str(pendulum), "--views", "above,nadir", *base), "nadir")
    _one_line(
        mvd("pretrain", "--dataset", str(pendulum), "--method", "mvdreaming", "--views", "above", *base),
        "needs 2 cameras",
    )
    _one_line(mvd("pretrain", "--dataset", str(pendulum), "--set", "train.seq_len=31", *base), "shorter")
    _one_line(mvd("pretrain", "--dataset", str(tmp_path / "nothing"), *base), "not")
    _one_line(mvd("pretrain", "--dataset", str(pendulum), "--set", "world_model.dter=3", *base), "world_model.dter")
    warm = ["--set", "train.encoder_warmup=5"]
    _one_line(mvd("pretrain", "--dataset", str(pendulum), "--steps", "5", *warm, *base), "counts within train.steps")
    _one_line(mvd("pretrain", "--dataset", str(pendulum), "--method", "dreamerv2", *warm, *base), "reconstructs")
    assert not run.exists()


def test_corrupt_data_file_is_one_line(pendulum, tmp_path, mvd):
    broken = tmp_path / "t" / "broken"
    shutil.copytree(pendulum, broken)
    data = next((broken / "data").rglob("*.parquet"))
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    result = mvd("pretrain", "--dataset", str(broken), "--out", str(tmp_path / "run"), *SMOKE)
    _one_line(result, "parquet")
    assert not (tmp_path / "run").exists()


def test_ctrl_c_writes_a_checkpoint_and_exits_130(pendulum, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mvd_pipeline.cli",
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
            "train.checkpoint_every=1000",
            "--set",
            "train.log_every=1",
            *SMOKE,
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    deadline = time.time() + 180
    while not (run / "metrics.jsonl").is_file() or len((run / "metrics.jsonl").read_text().splitlines()) < 3:
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    try:
        _, stderr = proc.communicate(timeout=120)
    finally:  # a run that ignored the signal must not train on after the test
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    logged = max(r["step"] for r in _rows(run, "train"))
    assert load_checkpoint(run).step >= logged >= 3  # written on the way out, not at a periodic step


def test_a_time_limit_stops_pretraining_with_a_checkpoint(pendulum, tmp_path, mvd):
    run = tmp_path / "timed"
    result = mvd(
        "pretrain",
        "--dataset",
        str(pendulum),
        "--method",
        "mvdreamingv2",
        "--steps",
        "100000",
        "--out",
        str(run),
        *SMOKE,
        "--set",
        "train.max_minutes=0.05",
    )
    assert result.returncode == 0, result.stderr
    assert "time limit of 0.05 min reached" in result.stderr
    rows = _rows(run, "train")
    assert 0 < rows[-1]["step"] < 100000
    assert _rows(run, "eval")[-1]["step"] == rows[-1]["step"]  # held-out metrics at the stop
    assert (run / "checkpoints" / f"step-{rows[-1]['step']:09d}").is_dir()
