"""`mvd diagnose`: each diagnostic against what the simulator really gave, on a tiny reacher run.

A "still" copy of the run has its actor's, reward head's and critic's last layers set to constants
(action 0: the arm never moves; reward HEAD and value VALUE everywhere), so every figure a diagnostic
reports can be computed here independently: the real rewards by replaying the same actions in a
fresh environment, the model's by arithmetic.
"""

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from mvd_pipeline.cli import app
from mvd_pipeline.envs import make_env
from mvd_pipeline.runs.checkpoint import latest_checkpoint, load_checkpoint
from mvd_pipeline.runs.probe import json_safe
from mvd_pipeline.stages.diagnose import RANDOM_STEPS, UNREWARDED, diagnose, format_report
from mvd_pipeline.stages.evaluate import EVAL_SEED
from mvd_pipeline.stages.policies import make_policy

pytestmark = pytest.mark.slow  # out of make test-fast: a run is trained and its diagnostics play episodes

TASK, VIEWS, SIZE = "reacher_blind", ["blind_right", "blind_left"], 32
HEAD, VALUE = 0.75, 2.5  # the still model's reward head and critic


def _set_last_layer(model: dict, prefix: str, bias: float) -> None:
    """The last Linear of the MLP at `prefix`: weights 0, bias `bias` (its output is that constant)."""
    last = max(int(m.group(1)) for k in model if (m := re.fullmatch(re.escape(prefix) + r"\.(\d+)\.weight", k)))
    model[f"{prefix}.{last}.weight"].zero_()
    model[f"{prefix}.{last}.bias"].fill_(bias)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path, Path]:
    from mvd_pipeline.config import load_recipe
    from mvd_pipeline.stages.collect import CollectConfig, collect
    from mvd_pipeline.stages.pretrain import pretrain

    root = tmp_path_factory.mktemp("diagnose")
    config = CollectConfig(
        task=TASK, episodes=2, repo_id="t/reach", root=root, episode_steps=16, video=False, size=SIZE, policy="expert"
    )
    dataset = collect(config, show_progress=False).path
    # a third episode by another policy: the provenance each collection writes labels the episodes
    collect(dataclasses.replace(config, episodes=1, policy="random"), show_progress=False)
    recipe = load_recipe("smoke", ["train.steps=2", "train.device='cpu'", "train.seq_len=8", "train.eval_every=2"])
    pretrain(dataset, recipe, root / "run", show_progress=False)
    still = root / "still"
    shutil.copytree(root / "run" / "checkpoints", still / "checkpoints")
    weights = latest_checkpoint(still) / "model.safetensors"
    model = load_file(weights)
    _set_last_layer(model, "behavior.actor.net", 0.0)
    _set_last_layer(model, "behavior.critic.net", VALUE)
    for head in {
        k.rsplit(".", 2)[0] for k in model if re.match(r"world_model\.(reward_head|extra_reward_heads\.\d+)\.", k)
    }:
        _set_last_layer(model, head, HEAD)
    save_file(model, weights)
    return dataset, root / "run", still


def _env(steps: int):
    return make_env(TASK, size=SIZE, views=VIEWS, episode_steps=steps)


def _replay(env, seed: int, choose) -> tuple[list[float], dict]:
    """The real rewards of an episode whose actions choose(t, observation) gives; the simulator's finger and
    target at the reset."""
    observation = env.reset(seed=seed)
    geom = env._physics.named.data.geom_xpos
    at_reset = {"finger": geom["finger"][:2].copy(), "target": geom["target"][:2].copy()}
    rewards = []
    for t in range(env.episode_steps):
        observation = env.step(choose(t, observation))
        rewards.append(observation.reward)
    return rewards, at_reset


def _still(t, observation):
    return np.zeros(2, np.float32)


