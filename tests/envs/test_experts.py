"""Scripted experts and `mvd collect --policy expert|RUN [--noise]`: real behaviour, reproducible noise,
a trained checkpoint as the behaviour policy, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import one_line_error as _one_line_error

from mvd_pipeline.data.hub import read_provenance
from mvd_pipeline.envs import make_env
from mvd_pipeline.errors import UserError
from mvd_pipeline.stages.collect import CollectConfig, collect
from mvd_pipeline.stages.policies import check_policy, make_policy

pytestmark = pytest.mark.slow  # out of make test-fast: the scripted experts play whole episodes in the simulators

LIFT_PROBE = Path(__file__).with_name("lift_expert_probe.py")
SEEDS = (1_000_000, 1_000_001, 1_000_002)


def _rollout(env, policy, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(actions, rewards) of one episode."""
    policy.reset(seed)
    outcome = env.reset(seed=seed)
    actions, rewards = [], []
    while not outcome.done:
        actions.append(policy.act(outcome))
        outcome = env.step(actions[-1])
        rewards.append(outcome.reward)
    return np.stack(actions), np.asarray(rewards)


@pytest.fixture(scope="module")
def reacher():
    env = make_env("reacher_single", size=16, episode_steps=40)
    yield env
    env.close()


@pytest.fixture(scope="module")
def pendulum():
    env = make_env("pendulum_single", size=16, episode_steps=250)
    yield env
    env.close()


def test_reacher_expert_reaches_the_target_and_stays(reacher):
    for seed in SEEDS:
        _, rewards = _rollout(reacher, make_policy("expert", reacher), seed)
        _, random_rewards = _rollout(reacher, make_policy("random", reacher), seed)
        inside = np.flatnonzero(rewards > 0)
        assert inside.size and inside[0] < 20, rewards  # reaches the target within 20 agent steps
        assert np.all(rewards[inside[0] + 5 :] == 2.0)  # and stays inside (2 physics steps x reward 1)
        assert rewards.sum() > random_rewards.sum() + 30


def test_pendulum_expert_swings_up_and_balances(pendulum):
    for seed in SEEDS:
        _, rewards = _rollout(pendulum, make_policy("expert", pendulum), seed)
        _, random_rewards = _rollout(pendulum, make_policy("random", pendulum), seed)
        assert np.all(rewards[-20:] == 2.0), rewards  # upright (within 8 degrees) at the end and held there
        assert rewards.sum() > random_rewards.sum() + 50


def test_expert_reads_the_simulator_not_the_images(reacher):
    """Blacked-out images change nothing: the expert acts on the privileged state."""
    policy = make_policy("expert", reacher)
    policy.reset(1)
    outcome = reacher.reset(seed=1)
    blank = type(outcome)(images={v: np.zeros_like(im) for v, im in outcome.images.items()}, state=outcome.state)
    assert np.array_equal(policy.act(outcome), policy.act(blank))


def test_noise_is_reproducible_per_seed_and_clipped(reacher):
    noisy = make_policy("expert", reacher, noise=0.3)
    a, _ = _rollout(reacher, noisy, 5)
    b, _ = _rollout(reacher, noisy, 5)
    c, _ = _rollout(reacher, noisy, 6)
    plain, _ = _rollout(reacher, make_policy("expert", reacher, noise=0.0), 5)
    assert np.array_equal(a, b)  # an episode is a pure function of its seed
    assert not np.array_equal(a[:5], c[:5])
    assert not np.array_equal(a[:5], plain[:5])
    assert np.all(np.abs(a) <= 1.0) and np.any(np.abs(a) == 1.0)  # clipped to the action bounds


def test_random_segments_make_the_expert_leave_the_target_and_reach_it_again():
    """Half the segments a held random action: within one episode the finger is on the target, off it,
    and on it again, so the reward varies with the finger and not with the episode (reproducibly)."""
    env = make_env("reacher_single", size=16, episode_steps=150)
    try:
        mixed = make_policy("expert", env, random_segments=0.5)
        rewarded = []
        for seed in SEEDS:
            actions, rewards = _rollout(env, mixed, seed)
            again, _ = _rollout(env, mixed, seed)
            assert np.array_equal(actions, again)
            on = rewards > 0
            left = np.flatnonzero(on[:-1] & ~on[1:])  # steps where the finger leaves the target
            assert left.size and on[left[0] + 1 :].any(), rewards  # ... and comes back later
            rewarded.append(on.mean())
        expert_only = np.mean([(_rollout(env, make_policy("expert", env), s)[1] > 0).mean() for s in SEEDS])
        assert 0.15 < np.mean(rewarded) < expert_only - 0.15, (rewarded, expert_only)
    finally:
        env.close()


