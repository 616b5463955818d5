"""The linear state probe: the ridge can succeed and fail, features follow the view masks, the right
camera wins, `mvd probe` end to end, pretrain's and eval's probe figures, and bad input."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mvd_pipeline.config import load_recipe
from mvd_pipeline.errors import UserError
from mvd_pipeline.models import build_agent
from mvd_pipeline.models.fusion import fuse_categorical_experts, fuse_gaussian_experts
from mvd_pipeline.runs.probe import (
    cross_validated_r2,
    episode_features,
    fit_and_score,
    format_table,
    view_subsets,
)
from mvd_pipeline.runs.ridge import r2_by_group

pytestmark = pytest.mark.slow  # out of make test-fast: models filter whole episodes; mvd probe runs end to end

VIEWS = ["a", "b"]


def _agent(method: str, seed: int = 0):
    torch.manual_seed(seed)
    return build_agent(method, 2, 1, 64, load_recipe("smoke").agent)


def _square_episodes(n: int, length: int, seed: int = 0) -> list[dict]:
    """View a shows a white square whose x position is the state; view b is noise, no state."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pos = rng.uniform(0.05, 0.95, length)
        images = np.zeros((length, 2, 3, 64, 64), np.uint8)
        for t, p in enumerate(pos):
            c = int(round(p * 52)) + 6
            images[t, 0, :, 26:38, c - 6 : c + 6] = 255
        images[:, 1] = rng.integers(0, 256, (length, 3, 64, 64), dtype=np.uint8)
        out.append(
            {
                "images": images,
                "action": rng.uniform(-1, 1, (length, 1)).astype(np.float32),
                "state": pos[:, None].astype(np.float32),
            }
        )
    return out


# ------------------------------------------------------------------------------------------------
# The ridge and R^2


def test_ridge_recovers_a_linear_state_and_fails_on_noise():
    rng = np.random.default_rng(0)
    feats = [rng.normal(size=(60, 30)) for _ in range(8)]
    mix = rng.normal(size=(30, 3))
    linear = [f @ mix + 0.01 * rng.normal(size=(60, 3)) for f in feats]
    groups = [("pair", 2), ("one", 1)]
    r2, ridge = fit_and_score(feats[:6], linear[:6], feats[6:], linear[6:], groups)
    assert min(r2.values()) > 0.99 and ridge.search  # the strength came from the inner search
    noise = [rng.normal(size=(60, 3)) for _ in feats]
    r2, ridge = fit_and_score(feats[:6], noise[:6], feats[6:], noise[6:], groups)
    assert max(r2.values()) < 0.05  # it can fail: nothing to find, about 0 or below
    cv = cross_validated_r2(feats, linear, groups, folds=4)
    assert min(cv.values()) > 0.99
    with pytest.raises(UserError):
        cross_validated_r2(feats[:1], linear[:1], groups)


def test_r2_by_group_sums_over_the_groups_dimensions():
    y = np.array([[0.0, 0.0, 1.0], [2.0, 4.0, 1.0]])
    pred = np.array([[1.0, 0.0, 1.0], [1.0, 4.0, 1.0]])
    r2 = r2_by_group(y, pred, [("two", 2), ("flat", 1)])
    assert r2["two"] == pytest.approx(1 - 2.0 / (2.0 + 8.0))  # SSE 2, SST 2 + 8
    assert np.isnan(r2["flat"])  # no variance to explain
    table = format_table([{"subset": "all", "r2": r2, "mean": 0.8}], [("two", 2), ("flat", 1)])
    assert "n/a" in table and "0.800" in table