def test_reach_truth_is_the_real_reward_of_the_expert_steps_and_the_model_reads_its_head(runs):
    horizon = 12
    result = diagnose(runs[2], TASK, "reach", 2, horizon=horizon)
    assert result["seeds"] == [EVAL_SEED, EVAL_SEED + 1]
    env = _env(RANDOM_STEPS + horizon + 1)
    rng, expert = np.random.default_rng(0), make_policy("expert", env)  # the diagnostic's random stream

    def choose(t, observation):
        return rng.uniform(-1, 1, 2).astype(np.float32) if t < RANDOM_STEPS else expert.act(observation)

    for row in result["rows"]:
        rewards, at_reset = _replay(env, row["seed"], choose)
        assert row["truth"] == rewards[RANDOM_STEPS : RANDOM_STEPS + horizon]
        assert row["target_distance"] == pytest.approx(np.linalg.norm(at_reset["target"]), abs=1e-5)
        assert row["far"] == (row["target_distance"] >= 0.1)
        for key in ("posterior", "open_loop", "actor"):
            assert row[key] == pytest.approx([HEAD] * horizon)
    env.close()
    assert sum(sum(row["truth"]) for row in result["rows"]) > 0  # the expert did arrive: not a vacuous check
    assert result["sums"]["truth"] == pytest.approx(np.mean([sum(row["truth"]) for row in result["rows"]]))
    assert result["sums"]["open_loop"] == pytest.approx(HEAD * horizon)
    assert "sums: truth" in format_report(result)


def test_plan_sets_the_real_rewards_beside_the_models_sums_and_returns(runs):
    horizon = 12
    result = diagnose(runs[2], TASK, "plan", 2, horizon=horizon)
    gamma = load_checkpoint(runs[2]).agent_description["config"]["behavior"]["discount"]
    model_return = HEAD * sum(gamma**i for i in range(horizon)) + gamma**horizon * VALUE
    env = _env(horizon)
    expert = make_policy("expert", env)
    for row in result["rows"]:
        assert row["real_expert"] == pytest.approx(sum(_replay(env, row["seed"], lambda t, o: expert.act(o))[0]))
        assert row["real_actor"] == pytest.approx(sum(_replay(env, row["seed"], _still)[0]))
        assert row["model_sum_expert"] == pytest.approx(HEAD * horizon)
        assert row["model_sum_actor"] == pytest.approx(HEAD * horizon)
        assert row["model_return_expert"] == pytest.approx(model_return, rel=1e-5)
        assert row["model_return_actor"] == pytest.approx(model_return, rel=1e-5)
        assert row["value_start"] == pytest.approx(VALUE)
    env.close()
    assert max(row["real_expert"] for row in result["rows"]) > 0
    assert sum(m["seeds"] for m in result["means"].values()) == 2 and set(result["means"]) == {"near", "far"}


