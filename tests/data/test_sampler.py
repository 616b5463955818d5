"""The episode cache and the sequence sampler, against real LeRobot datasets.

Hand-made datasets (written with lerobot's own `LeRobotDataset.create`/`add_frame`/`save_episode`/
`finalize`) carry their identity in every value: in episode e, row t has action (100 e + t, -t),
`next.reward` 1000 e + t + 0.5, and images whose pixels are t (channel 0) and e (channel 1). So any
sampled step says exactly which row it came from, and the time alignment can be checked exactly.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import mvd_pipeline.data.cache as cache_mod
from mvd_pipeline.data.cache import EpisodeCache, split_episodes
from mvd_pipeline.data.episodes import EpisodeRecord
from mvd_pipeline.data.features import dataset_features, image_key
from mvd_pipeline.data.hub import open_dataset
from mvd_pipeline.data.sampler import SequenceSampler, time_one_batch
from mvd_pipeline.errors import UserError

pytestmark = pytest.mark.slow  # out of make test-fast: datasets are collected and decoded through lerobot

REPO = Path(__file__).resolve().parents[2]
# the hand-made dataset has a 3-step episode on purpose: samplers with T > 3 leave it out, with a warning
SHORT_EPISODE = pytest.mark.filterwarnings("ignore:1 of 5 episodes are shorter:UserWarning")
VIEWS = ["left", "right"]


# ------------------------------------------------------------------------------------------------
# Hand-made datasets


def _frame(e: int, t: int, length: int, size, action_dim: int, terminal_rows: dict) -> dict:
    h, w = (size, size) if isinstance(size, int) else size
    left = np.zeros((h, w, 3), np.uint8)
    left[..., 0], left[..., 1], left[..., 2] = t, e, 7
    right = np.full((h, w, 3), 255 - t, np.uint8)
    action = np.array([100 * e + t, -t, 0.25][:action_dim], np.float32)
    terminated = terminal_rows.get(e) == t
    last = t == length - 1
    return {
        image_key("left"): left,
        image_key("right"): right,
        "observation.state": np.array([t], np.float32),
        "action": action,
        "next.reward": np.array([1000 * e + t + 0.5], np.float32),
        "next.done": np.array([last or terminated]),
        "next.truncated": np.array([last and not terminated]),
        "task": "hand-made",
    }


def _features(size, action_dim: int, video: bool) -> dict:
    features = dataset_features(VIEWS, 16, state_dim=1, action_dim=action_dim, use_videos=video)
    h, w = (size, size) if isinstance(size, int) else size
    for v in VIEWS:
        features[image_key(v)]["shape"] = (h, w, 3)
    return features


def make_dataset(
    path: Path,
    lengths,
    *,
    first_episode: int = 0,
    size=16,
    action_dim: int = 2,
    video: bool = False,
    terminal_rows: dict | None = None,
) -> Path:
    """Write (or extend, if it exists) a hand-made dataset through lerobot's own API."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if (path / "meta" / "info.json").is_file():
        ds = LeRobotDataset.resume("hand/made", root=path)
    else:
        ds = LeRobotDataset.create(
            "hand/made", fps=10, features=_features(size, action_dim, video), root=path, use_videos=video
        )
    for i, length in enumerate(lengths):
        e = first_episode + i
        for t in range(length):
            ds.add_frame(_frame(e, t, length, size, action_dim, terminal_rows or {}))
        ds.save_episode()
    ds.finalize()
    return path


def expected_step(e: int, g: int, action_dim: int = 2) -> tuple[np.ndarray, float]:
    """What the model must see at frame g of episode e: a_{g-1} and r_g (zeros at g = 0)."""
    if g == 0:
        return np.zeros(action_dim, np.float32), 0.0
    return np.array([100 * e + g - 1, -(g - 1), 0.25][:action_dim], np.float32), 1000 * e + g - 1 + 0.5


@pytest.fixture(scope="module")
def handmade(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("hand") / "made", [12, 7, 20, 3, 5], terminal_rows={2: 9})