@pytest.mark.slow
def test_lift_expert_lifts_the_cube():
    proc = subprocess.run([sys.executable, str(LIFT_PROBE)], capture_output=True, text=True, timeout=300)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("PROBE ")]
    assert proc.returncode == 0 and lines, f"probe failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}"
    probe = json.loads(lines[-1][len("PROBE ") :])
    assert probe["expert_rise"] > 0.03 and probe["expert_success"]  # lifted > 3 cm, held at the end
    assert probe["random_rise"] < 0.03 and probe["expert_return"] > probe["random_return"] + 20
    assert probe["noisy_same_seed_same"] and probe["noisy_other_seed_differs"] and probe["noisy_differs_from_plain"]
    assert probe["actions_in_bounds"] and probe["robosuite_only"]


# --- the command line -----------------------------------------------------------------------------


def _actions(path: Path) -> np.ndarray:
    import pandas as pd

    frames = pd.concat(pd.read_parquet(f) for f in sorted((path / "data").rglob("*.parquet")))
    return np.stack([np.atleast_1d(a) for a in frames["action"]])


def test_collect_with_the_noisy_expert_records_policy_and_noise(tmp_path, mvd):
    result = mvd(
        "collect",
        "pendulum_dual",
        "--policy",
        "expert",
        "--noise",
        "0.2",
        "--episodes",
        "1",
        "--episode-steps",
        "6",
        "--no-video",
        "--root",
        str(tmp_path),
        "--repo-id",
        "t/expert",
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    run = read_provenance(tmp_path / "t" / "expert")[-1]
    assert run["policy"] == "expert" and run["noise"] == 0.2 and run["render_samples"] == 0
    assert _actions(tmp_path / "t" / "expert").shape == (6, 1)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("run")
    dataset = collect(
        CollectConfig(task="pendulum_dual", episodes=2, repo_id="t/pend", root=root, episode_steps=20, video=False),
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
            "2",
            "--out",
            str(run),
            "--recipe",
            "smoke",
            "--device",
            "cpu",
            "--quiet",
            "--set",
            "train.eval_every=1000",
        ],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stderr
    return run


@pytest.mark.slow
def test_collect_with_a_trained_checkpoint(tiny_run, tmp_path, mvd):
    args = ["--policy", str(tiny_run), "--episodes", "1", "--episode-steps", "6", "--no-video", "--quiet"]
    result = mvd("collect", "pendulum_dual", *args, "--root", str(tmp_path), "--repo-id", "t/a")
    assert result.returncode == 0, result.stderr
    assert read_provenance(tmp_path / "t" / "a")[-1]["policy"] == str(tiny_run)
    actions = _actions(tmp_path / "t" / "a")
    assert actions.shape == (6, 1) and np.all(np.abs(actions) <= 1)

    _one_line_error(
        mvd("collect", "pendulum_dual", *args, "--views", "beside", "--root", str(tmp_path / "x"), "--repo-id", "t/c"),
        "--views above,beside",
    )
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_the_sampling_actor_is_a_function_of_the_episode_seed(tiny_run):
    env = make_env("pendulum_dual", episode_steps=6)
    try:
        policy = make_policy(str(tiny_run), env)
        a, _ = _rollout(env, policy, 3)
        b, _ = _rollout(env, policy, 3)
        c, _ = _rollout(env, policy, 4)
    finally:
        env.close()
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(UserError, match="cameras above, beside.*the task the model was trained for"):
        check_policy(str(tiny_run), "reacher_blind", ("blind_right", "blind_left"), 64)
    with pytest.raises(UserError, match="--size 64"):
        check_policy(str(tiny_run), "pendulum_dual", ("above", "beside"), 32)


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--policy", "nope"], ["unknown policy 'nope'", "expert", "random", "run or checkpoint folder"]),
        (["--policy", "expert", "--noise", "-0.1"], ["--noise", ">= 0"]),
        (["--policy", "random", "--noise", "0.3"], ["--noise", "random", "--policy expert"]),
        (["--policy", "{folder}"], ["not an mvd checkpoint"]),
        (["--policy", "expert", "--random-segments", "1"], ["--random-segments", "[0, 1)"]),
        (["--policy", "random", "--random-segments", "0.5"], ["--random-segments", "--policy expert"]),
    ],
)
def test_bad_policy_input_is_one_line_and_writes_nothing(tmp_path, mvd, args, needles):
    folder = tmp_path / "not_a_run"
    folder.mkdir()
    args = [a.replace("{folder}", str(folder)) for a in args]
    result = mvd("collect", "pendulum_dual", *args, "--root", str(tmp_path / "root"), "--episode-steps", "5")
    _one_line_error(result, *needles)
    assert not (tmp_path / "root").exists()