def test_parked_on_an_actor_that_never_moves_reports_no_real_reward_and_the_fooled_head(runs):
    steps = 10
    result = diagnose(runs[2], TASK, "parked", 2, steps=steps)
    assert result["window"] == steps // 2
    env = _env(steps)
    for row in result["rows"]:
        rewards, _ = _replay(env, row["seed"], _still)
        assert row["true"] == pytest.approx(np.mean(rewards[steps // 2 - 1 : steps - 1]))
        assert row["true"] == 0.0  # the arm stays where it started, off the target
        assert row["predicted"] == pytest.approx(HEAD)
    env.close()
    assert result["unrewarded"] == {"below": UNREWARDED, "seeds": 2, "predicted": pytest.approx(HEAD)}


def test_imagination_sums_real_and_predicted_reward_per_window_for_the_expert_and_the_actor(runs):
    steps, horizon = 12, 4
    result = diagnose(
        runs[2],
        TASK,
        "imagination",
        1,
        first_seed=3,
        steps=steps,
        horizon=horizon,
        policy="expert",
        random_segments=0.5,
    )
    assert result["seeds"] == [3] and result["windows"] == 2 and [r["start"] for r in result["rows"]] == [0, 4]
    env = _env(steps)
    expert = make_policy("expert", env, random_segments=0.5)
    expert.reset(3)
    rewards, _ = _replay(env, 3, lambda t, o: expert.act(o))
    env.close()
    assert [r["real"] for r in result["rows"]] == pytest.approx([sum(rewards[0:4]), sum(rewards[4:8])])
    assert all(
        r["open_loop"] == pytest.approx(HEAD * horizon) and r["actor"] == pytest.approx(HEAD * horizon)
        for r in result["rows"]
    )
    assert result["open_loop_mae"] == pytest.approx(np.mean([abs(HEAD * horizon - r["real"]) for r in result["rows"]]))
    actor = diagnose(runs[2], TASK, "imagination", 1, steps=steps, horizon=horizon)
    assert actor["policy"] == "actor" and actor["real"] == 0.0  # the still actor earns nothing


def test_finger_reads_where_the_simulator_puts_finger_and_target(runs):
    result = diagnose(runs[2], TASK, "finger", 2, steps=12)
    assert result["last_steps"] == 12
    env = _env(12)
    for row in result["rows"]:
        rewards, at_reset = _replay(env, row["seed"], _still)
        assert row["return"] == pytest.approx(sum(rewards))
        assert row["target"] == pytest.approx(at_reset["target"].tolist(), abs=1e-5)
        assert row["finger"] == pytest.approx(at_reset["finger"].tolist(), abs=1e-5)  # it never moved
        assert row["spread"] == pytest.approx(0.0, abs=1e-6)
        assert row["distance"] == pytest.approx(np.linalg.norm(at_reset["finger"] - at_reset["target"]), abs=1e-5)
    env.close()


def test_reward_targets_compares_the_head_with_the_reward_of_arriving(runs):
    from mvd_pipeline.data.cache import EpisodeCache

    dataset, _, still = runs
    result = diagnose(still, TASK, "reward-targets", dataset=str(dataset))
    cache = EpisodeCache.load_or_build(dataset, views=VIEWS, image_size=SIZE, progress=False)
    received = np.concatenate([cache.episode(e)["reward"][:-1] for e in range(cache.num_episodes)])
    assert result["episodes"] == 3 and result["frames"] == len(received) == 3 * 15
    assert result["true"] == pytest.approx(received.mean())
    assert result["predicted"] == pytest.approx(HEAD)
    assert result["mse"] == pytest.approx(((received - HEAD) ** 2).mean())
    assert result["mean_predictor_mse"] == pytest.approx(received.var())
    assert [e["policy"] for e in result["per_episode"]] == ["expert", "expert", "random"]
    far = result["targets"]["far"]["frames"]
    assert far + result["targets"]["near"]["frames"] == result["frames"]
    assert sum(b["frames"] for b in result["far_by_finger_distance"]) == far
    assert json.loads(json.dumps(json_safe(result), allow_nan=False))["corr"] is None  # a constant head: no corr


def test_the_command_prints_the_table_and_writes_the_whole_result_atomically(runs, tmp_path):
    out = tmp_path / "o" / "parked.json"
    out.parent.mkdir()
    out.write_text("old")
    args = ["diagnose", str(runs[1]), "--task", TASK, "--what", "parked", "--seeds", "2", "--steps", "6"]
    result = CliRunner().invoke(app, [*args, "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("parked: mvdreamingv2 step 2") and f"summary {out}" in result.stdout
    written = json.loads(out.read_text())
    assert [p.name for p in out.parent.iterdir()] == ["parked.json"]  # no temp file left beside it
    # complete: the same as the function's result (torch is seeded, so a rerun agrees)
    again = diagnose(runs[1], TASK, "parked", 2, steps=6)
    assert written == json.loads(json.dumps(json_safe(again)))
    assert len(written["rows"]) == 2 and written["settings"] == {"steps": 6}


def test_bad_input_is_one_line_exit_2_and_writes_nothing(runs, tmp_path):
    dataset, run, _ = runs
    out = ["--json", str(tmp_path / "o" / "d.json")]
    for args, needle in (
        ([str(run), "--task", TASK, "--what", "teleport"], "unknown --what 'teleport'"),
        ([str(tmp_path / "nothing"), "--task", TASK, "--what", "reach"], "not an mvd checkpoint or run"),
        ([str(run), "--task", "pendulum_dual", "--what", "parked"], "task 'pendulum_dual' has no camera 'blind_right'"),
        ([str(run), "--task", "pendulum_dual", "--what", "finger"], "needs a reacher task"),
        ([str(run), "--task", TASK, "--what", "reach", "--dataset", str(dataset)], "--dataset does not apply"),
        ([str(run), "--task", TASK, "--what", "reward-targets"], "needs --dataset"),
        ([str(run), "--task", TASK, "--what", "imagination", "--random-segments", "0.5"], "apply to --policy expert"),
        ([str(run), "--task", TASK, "--what", "imagination", "--steps", "4", "--horizon", "4"], "must exceed"),
        ([str(run), "--task", TASK, "--what", "plan", "--seeds", "0"], "--seeds must be at least 1"),
    ):
        result = CliRunner().invoke(app, ["diagnose", *args, *out])
        assert result.exit_code == 2, (args, result.output[-2000:])
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (needle, result.stderr)
    assert not (tmp_path / "o").exists()