@pytest.fixture(scope="module")
def handmade_cache(handmade) -> EpisodeCache:
    return EpisodeCache.load_or_build(handmade, image_size=16, progress=False)


def _count_decodes(monkeypatch) -> list[int]:
    seen: list[int] = []
    original = cache_mod.EpisodeReader.read

    def read(self, ep):
        seen.append(ep)
        return original(self, ep)

    monkeypatch.setattr(cache_mod.EpisodeReader, "read", read)
    return seen


# ------------------------------------------------------------------------------------------------
# Collected (simulator) datasets: one of each storage, shared by the tests of this module


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    from mvd_pipeline.stages.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("collected")
    paths = {}
    for video in (False, True):
        cfg = CollectConfig(
            task="pendulum_dual",
            episodes=2,
            repo_id=f"t/{'video' if video else 'png'}",
            root=root,
            episode_steps=20,
            video=video,
            seed=5,
        )
        paths[video] = collect(cfg, show_progress=False).path
    return paths


# ------------------------------------------------------------------------------------------------
# The cache


def test_cache_layout_and_metadata(handmade_cache):
    c = handmade_cache
    assert c.views == VIEWS and c.action_dim == 2 and c.image_size == 16
    assert c.num_episodes == 5 and c.num_frames == 47
    assert c.episode_lengths.tolist() == [12, 7, 20, 3, 5]
    assert c.episode_starts.tolist() == [0, 12, 19, 39, 42]
    assert c.images.shape == (47, 2, 3, 16, 16) and c.images.dtype == np.uint8
    assert isinstance(c.images, np.memmap)
    manifest = json.loads((c.directory / "manifest.json").read_text())
    assert manifest["num_frames"] == 47 and len(manifest["episodes"]) == 5
    assert c.directory.parent.name == ".made.mvd-cache"  # beside the dataset, the writer's sidecar name
    # rows are stored unshifted, in LeRobot's convention
    ep2 = c.episode(2)
    assert ep2["action"][:, 0].tolist() == [200 + t for t in range(20)]
    assert ep2["reward"].tolist() == [2000 + t + 0.5 for t in range(20)]
    assert (ep2["images"][:, 0, 0] == np.arange(20)[:, None, None]).all()


def test_png_images_in_the_cache_equal_the_simulator_frames_exactly(pendulum):
    from mvd_pipeline.envs import make_env
    from mvd_pipeline.stages.policies import RandomPolicy
    from mvd_pipeline.stages.rollout import play_episode

    c = EpisodeCache.load_or_build(pendulum[False], progress=False)
    env = make_env("pendulum_dual", episode_steps=20)
    for e in range(2):
        record = play_episode(env, RandomPolicy(env), seed=5 + e)
        cached = c.episode(e)
        for j, view in enumerate(c.views):
            np.testing.assert_array_equal(cached["images"][:, j], record.images[view].transpose(0, 3, 1, 2))
        np.testing.assert_array_equal(cached["action"], record.action.reshape(len(record), -1))
        np.testing.assert_array_equal(cached["reward"], record.reward)


def test_video_frames_in_the_cache_equal_lerobots_own_decoding(pendulum):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    c = EpisodeCache.load_or_build(pendulum[True], progress=False)
    ds = LeRobotDataset("t/video", root=pendulum[True])
    for row in (0, 7, 19, 20, 39):
        item = ds[row]
        for j, view in enumerate(c.views):
            ref = (item[image_key(view)] * 255).round().to(torch.uint8).numpy()
            np.testing.assert_array_equal(c.images[row, j], ref)
        assert float(item["action"]) == c.actions[row, 0]  # a 1-dim action: lerobot's scalar column


def test_reopening_decodes_nothing(handmade, handmade_cache, monkeypatch):
    seen = _count_decodes(monkeypatch)
    again = EpisodeCache.load_or_build(handmade, image_size=16, progress=False)
    assert seen == [] and again.directory == handmade_cache.directory


