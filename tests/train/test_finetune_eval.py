"""`mvd finetune` and `mvd eval` on pendulum_dual with a tiny model."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mvd_pipeline.runs.checkpoint import load_checkpoint
from mvd_pipeline.stages.collect import CollectConfig, collect
from mvd_pipeline.stages.evaluate import EVAL_SEED

pytestmark = pytest.mark.slow  # end to end through simulators and training

SMOKE = ["--recipe", "smoke", "--device", "cpu", "--quiet"]
STEPS = 30


@pytest.fixture(scope="module")
def pretrained(
    tmp_path_factory,
) -> tuple[Path, Path]:
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("ft")
    dataset = collect(
        CollectConfig(task="pendulum_dual", episodes=3, repo_id="t/pend", root=root, episode_steps=STEPS),
        show_progress=False,
    ).path
    run = root / "pre"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "mvd_pipeline.cli",
            "pretrain",
            "--dataset",
            str(dataset),
            "--method",
            "mvdreamingv2",
            "--steps",
            "6",
            "--out",
            str(run),
            *SMOKE,
        ],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stderr
    return dataset, run


def _load(path: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"{path.parent.name}/{path.name}", root=path)


def test_finetune_appends_episodes_resumes_and_eval_writes_json_and_video(pretrained, tmp_path, mvd):
    dataset_src, run = pretrained
    dataset = tmp_path / "t" / "pend"
    shutil.copytree(dataset_src, dataset)
    out = tmp_path / "ft"
    args = [
        "--task",
        "pendulum_dual",
        "--dataset",
        str(dataset),
        "--out",
        str(out),
        "--episode-steps",
        str(STEPS),
        "--set",
        "finetune.train_every=10",
        *SMOKE,
    ]
    first = mvd("finetune", "--from", str(run), "--env-steps", str(2 * STEPS), *args)
    assert first.returncode == 0, first.stderr
    grown = _load(dataset)
    assert grown.num_episodes == 3 + 2 and grown.num_frames == 5 * STEPS  # exactly the episodes run
    state = load_checkpoint(out).state
    assert state["kind"] == "finetune" and state["counters"]["env_steps"] == 2 * STEPS
    assert state["counters"]["episodes"] == 2
    updates = state["counters"]["updates"]
    assert updates == 6 + 2 * STEPS // 10  # pretrained steps + one update every 10 env steps

    again = mvd("finetune", "--resume", "--env-steps", str(3 * STEPS), *args)
    assert again.returncode == 0, again.stderr
    state = load_checkpoint(out).state
    assert state["counters"]["env_steps"] == 3 * STEPS and state["counters"]["episodes"] == 3
    assert _load(dataset).num_episodes == 6
    evals = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in evals if r["split"] == "eval"][-1] == 3 * STEPS

    video = tmp_path / "eval.mp4"
    result = mvd(
        "eval",
        str(out),
        "--task",
        "pendulum_dual",
        "--episodes",
        "2",
        "--episode-steps",
        str(STEPS),
        "--video",
        str(video),
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "eval" / "pendulum_dual-all.json").read_text())["results"][0]
    assert summary["episodes"] == 2 and len(summary["returns"]) == 2
    assert summary["mean"] == pytest.approx(np.mean(summary["returns"]))
    assert (summary["seed"], summary["episode_steps"]) == (EVAL_SEED, STEPS)  # what `mvd compare` pairs on
    import av

    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == STEPS
    assert frames[0].shape == (128, 4 * 128, 3)  # 2 cameras + 2 reconstructions, 64 px upscaled 2x


def test_eval_with_one_camera_and_drop_each_view(pretrained, mvd, tmp_path):
    _, run = pretrained
    result = mvd(
        "eval",
        str(run),
        "--task",
        "pendulum_dual",
        "--episodes",
        "1",
        "--episode-steps",
        "10",
        "--views",
        "beside",
        "--json",
        str(tmp_path / "one.json"),
    )
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "one.json").read_text())["results"][0]["present"] == ["beside"]
    both = mvd(
        "eval",
        str(run),
        "--task",
        "pendulum_dual",
        "--episodes",
        "1",
        "--episode-steps",
        "10",
        "--drop-each-view",
        "--json",
        str(tmp_path / "drop.json"),
    )
    assert both.returncode == 0, both.stderr
    presents = [r["present"] for r in json.loads((tmp_path / "drop.json").read_text())["results"]]
    assert presents == [["above", "beside"], ["beside"], ["above"]]


def test_bad_inputs(pretrained, mvd, tmp_path):
    dataset, run = pretrained

    def finetune(task: str, source: Path, data: Path, *extra: str) -> list[str]:
        return [
            "finetune",
            "--task",
            task,
            "--from",
            str(source),
            "--dataset",
            str(data),
            "--out",
            str(tmp_path / "o"),
            *extra,
            *SMOKE,
        ]

    for args, needle in (
        (["eval", str(run), "--task", "reacher_blind"], "no camera"),
        (["eval", str(tmp_path), "--task", "pendulum_dual"], "not an mvd checkpoint"),
        (["eval", str(run), "--task", "pendulum_dual", "--views", "front"], "--views"),
        (finetune("reacher_blind", run, tmp_path / "t" / "x"), "no camera"),
        (finetune("pendulum_dual", tmp_path, dataset), "not an mvd checkpoint"),
        (
            finetune("pendulum_dual", run, dataset, "--set", "finetune.online_fraction=1.5"),
            "finetune.online_fraction must be between 0 and 1",
        ),
    ):
        result = mvd(*args)
        assert result.returncode == 2, (args, result.stderr[-2000:])
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], result.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "t").exists()


def test_a_time_limit_stops_at_the_first_episode_end(pretrained, tmp_path, mvd):
    dataset_src, run = pretrained
    dataset = tmp_path / "t" / "pend"
    shutil.copytree(dataset_src, dataset)
    out = tmp_path / "ft"
    result = mvd(
        "finetune",
        "--from",
        str(run),
        "--task",
        "pendulum_dual",
        "--dataset",
        str(dataset),
        "--out",
        str(out),
        "--episode-steps",
        str(STEPS),
        "--env-steps",
        "100000",
        "--set",
        "finetune.max_minutes=0.0001",
        *SMOKE,
    )
    assert result.returncode == 0, result.stderr
    assert "time limit" in result.stderr
    assert load_checkpoint(out).state["counters"]["env_steps"] == STEPS


def test_eval_plays_baselines_on_the_same_seeds(pretrained, mvd, tmp_path):
    from mvd_pipeline.envs import make_env
    from mvd_pipeline.stages.evaluate import EVAL_SEED
    from mvd_pipeline.stages.policies import RandomPolicy
    from mvd_pipeline.stages.rollout import play_episode

    _, run = pretrained
    result = mvd(
        "eval",
        str(run),
        "--task",
        "pendulum_dual",
        "--episodes",
        "2",
        "--episode-steps",
        "40",
        "--baselines",
        "random,expert",
        "--json",
        str(tmp_path / "b.json"),
    )
    assert result.returncode == 0, result.stderr
    baselines = json.loads((tmp_path / "b.json").read_text())["baselines"]
    assert set(baselines) == {"random", "expert"} and len(baselines["random"]["returns"]) == 2
    env = make_env("pendulum_dual", episode_steps=40)
    expected = [play_episode(env, RandomPolicy(env), seed=EVAL_SEED + i).episode_return for i in range(2)]
    assert baselines["random"]["returns"] == pytest.approx(expected)
    assert "random policy" in result.stdout and "expert policy" in result.stdout
    bad = mvd("eval", str(run), "--task", "pendulum_dual", "--baselines", "oracle")
    assert bad.returncode == 2 and "unknown baseline 'oracle'" in bad.stderr


def pretrain_then_finetune(tmp_path, mvd, size: int, model_size: int):
    """A 2-episode pendulum dataset at `size` pixels -> 2 pretrain updates (the model at `model_size`)
    -> a one-episode finetune into the same dataset. Returns (dataset, pretrain run, finetune run, its process)."""
    dataset = collect(
        CollectConfig(
            task="pendulum_dual",
            episodes=2,
            repo_id="t/sized",
            root=tmp_path,
            episode_steps=STEPS,
            size=size,
            video=False,
        ),
        show_progress=False,
    ).path
    run, ft = tmp_path / "pre", tmp_path / "ft"
    pre = mvd("pretrain", "--dataset", str(dataset), "--method", "dreamer", "--steps", "2", "--out", str(run), *SMOKE)
    assert pre.returncode == 0, pre.stderr
    assert load_checkpoint(run).agent_description["image_size"] == model_size
    tuned = mvd(
        "finetune",
        "--task",
        "pendulum_dual",
        "--from",
        str(run),
        "--dataset",
        str(dataset),
        "--out",
        str(ft),
        "--env-steps",
        str(STEPS),
        "--episode-steps",
        str(STEPS),
        "--set",
        "finetune.eval_every=100000",
        *SMOKE,
    )
    return dataset, run, ft, tuned


def test_the_image_size_travels_with_the_data(tmp_path, mvd):
    """A dataset collected at 32 pixels pretrains a 32-pixel model, which finetunes and evaluates in a
    32-pixel environment (48, the size the issue suggests, is not one the convolutions take: 16, 32,
    64, 128, ...; such a dataset trains at 64 with resized frames)."""
    dataset, _, ft, tuned = pretrain_then_finetune(tmp_path, mvd, size=32, model_size=32)
    assert tuned.returncode == 0, tuned.stderr
    info = json.loads((dataset / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3  # the appended episode has the dataset's 32-pixel schema
    assert info["features"]["observation.images.above"]["shape"][:2] == [32, 32]
    assert load_checkpoint(ft).agent_description["image_size"] == 32
    evaluated = mvd(
        "eval",
        str(ft),
        "--task",
        "pendulum_dual",
        "--episodes",
        "1",
        "--episode-steps",
        "10",
        "--json",
        str(tmp_path / "e.json"),
    )
    assert evaluated.returncode == 0, evaluated.stderr
    assert len(json.loads((tmp_path / "e.json").read_text())["results"][0]["returns"]) == 1


def test_a_48_pixel_dataset_finetunes_its_64_pixel_model_and_keeps_its_own_schema(tmp_path, mvd):
    """48 is no size the convolutions take, so the model trains at 64 on resized frames; finetune renders
    at the dataset's 48 (its new episodes keep the schema) and the policy and the cache resize them."""
    dataset, _, ft, tuned = pretrain_then_finetune(tmp_path, mvd, size=48, model_size=64)
    assert tuned.returncode == 0, tuned.stderr
    info = json.loads((dataset / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3
    assert info["features"]["observation.images.above"]["shape"][:2] == [48, 48]
    assert load_checkpoint(ft).agent_description["image_size"] == 64


def test_finetune_from_a_run_takes_its_recipe_and_this_commands_settings(pretrained, tmp_path, mvd):
    """Without --recipe, `finetune --from` goes on with the pretrained run's recipe (smoke sizes here,
    not base's), lays --set over it and trains with those values; a size the checkpoint does not have
    is one line naming it."""
    dataset_src, run = pretrained
    dataset = tmp_path / "t" / "pend"
    shutil.copytree(dataset_src, dataset)
    common = ["--task", "pendulum_dual", "--dataset", str(dataset), "--episode-steps", str(STEPS)]
    common += ["--env-steps", str(STEPS), "--device", "cpu", "--quiet", "--set", "finetune.train_every=10"]
    out = tmp_path / "ft"
    result = mvd("finetune", "--from", str(run), "--out", str(out), *common, "--set", "behavior.actor_lr=0.00123")
    assert result.returncode == 0, result.stderr
    state = load_checkpoint(out).state
    assert state["recipe"]["agent"]["world_model"]["deter"] == 32  # recipes/smoke.toml's, as pretrained
    assert state["agent"]["config"]["behavior"]["actor_lr"] == 0.00123
    assert state["optimizers"]["actor"]["param_groups"][0]["lr"] == 0.00123

    refused = mvd(
        "finetune", "--from", str(run), "--out", str(tmp_path / "o"), *common, "--set", "world_model.deter=64"
    )
    assert refused.returncode == 2
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and "world_model.deter = 64" in lines[0] and "--from-scratch" in lines[0], refused.stderr
    assert not (tmp_path / "o" / "checkpoints").exists()


def test_online_fraction_trains_on_the_runs_own_episodes_once_it_has_one(pretrained, tmp_path, monkeypatch):
    """online_fraction = 1: updates before the first new episode ends draw from the dataset; every
    later one only from episodes this run collected, also after a resume (they stay its own)."""
    from mvd_pipeline.config import load_recipe
    from mvd_pipeline.data.sampler import SequenceSampler
    from mvd_pipeline.stages.finetune import finetune

    dataset_src, run = pretrained
    dataset = tmp_path / "t" / "pend"
    shutil.copytree(dataset_src, dataset)
    drawn: list[np.ndarray] = []
    original = SequenceSampler.draw_starts

    def draw_starts(self, n):
        episodes, offsets, rows = original(self, n)
        drawn.append(episodes.copy())
        return episodes, offsets, rows

    monkeypatch.setattr(SequenceSampler, "draw_starts", draw_starts)
    settings = ["finetune.train_every=10", "finetune.online_fraction=1.0", f"finetune.episode_steps={STEPS}"]
    for env_steps, resume in ((2 * STEPS, False), (3 * STEPS, True)):
        recipe = load_recipe("smoke", [*settings, f"finetune.env_steps={env_steps}"], settings={"train.device": "cpu"})
        drawn.clear()
        finetune(
            "pendulum_dual",
            tmp_path / "ft",
            recipe,
            dataset,
            from_run=None if resume else run,
            resume=resume,
            show_progress=False,
        )
        per_episode = STEPS // 10  # updates while one episode plays
        if not resume:  # the 3 dataset episodes, then episode 3 (this run's first) once it is appended
            assert all((d < 3).all() for d in drawn[:per_episode])
            assert all((d == 3).all() for d in drawn[per_episode:]) and len(drawn) == 2 * per_episode
        else:  # episodes 3 and 4 were this run's before the resume: still its own
            assert all((d >= 3).all() for d in drawn) and len(drawn) == per_episode