def test_a_wrapping_angle_is_probed_as_its_cos_and_sin():
    # Features that know the pose (cos, sin of an angle that winds past +-pi, as the reacher's shoulder):
    # scored raw, the probe would be wrong by 2 pi on every wound step; as cos and sin it is right.
    rng = np.random.default_rng(1)
    angles = [np.cumsum(rng.normal(0.0, 0.3, (80, 1)), 0) + rng.uniform(-3, 3) for _ in range(8)]
    feats = [np.concatenate([np.cos(a), np.sin(a), rng.normal(size=(80, 4))], 1) for a in angles]
    assert max(np.abs(a).max() for a in angles) > 2 * np.pi  # the walk does wind around
    for groups in ([("arm_angles", 1)], [("arm_angles", 1), ("other", 1)]):
        ys = angles if len(groups) == 1 else [np.concatenate([a, f[:, 2:3]], 1) for a, f in zip(angles, feats)]
        r2, _ = fit_and_score(feats[:6], ys[:6], feats[6:], ys[6:], groups)
        assert r2["arm_angles"] > 0.99
        assert cross_validated_r2(feats, ys, groups, folds=4)["arm_angles"] > 0.99
    raw, _ = fit_and_score(feats[:6], angles[:6], feats[6:], angles[6:], [("angle", 1)])  # not an angle group
    assert raw["angle"] < 0.5


# ------------------------------------------------------------------------------------------------
# Features and view masks


def test_features_match_step_by_step_filtering_with_shifted_actions():
    agent = _agent("mvdreaming")
    agent.eval()
    ep = _square_episodes(1, 7)[0]
    feats = episode_features(agent, [ep], VIEWS, view_subsets(VIEWS))
    images = torch.from_numpy(ep["images"])
    for name, present in view_subsets(VIEWS):
        mask = None if present == VIEWS else torch.tensor([[v in present for v in VIEWS]])
        state, prev = agent.initial_state(1), torch.zeros(1, 1)
        for t in range(7):
            state = agent.observe(state, images[t][None], prev, torch.tensor([t == 0]), mask, sample=False)
            prev = torch.from_numpy(ep["action"][t])[None]  # a_{t-1} for the next step
            want = torch.cat([state["deter"], state["stoch"]], -1)[0].numpy()
            np.testing.assert_allclose(feats[name][0][t], want, atol=1e-5)


def test_a_masked_view_leaves_poe_features_alone_and_is_black_for_stacked_models():
    ep = _square_episodes(1, 6, seed=1)[0]
    other = {**ep, "images": ep["images"].copy()}
    other["images"][:, 1] = 255 - other["images"][:, 1]  # only camera b differs
    subsets = view_subsets(VIEWS)
    assert [n for n, _ in subsets] == ["all", "a only", "b only"]

    poe = _agent("mvdreaming")
    f1, f2 = (episode_features(poe, [e], VIEWS, subsets) for e in (ep, other))
    np.testing.assert_allclose(f1["a only"][0], f2["a only"][0], atol=1e-6)  # b is out of the fusion
    assert not np.allclose(f1["all"][0], f2["all"][0], atol=1e-3)
    assert not np.allclose(f1["b only"][0], f2["b only"][0], atol=1e-3)
    assert not np.allclose(f1["all"][0], f1["a only"][0], atol=1e-3)

    stacked = _agent("dreamer")
    black = {**ep, "images": ep["images"].copy()}
    black["images"][:, 1] = 0
    masked = episode_features(stacked, [ep], VIEWS, subsets)["a only"][0]
    np.testing.assert_allclose(masked, episode_features(stacked, [black], VIEWS, subsets[:1])["all"][0], atol=1e-6)


@pytest.mark.parametrize("method", ["mvdreaming", "dreamer"])
def test_the_camera_that_shows_the_state_probes_it_better(method):
    """Even an untrained model's features hold the square's position when camera a is present."""
    eps = _square_episodes(8, 40)
    feats = episode_features(_agent(method), eps, VIEWS, view_subsets(VIEWS))
    states = [e["state"] for e in eps]
    r2 = {
        name: fit_and_score(f[:6], states[:6], f[6:], states[6:], [("pos", 1)])[0]["pos"] for name, f in feats.items()
    }
    # measured 0.33-0.59 over seeds 0-2 with the default (Glorot) init, 0.83-0.88 with PyTorch's; b
    # only (noise) -0.02 to -0.007: random features hold less of the square, and none of the noise
    assert r2["a only"] > 0.3, r2
    assert r2["b only"] < 0.1, r2
    assert r2["a only"] > r2["b only"] + 0.3