def test_cache_extends_when_episodes_are_added_decoding_only_the_new_ones(tmp_path, monkeypatch):
    path = make_dataset(tmp_path / "grow", [6, 8])
    first = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    before = first.images[:14].copy()
    make_dataset(path, [9, 5], first_episode=2)  # lerobot's resume: two more episodes
    seen = _count_decodes(monkeypatch)
    grown = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert seen == [2, 3]
    assert grown.directory == first.directory
    assert grown.episode_lengths.tolist() == [6, 8, 9, 5]
    np.testing.assert_array_equal(grown.images[:14], before)
    assert grown.episode(3)["action"][:, 0].tolist() == [300 + t for t in range(5)]


def test_cache_extends_when_collect_appends(pendulum, tmp_path, monkeypatch):
    from mvd_pipeline.stages.collect import CollectConfig, collect

    root = tmp_path / "root"
    shutil.copytree(pendulum[False], root / "t" / "png")
    c = EpisodeCache.load_or_build(root / "t" / "png", progress=False)
    collect(
        CollectConfig(
            task="pendulum_dual", episodes=1, repo_id="t/png", root=root, episode_steps=20, video=False, seed=5
        ),
        show_progress=False,
    )
    seen = _count_decodes(monkeypatch)
    grown = EpisodeCache.load_or_build(root / "t" / "png", progress=False)
    assert seen == [2] and grown.num_episodes == 3 and grown.directory == c.directory


def test_cache_rebuilds_when_the_dataset_changes(tmp_path, monkeypatch):
    path = make_dataset(tmp_path / "ds", [6, 8])
    old = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert old.actions[0, 0] == 0
    shutil.rmtree(path)
    make_dataset(path, [6, 8], first_episode=4)  # same shape, other content
    seen = _count_decodes(monkeypatch)
    new = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert seen == [0, 1]
    assert new.actions[0, 0] == 400 and new.num_frames == 14
    assert not list(new.directory.parent.glob("*.building-*"))


def test_views_subset_and_order_make_their_own_cache(handmade, handmade_cache):
    c = EpisodeCache.load_or_build(handmade, views=["right"], image_size=16, progress=False)
    assert c.views == ["right"] and c.images.shape[1] == 1
    assert c.directory != handmade_cache.directory
    np.testing.assert_array_equal(c.images[:, 0], handmade_cache.images[:, 1])
    swapped = EpisodeCache.load_or_build(handmade, views=["right", "left"], image_size=16, progress=False)
    np.testing.assert_array_equal(swapped.images[:, 1], handmade_cache.images[:, 0])


def test_images_are_resized_to_the_model_size_and_it_says_so(pendulum, capsys):
    import cv2

    c = EpisodeCache.load_or_build(pendulum[False], image_size=32, progress=False)
    err = capsys.readouterr().err
    assert "resizing" in err and "64x64 to 32x32" in err
    full = EpisodeCache.load_or_build(pendulum[False], progress=False)
    frame = full.images[3, 1].transpose(1, 2, 0)
    np.testing.assert_array_equal(
        c.images[3, 1].transpose(1, 2, 0), cv2.resize(frame, (32, 32), interpolation=cv2.INTER_AREA)
    )


def test_non_square_frames_are_centre_cropped(tmp_path):
    path = make_dataset(tmp_path / "wide", [4], size=(24, 16))
    c = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert c.images.shape == (4, 2, 3, 16, 16)
    assert (c.images[:, 0, 0] == np.arange(4)[:, None, None]).all()


def test_append_episode_reaches_the_sampler_and_is_recognised_once_written(tmp_path, monkeypatch):
    path = make_dataset(tmp_path / "online", [8, 8])
    c = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    frames = [_frame(2, t, 10, 16, 2, {}) for t in range(10)]
    record = EpisodeRecord(
        images={v: np.stack([f[image_key(v)] for f in frames]) for v in VIEWS},
        state=np.stack([f["observation.state"] for f in frames]),
        action=np.stack([f["action"] for f in frames]),
        reward=np.concatenate([f["next.reward"] for f in frames]),
        done=np.concatenate([f["next.done"] for f in frames]),
        truncated=np.concatenate([f["next.truncated"] for f in frames]),
    )
    with SequenceSampler(c, batch_size=8, seq_len=6, seed=0, prefetch=2) as sampler:
        assert sampler.num_valid_starts == 3 + 3
        sampler.sample()
        assert c.append_episode(record) == 2
        seen_new = False
        for _ in range(20):  # the running sampler (and its prefetch thread) picks the new episode up
            batch = sampler.sample()
            seen_new |= bool((batch["episode_index"] == 2).any())
        assert seen_new and sampler.num_valid_starts == 3 + 3 + 5
    only_new = SequenceSampler(c, batch_size=4, seq_len=6, seed=1, prefetch=0, episodes=[2]).sample()
    _check_batch(only_new)
    # once the dataset holds the same episode, reopening keeps it without decoding it
    make_dataset(path, [10], first_episode=2)
    seen = _count_decodes(monkeypatch)
    again = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert seen == [] and again.num_episodes == 3
    manifest = json.loads((again.directory / "manifest.json").read_text())
    assert [e["source"] for e in manifest["episodes"]] == ["dataset"] * 3


def test_appended_episode_the_dataset_never_got_is_dropped_on_reopen(tmp_path, monkeypatch):
    path = make_dataset(tmp_path / "lost", [8, 8])
    c = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    ep = c.episode(0)
    record = EpisodeRecord(
        images={v: ep["images"][:, j].transpose(0, 2, 3, 1) for j, v in enumerate(VIEWS)},
        state=np.zeros((8, 1), np.float32),
        action=ep["action"] + 1,
        reward=ep["reward"],
        done=ep["done"],
        truncated=ep["truncated"],
    )
    c.append_episode(record)
    assert c.num_episodes == 3
    make_dataset(path, [8], first_episode=2)  # the dataset got a different third episode
    seen = _count_decodes(monkeypatch)
    again = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert seen == [2] and again.episode(2)["action"][0, 0] == 200