@pytest.mark.parametrize("kind", ["fused", "posteriors", "embedding", "pixels"])
@pytest.mark.parametrize("method", ["mvdreaming", "dreamer"])
def test_fused_posteriors_embeddings_and_pixels_hold_the_square_only_where_camera_a_is(method, kind):
    """The fused posterior, each camera's posterior, the encoder alone and the probe's model-free
    reference (pooled pixels), per view subset."""
    eps = _square_episodes(8, 40)
    feats = episode_features(_agent(method), eps, VIEWS, view_subsets(VIEWS), kind=kind)
    states = [e["state"] for e in eps]
    r2 = {
        name: fit_and_score(f[:6], states[:6], f[6:], states[6:], [("pos", 1)])[0]["pos"] for name, f in feats.items()
    }
    width = {"pixels": 3 * 16 * 16}.get(kind)
    if width:  # pixels: the present cameras' pooled frames side by side
        assert [feats[name][0].shape[1] for name in ("all", "a only", "b only")] == [2 * width, width, width]
    assert r2["a only"] > 0.5, r2
    assert r2["b only"] < 0.1, r2


@pytest.mark.parametrize("method", ["mvdreaming", "mvdreamingv2"])
def test_the_posteriors_are_each_cameras_own_and_fuse_into_the_probed_state(method):
    """The posteriors features are h beside every present camera's posterior before the fusion: fusing
    the "all" row's two posteriors with the model's rule gives the fused features and the state's z;
    one camera has one, and there the fused features are that camera's posterior."""
    agent = _agent(method)
    wm = agent.world_model
    eps = _square_episodes(1, 12)
    subsets = view_subsets(VIEWS)
    state = episode_features(agent, eps, VIEWS, subsets)
    posteriors = episode_features(agent, eps, VIEWS, subsets, kind="posteriors")
    fused_rows = episode_features(agent, eps, VIEWS, subsets, kind="fused")
    deter, width = wm.rssm.deter, (posteriors["all"][0].shape[1] - wm.rssm.deter) // 2
    assert [posteriors[name][0].shape[1] for name in ("all", "a only", "b only")] == [deter + 2 * width] + [
        deter + width
    ] * 2
    h, experts = (torch.from_numpy(x) for x in (posteriors["all"][0][:, :deter], posteriors["all"][0][:, deter:]))
    np.testing.assert_allclose(h.numpy(), state["all"][0][:, :deter], atol=1e-6)  # the same filtering pass
    z = torch.from_numpy(state["all"][0][:, deter:])
    experts = experts.reshape(len(h), 2, width)  # (T, camera, stats)
    if method == "mvdreaming":  # Gaussian: (mean, std) per camera; the mode is the fused mean
        fused = torch.cat(fuse_gaussian_experts(*experts.chunk(2, dim=-1)), -1)
        np.testing.assert_allclose(fused[:, : width // 2].numpy(), z.numpy(), atol=1e-5)
    else:  # categorical: class probabilities per camera; the mode is the fused argmax, one-hot
        stoch, classes = wm.config.stoch, wm.config.classes
        fused = fuse_categorical_experts(experts.reshape(len(h), 2, stoch, classes), rule=wm.config.categorical_fusion)
        assert torch.equal(fused.argmax(-1), z.reshape(len(h), stoch, classes).argmax(-1))
        fused = fused.flatten(1)
    np.testing.assert_allclose(fused_rows["all"][0], torch.cat([h, fused], 1).numpy(), atol=1e-5)
    for name in ("a only", "b only"):  # one camera: nothing to fuse
        np.testing.assert_allclose(fused_rows[name][0], posteriors[name][0], atol=1e-5)
    assert not torch.allclose(experts[:, 0], experts[:, 1])  # two cameras, two different posteriors


def test_unknown_probe_features_are_a_one_line_error():
    known = "state, fused, posteriors, embedding, pixels"
    with pytest.raises(UserError, match=f"unknown probe features 'latent'; known: {known}"):
        episode_features(_agent("dreamer"), _square_episodes(1, 4), VIEWS, view_subsets(VIEWS), kind="latent")


# ------------------------------------------------------------------------------------------------
# End to end: pretrain's probe, `mvd probe`, `mvd eval`'s probe, bad input


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    from mvd_pipeline.stages.collect import CollectConfig, collect
    from mvd_pipeline.stages.pretrain import pretrain

    root = tmp_path_factory.mktemp("probe")
    dataset = collect(
        CollectConfig(task="pendulum_dual", episodes=4, repo_id="t/pend", root=root, episode_steps=20, video=False),
        show_progress=False,
    ).path
    recipe = load_recipe(
        "smoke", ["train.steps=4", "train.eval_every=2", "train.log_every=2", "train.device='cpu'", "train.seq_len=8"]
    )
    pretrain(dataset, recipe, root / "run", show_progress=False)
    return dataset, root / "run"


def test_collect_names_the_state_dimensions(tiny):
    from mvd_pipeline.data.metadata import read_info

    feature = read_info(tiny[0])["features"]["observation.state"]
    assert feature["names"] == ["orientation.0", "orientation.1", "velocity.0"]


def test_pretrain_logs_the_probe_in_its_held_out_metrics(tiny):
    rows = [json.loads(line) for line in (tiny[1] / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["split"] == "eval"]
    assert [r["step"] for r in evals] == [2, 4]
    keys = {
        "probe_r2/orientation",
        "probe_r2/velocity",
        "probe_r2/mean",
        "probe_r2/above/orientation",
        "probe_r2/beside/velocity",
        "probe_seconds",
    }
    assert keys <= set(evals[-1])
    assert all(isinstance(evals[-1][k], float) for k in keys)


def test_mvd_probe_prints_the_table_and_writes_json_and_png(tiny, mvd, tmp_path):
    dataset, run = tiny
    result = mvd("probe", str(run), "--dataset", str(dataset), "--quiet")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("view subset"))
    assert lines[header].split()[2:] == ["orientation", "velocity", "mean"]
    assert [line.split()[0] for line in lines[header + 1 : header + 4]] == ["all", "above", "beside"]
    summary = json.loads((run / "probe" / "pend.json").read_text())
    assert [r["subset"] for r in summary["subsets"]] == ["all", "above only", "beside only"]
    assert summary["groups"] == [{"name": "orientation", "size": 2}, {"name": "velocity", "size": 1}]
    split = summary["split"]
    assert "the run's own split" in split["source"] and len(split["score_episodes"]) == 1
    assert not set(split["fit_episodes"]) & set(split["score_episodes"])
    png = run / "probe" / "pend.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert not list((run / "probe").glob(".*tmp*"))  # nothing half-written left behind

    # the CLI's figure equals pretrain's last held-out probe (same checkpoint, split and episodes)
    last = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()][-1]
    assert summary["subsets"][0]["r2"]["orientation"] == pytest.approx(last["probe_r2/orientation"], abs=1e-6)

    other = mvd(
        "probe",
        str(run),
        "--dataset",
        str(dataset),
        "--episodes",
        "3",
        "--quiet",
        "--json",
        str(tmp_path / "p.json"),
        "--plot",
        str(tmp_path / "p.png"),
    )
    assert other.returncode == 0, other.stderr
    split = json.loads((tmp_path / "p.json").read_text())["split"]
    assert len(split["fit_episodes"]) + len(split["score_episodes"]) == 3 and (tmp_path / "p.png").is_file()

    for kind, header, described in (
        ("pixels", "pooled pixels (no model)", "average-pooled to 16 x 16"),
        ("posteriors", "unfused posteriors", "own posterior before the fusion"),
        ("fused", "fused posterior (before its mode)", "fused posterior before its mode is taken"),
    ):
        probed = mvd(
            "probe",
            str(run),
            "--dataset",
            str(dataset),
            "--features",
            kind,
            "--quiet",
            "--json",
            str(tmp_path / "x.json"),
        )
        assert probed.returncode == 0, probed.stderr
        assert header in probed.stdout.splitlines()[0]
        assert described in json.loads((tmp_path / "x.json").read_text())["features"]


def test_mvd_probe_scores_every_episode_of_a_dataset_new_to_the_run(tiny, mvd, tmp_path):
    """No episode is held out from the run, so all are scored: each by a ridge fit on the others."""
    from mvd_pipeline.data.cache import EpisodeCache
    from mvd_pipeline.data.metadata import read_info
    from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint
    from mvd_pipeline.runs.probe import dataset_state_groups, read_states
    from mvd_pipeline.stages.collect import CollectConfig, collect

    config = CollectConfig(
        task="pendulum_dual", episodes=3, repo_id="t/new", root=tmp_path, seed=7, video=False, episode_steps=20
    )
    other = collect(config, show_progress=False).path
    out = tmp_path / "new.json"
    result = mvd("probe", str(tiny[1]), "--dataset", str(other), "--quiet", "--json", str(out))
    assert result.returncode == 0, result.stderr
    assert "3 episodes (60 steps), 3-fold cross-validation" in result.stdout
    summary = json.loads(out.read_text())
    split = summary["split"]
    assert (split["fit_episodes"], split["score_episodes"], split["folds"]) == ([], [0, 1, 2], 3)
    assert "every episode is new to it" in split["source"]

    agent = agent_from_checkpoint(load_checkpoint(tiny[1]))
    views = summary["views"]
    cache = EpisodeCache.load_or_build(other, views=views, image_size=agent.image_size, progress=False)
    episodes = [{k: cache.episode(e)[k] for k in ("images", "action")} for e in range(3)]
    feats = episode_features(agent, episodes, views, view_subsets(views))["all"]
    states = read_states(other, range(3))
    expected = cross_validated_r2(feats, [states[e] for e in range(3)], dataset_state_groups(read_info(other)), 3)
    assert summary["subsets"][0]["r2"] == pytest.approx(expected, abs=1e-6)

    fewer = mvd("probe", str(tiny[1]), "--dataset", str(other), "--episodes", "2", "--quiet", "--json", str(out))
    assert fewer.returncode == 0, fewer.stderr
    assert "2 episodes (40 steps), 2-fold cross-validation" in fewer.stdout
    assert json.loads(out.read_text())["split"]["folds"] == 2


def test_eval_json_carries_the_probe(tiny):
    from mvd_pipeline.stages.evaluate import evaluate

    result = evaluate(tiny[1], "pendulum_dual", episodes=2, episode_steps=8)
    assert set(result.probe_r2) == {"orientation", "velocity", "mean"} and "2-fold" in result.probe_note
    assert set(result.to_dict()["probe_r2"]) == {"orientation", "velocity", "mean"}
    one = evaluate(tiny[1], "pendulum_dual", episodes=1, episode_steps=4)
    assert one.probe_r2 is None and "skipped" in one.probe_note
    off = evaluate(tiny[1], "pendulum_dual", episodes=2, episode_steps=4, probe=False)
    assert off.probe_r2 is None


def test_bad_input_is_one_line_and_writes_nothing(tiny, tmp_path):
    from typer.testing import CliRunner

    from mvd_pipeline.cli import app

    dataset, run = tiny
    stateless = tmp_path / "t" / "nostate"
    shutil.copytree(dataset, stateless)
    info = json.loads((stateless / "meta" / "info.json").read_text())
    del info["features"]["observation.state"]
    (stateless / "meta" / "info.json").write_text(json.dumps(info))
    cameras = tmp_path / "t" / "cams"
    shutil.copytree(dataset, cameras)
    info = json.loads((cameras / "meta" / "info.json").read_text())
    info["features"]["observation.images.front"] = info["features"].pop("observation.images.beside")
    (cameras / "meta" / "info.json").write_text(json.dumps(info))
    out = ["--json", str(tmp_path / "o" / "p.json"), "--plot", str(tmp_path / "o" / "p.png"), "--quiet"]
    for args, needle in (
        ([str(tmp_path), "--dataset", str(dataset)], "not an mvd checkpoint"),
        ([str(run), "--dataset", str(stateless)], "observation.state"),
        ([str(run), "--dataset", str(cameras)], "no camera 'beside'"),
        ([str(run), "--dataset", str(dataset), "--episodes", "1"], "at least 2"),
        ([str(run), "--dataset", str(dataset), "--features", "latent"], "unknown --features 'latent'"),
    ):
        result = CliRunner().invoke(app, ["probe", *args, *out])  # in-process: the same typer app, faster
        assert result.exit_code == 2, (args, result.output[-2000:])
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], result.stderr
    assert not (tmp_path / "o").exists()