def test_a_kill_mid_build_never_leaves_a_cache_that_looks_complete(tmp_path):
    path = make_dataset(tmp_path / "killed", [5] * 6)
    script = textwrap.dedent(f"""
        import sys, time
        import mvd_pipeline.data.cache as m
        original = m.EpisodeReader.read
        def slow(self, ep):
            if ep == 3:
                print("mid", flush=True)
                time.sleep(60)
            return original(self, ep)
        m.EpisodeReader.read = slow
        m.EpisodeCache.load_or_build({str(path)!r}, image_size=16, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == "mid"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    base = cache_mod.sidecar(path, "cache")
    complete = [
        d
        for d in base.iterdir()
        if d.is_dir() and EpisodeCache._read_manifest(d) is not None and ".building-" not in d.name
    ]
    assert complete == []
    c = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert c.num_episodes == 6 and c.episode(5)["action"][:, 0].tolist() == [500 + t for t in range(5)]
    assert not list(base.glob("*.building-*"))


# ------------------------------------------------------------------------------------------------
# The sampler


def _check_batch(batch: dict, action_dim: int = 2) -> None:
    """Every step of every window is the row the model must see, in the model's time convention."""
    images = batch["images"].numpy()
    b, t = batch["is_first"].shape
    for i in range(b):
        e = int(batch["episode_index"][i])
        frames = batch["frame_index"][i].numpy()
        assert (np.diff(frames) == 1).all()
        for k in range(t):
            g = int(frames[k])
            assert (images[i, k, 0, 0] == g).all() and (images[i, k, 0, 1] == e).all()  # x_t, view "left"
            assert (images[i, k, 1] == 255 - g).all()  # view "right"
            action, reward = expected_step(e, g, action_dim)
            np.testing.assert_array_equal(batch["action"][i, k].numpy(), action)
            assert float(batch["reward"][i, k]) == reward
            assert bool(batch["is_first"][i, k]) == (g == 0)
            assert bool(batch["is_terminal"][i, k]) == (e == 2 and g == 10)  # row 9 of episode 2 terminated


@SHORT_EPISODE
def test_batch_shapes_and_dtypes(handmade_cache):
    batch = SequenceSampler(handmade_cache, batch_size=3, seq_len=4, prefetch=0, view_mask=True).sample()
    assert batch["images"].shape == (3, 4, 2, 3, 16, 16) and batch["images"].dtype == torch.uint8
    assert batch["action"].shape == (3, 4, 2) and batch["action"].dtype == torch.float32
    assert batch["reward"].shape == (3, 4) and batch["reward"].dtype == torch.float32
    assert batch["is_first"].dtype == torch.bool and batch["is_terminal"].dtype == torch.bool
    assert batch["view_mask"].shape == (3, 4, 2) and bool(batch["view_mask"].all())


@SHORT_EPISODE
def test_time_alignment_against_a_hand_made_dataset(handmade_cache):
    """action[t] = row[t-1].action, reward[t] = row[t-1].next.reward, also at a window's first step."""
    sampler = SequenceSampler(handmade_cache, batch_size=32, seq_len=5, seed=3, prefetch=2)
    starts_seen = set()
    with sampler:
        held = [sampler.sample() for _ in range(10)]  # all held at once: recycled buffers must not
        slices = [sampler.sample()["images"][:, :2] for _ in range(5)]  # overwrite any of them
        copies = [x.clone() for x in slices]
        for _ in range(30):
            _check_batch(sampler.sample())
        assert 0 < len(sampler._pool) <= sampler.prefetch + 4  # buffers were recycled, not grown
        for batch in held:
            _check_batch(batch)
            starts_seen |= {int(f) for f in batch["frame_index"][:, 0]}
        assert all(torch.equal(x, c) for x, c in zip(slices, copies))
    assert 0 in starts_seen and max(starts_seen) > 5  # windows at and away from episode starts


def test_windows_never_cross_episodes_and_starts_are_uniform(handmade_cache):
    from scipy.stats import chisquare

    seq_len = 5
    with pytest.warns(UserWarning, match="1 of 5 episodes are shorter"):
        sampler = SequenceSampler(handmade_cache, batch_size=256, seq_len=seq_len, seed=11, prefetch=2)
    lengths = handmade_cache.episode_lengths
    valid = [(e, s) for e in range(5) for s in range(lengths[e] - seq_len + 1)]
    assert sampler.num_valid_starts == len(valid) == 8 + 3 + 16 + 0 + 1
    counts = dict.fromkeys(valid, 0)
    with sampler:
        for _ in range(60):
            batch = sampler.sample()
            frames = batch["frame_index"].numpy()
            left = batch["images"][:, :, 0, 1, 0, 0].numpy()  # the episode, as painted in the pixels
            assert (left == batch["episode_index"].numpy()[:, None]).all()  # one episode per window
            assert (frames[:, -1] < lengths[batch["episode_index"].numpy()]).all()
            for e, s in zip(batch["episode_index"].tolist(), frames[:, 0].tolist()):
                counts[(e, s)] += 1
    observed = np.array(list(counts.values()))
    assert observed.min() > 0
    assert chisquare(observed).pvalue > 1e-4


def test_recent_fraction_draws_that_share_from_the_newer_episodes_and_never_less_than_uniform(handmade_cache):
    # episodes [12, 7, 20, 3, 5] at T = 5: valid starts 8, 3, 16, 0, 1; "recent" = episodes >= 2 (17 of 28)
    def share_of_recent(fraction, recent_from=2):
        with pytest.warns(UserWarning, match="shorter"):
            sampler = SequenceSampler(
                handmade_cache, 400, 5, seed=3, prefetch=0, recent_fraction=fraction, recent_from=recent_from
            )
        episodes = np.concatenate([sampler.draw_starts(400)[0] for _ in range(10)])
        return (episodes >= recent_from).mean(), episodes

    uniform, _ = share_of_recent(0.0)
    assert abs(uniform - 17 / 28) < 0.03
    high, episodes = share_of_recent(0.9)
    assert abs(high - 0.9) < 0.03
    recent = episodes[episodes >= 2]  # within the recent episodes, still uniform over their starts
    assert abs((recent == 2).mean() - 16 / 17) < 0.03
    low, _ = share_of_recent(0.2)  # below the uniform share: uniform
    assert abs(low - 17 / 28) < 0.03
    none_yet, _ = share_of_recent(0.9, recent_from=5)  # no recent episode yet: uniform over the old
    assert none_yet == 0.0
    with pytest.raises(UserError, match="between 0 and 1"):
        SequenceSampler(handmade_cache, 4, 5, prefetch=0, recent_fraction=1.5)


@SHORT_EPISODE
def test_sampling_is_seeded_with_or_without_prefetch(handmade_cache):
    def batches(seed, prefetch):
        with SequenceSampler(handmade_cache, batch_size=4, seq_len=5, seed=seed, prefetch=prefetch) as s:
            return [s.sample() for _ in range(3)]

    a, b, c = batches(7, 2), batches(7, 0), batches(8, 2)
    for x, y in zip(a, b):
        for key in x:
            assert torch.equal(x[key], y[key])
    assert not all(
        torch.equal(x["frame_index"], z["frame_index"]) and torch.equal(x["episode_index"], z["episode_index"])
        for x, z in zip(a, c)
    )


def test_episode_subset_for_held_out_evaluation(handmade_cache):
    train, held = split_episodes(5, 0.4, seed=0)
    assert sorted(train + held) == list(range(5)) and len(held) == 2 and not set(train) & set(held)
    assert split_episodes(5, 0.4, seed=0) == (train, held)
    long_held = [e for e in held if handmade_cache.episode_lengths[e] >= 3] or [0]
    sampler = SequenceSampler(handmade_cache, 16, 3, seed=0, prefetch=0, episodes=long_held)
    for _ in range(5):
        assert set(sampler.sample()["episode_index"].tolist()) <= set(long_held)
    assert split_episodes(1, 0.5) == ([0], [])


@SHORT_EPISODE
def test_iteration_and_timing_helper(handmade_cache):
    sampler = SequenceSampler(handmade_cache, 4, 5, prefetch=1)
    it = iter(sampler)
    assert next(it)["images"].shape[0] == 4
    assert 0 < time_one_batch(sampler, batches=3) < 1
    sampler.close()
    assert sampler._thread is None


@SHORT_EPISODE
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_batches_equal_cpu_batches(handmade_cache):
    cpu = SequenceSampler(handmade_cache, 8, 5, seed=2, prefetch=0).sample()
    with SequenceSampler(handmade_cache, 8, 5, seed=2, device="cuda", prefetch=2) as s:
        gpu = s.sample()
    for key in cpu:
        assert gpu[key].device.type == "cuda" and torch.equal(gpu[key].cpu(), cpu[key])


# ------------------------------------------------------------------------------------------------
# Bad input: one line, nothing overwritten


def _one_line(error: pytest.ExceptionInfo) -> str:
    message = str(error.value)
    assert "\n" not in message
    return message


def test_episodes_shorter_than_the_sequence(handmade_cache):
    with pytest.raises(UserError, match="all 5 episodes are shorter than the sequence length 50") as e:
        SequenceSampler(handmade_cache, 4, 50)
    _one_line(e)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SequenceSampler(handmade_cache, 4, 3, prefetch=0)  # none shorter: no warning


def test_empty_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        "hand/empty", fps=10, features=_features(16, 2, False), root=tmp_path / "empty", use_videos=False
    )
    ds.finalize()
    c = EpisodeCache.load_or_build(tmp_path / "empty", image_size=16, progress=False)
    with pytest.raises(UserError, match="empty") as e:
        SequenceSampler(c, 4, 5)
    _one_line(e)


@pytest.mark.parametrize(
    "size, match", [(8, "too small"), ((64, 48), "not square"), ("big", "whole number"), (0, "too small")]
)
def test_unusable_image_sizes(handmade, size, match):
    with pytest.raises(UserError, match=match) as e:
        EpisodeCache.load_or_build(handmade, image_size=size, progress=False)
    _one_line(e)


def test_unknown_views_and_too_few_cameras(handmade):
    with pytest.raises(UserError, match="has no camera 'front'; its cameras are left, right") as e:
        EpisodeCache.load_or_build(handmade, views=["front", "left"], image_size=16, progress=False)
    _one_line(e)
    with pytest.raises(UserError, match="needs 2 cameras.*left") as e:
        EpisodeCache.load_or_build(handmade, views=["left"], image_size=16, progress=False, min_views=2)
    _one_line(e)


def test_not_a_dataset_and_offline_hub_id(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)
    (tmp_path / "plain").mkdir()
    with pytest.raises(UserError, match="not a LeRobot dataset") as e:
        open_dataset(tmp_path / "plain")
    _one_line(e)
    with pytest.raises(UserError, match="offline") as e:
        open_dataset("nobody/nothing", root=tmp_path)
    _one_line(e)
    assert not (tmp_path / "nobody" / "nothing").exists()


def test_bad_sampler_arguments(handmade_cache):
    for kwargs, match in (
        ({"batch_size": 0}, "batch size"),
        ({"seq_len": -1}, "sequence length"),
        ({"episodes": [99]}, "out of range"),
        ({"episodes": []}, "empty"),
        ({"prefetch": -1}, "prefetch"),
    ):
        args = {"batch_size": 4, "seq_len": 3, **kwargs}
        with pytest.raises(UserError, match=match):
            SequenceSampler(handmade_cache, **args)


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_corrupt_parquet_is_one_line_naming_the_file_and_overwrites_nothing(tmp_path):
    path = make_dataset(tmp_path / "ds", [6, 6])
    old = EpisodeCache.load_or_build(path, image_size=16, progress=False)
    before = _tree(old.directory)
    shutil.rmtree(path)
    make_dataset(path, [6, 6], first_episode=3)  # changed: the cache must be rebuilt...
    data = path / "data" / "chunk-000" / "file-000.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])  # ...but the data file is truncated
    with pytest.raises(UserError, match="file-000.parquet") as e:
        EpisodeCache.load_or_build(path, image_size=16, progress=False)
    assert "corrupt or truncated" in _one_line(e)
    assert _tree(old.directory) == before
    assert not list(old.directory.parent.glob("*.building-*"))


def test_corrupt_video_is_one_line_naming_the_file(pendulum, tmp_path):
    path = tmp_path / "t" / "video"
    shutil.copytree(pendulum[True], path)
    video = next((path / "videos").rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    with pytest.raises(UserError, match=r"\.mp4") as e:
        EpisodeCache.load_or_build(path, progress=False)
    assert "corrupt or truncated" in _one_line(e)
    base = cache_mod.sidecar(path, "cache")
    assert not [d for d in base.iterdir() if d.is_dir() and (d / "manifest.json").exists()]


def test_read_only_dataset_folder_asks_for_a_cache_dir(handmade, tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    shutil.copytree(handmade, ro / "made")
    real_access = os.access
    # a folder we may not write (as root, chmod alone would not stop us)
    monkeypatch.setattr(
        os, "access", lambda p, mode: False if ro in (Path(p), *Path(p).parents) else real_access(p, mode)
    )
    with pytest.raises(UserError, match="cache_dir") as e:
        EpisodeCache.load_or_build(ro / "made", image_size=16, progress=False)
    _one_line(e)
    c = EpisodeCache.load_or_build(ro / "made", image_size=16, progress=False, cache_dir=tmp_path / "c")
    assert c.num_episodes == 5 and c.directory.parent == tmp_path / "c"
