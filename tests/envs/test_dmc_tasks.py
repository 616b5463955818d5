"""DMC tasks: blind reacher and dual-view pendulum, rendered for real (EGL, CPU).

Never import robosuite here: the lift checks run in their own process (test_lift_task.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from mvd_pipeline.envs import TASKS, make_env, rendering
from mvd_pipeline.errors import UserError

pytestmark = pytest.mark.slow  # out of make test-fast: every task's simulator is built and stepped

DMC_TASKS = ["reacher_blind", "reacher_single", "pendulum_dual", "pendulum_single"]
STATE_DIMS = {"reacher_blind": 6, "reacher_single": 6, "pendulum_dual": 3, "pendulum_single": 3}


def rollout(env, seed, steps, action_seed=0):
    rng = np.random.default_rng(action_seed)
    results = [env.reset(seed=seed)]
    for _ in range(steps):
        results.append(env.step(rng.uniform(env.action_low, env.action_high)))
    return results


def frames_equal(a, b):
    return all(np.array_equal(x.images[v], y.images[v]) for x, y in zip(a, b, strict=True) for v in x.images)


@pytest.fixture
def env_factory():
    made = []

    def make(*args, **kwargs):
        env = make_env(*args, **kwargs)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()


@pytest.mark.parametrize("task", DMC_TASKS)
@pytest.mark.parametrize("size", [64, 32])
def test_every_declared_view_has_the_right_shape(task, size, env_factory):
    spec = TASKS[task]
    env = env_factory(task, size=size, views=spec.views)
    assert env.views == spec.views and env.size == size
    for r in rollout(env, seed=0, steps=2):
        assert set(r.images) == set(spec.views)
        for view, image in r.images.items():
            assert image.shape == (size, size, 3), view
            assert image.dtype == np.uint8, view
        assert r.state.dtype == np.float32 and r.state.shape == (env.state_dim,)
    assert env.state_dim == STATE_DIMS[task]


@pytest.mark.parametrize("task", DMC_TASKS)
def test_default_views_and_action_bounds(task, env_factory):
    env = env_factory(task)
    spec = TASKS[task]
    first = env.reset()
    assert tuple(first.images) == spec.default_views == env.views
    assert first.reward == 0.0 and not first.done
    assert env.action_low.shape == env.action_high.shape == (spec.action_dim,)
    assert np.all(env.action_low == -1) and np.all(env.action_high == 1)
    assert env.action_repeat == spec.action_repeat and env.episode_steps == spec.episode_steps


def test_blind_halves_are_black_and_the_others_are_not(env_factory):
    env = env_factory("reacher_blind", views=("blind_right", "blind_left", "full"))
    for r in rollout(env, seed=1, steps=5):
        right_blind, left_blind, full = r.images["blind_right"], r.images["blind_left"], r.images["full"]
        half = full.shape[1] // 2
        assert not right_blind[:, half:].any(), "blind_right: right half must be all black"
        assert not left_blind[:, :half].any(), "blind_left: left half must be all black"
        # the seen halves are the real render, and they have content (the arena is never black)
        assert np.array_equal(right_blind[:, :half], full[:, :half])
        assert np.array_equal(left_blind[:, half:], full[:, half:])
        assert (right_blind[:, :half].max(axis=-1) > 0).mean() > 0.95
        assert (left_blind[:, half:].max(axis=-1) > 0).mean() > 0.95


def test_one_render_serves_all_reacher_views(env_factory):
    env = env_factory("reacher_blind", views=("blind_right", "blind_left", "full"))
    assert env._renderer.cameras == ("fixed",)


def test_reacher_arm_moves_in_the_picture(env_factory):
    env = env_factory("reacher_single")
    env.reset(seed=0)
    before = env.step(np.zeros(2)).images["full"]
    for _ in range(15):
        after = env.step(np.ones(2)).images["full"]
    assert np.abs(before.astype(int) - after.astype(int)).sum() > 0


def reacher_frame(env_factory) -> np.ndarray:
    """The third frame of reacher_single from seed 0 under a constant action, rendered as set now."""
    env = env_factory("reacher_single")
    env.reset(seed=0)
    for _ in range(3):
        image = env.step(np.ones(2)).images["full"]
    return image.astype(int)


def test_multisampling_is_the_rendering_setting_and_smooths_the_edges(env_factory, monkeypatch):
    # bench_envs.py --samples measures its cost; the package renders without it (rendering.py)
    def frame(samples):
        monkeypatch.setattr(rendering, "OFFSCREEN_SAMPLES", samples)
        return reacher_frame(env_factory)

    plain, again, smoothed = frame(0), frame(0), frame(4)
    assert np.array_equal(plain, again)
    edges = np.abs(plain - smoothed).max(-1) > 0
    assert 100 < edges.sum() < 0.2 * edges.size, edges.sum()  # measured 393 of 4096: the edges, not the floor


def test_the_render_samples_variable_sets_multisampling_and_refuses_a_bad_value(env_factory, monkeypatch):
    # an environment variable, so that the finetune actor's and the evaluator's processes inherit it
    plain = reacher_frame(env_factory)
    monkeypatch.setattr(rendering, "OFFSCREEN_SAMPLES", 4)
    smoothed = reacher_frame(env_factory)
    assert not np.array_equal(plain, smoothed)
    monkeypatch.setattr(rendering, "OFFSCREEN_SAMPLES", 0)
    monkeypatch.setenv(rendering.RENDER_SAMPLES_VARIABLE, "4")
    assert np.array_equal(reacher_frame(env_factory), smoothed)
    monkeypatch.setenv(rendering.RENDER_SAMPLES_VARIABLE, "four")
    with pytest.raises(UserError, match="MVD_RENDER_SAMPLES='four' is not a number of samples"):
        reacher_frame(env_factory)


def test_pendulum_views_differ_and_both_follow_the_pole(env_factory):
    env = env_factory("pendulum_dual", views=("above", "beside", "front", "edge"))
    results = [env.reset(seed=0)] + [env.step(np.ones(1)) for _ in range(30)]
    angles = np.array([np.arctan2(r.state[1], r.state[0]) for r in results])  # state: cos, sin, vel
    turned = np.abs(np.angle(np.exp(1j * (angles - angles[0]))))  # wrapped angle from the start
    j = int(turned.argmax())
    assert turned[j] > 0.5, "the pendulum should swing"
    first, last = results[0].images, results[j].images
    for a, b in [("above", "beside"), ("above", "front"), ("beside", "front"), ("beside", "edge")]:
        assert np.abs(first[a].astype(int) - first[b].astype(int)).mean() > 5, (a, b)
    for view in ("above", "beside", "front", "edge"):
        change = np.abs(first[view].astype(int) - last[view].astype(int))
        assert (change.max(axis=-1) > 30).sum() >= 10, f"{view} does not show the pole moving"


def test_pendulum_pole_is_seen_where_physics_puts_it(env_factory):
    # `beside` faces the swing plane: the bob (orange) lies left/right of the image centre as the
    # pole leans toward -x/+x, and above it when upright.
    env = env_factory("pendulum_dual", views=("beside", "above"))
    for seed in range(6):
        r = env.reset(seed=seed)
        cos, sin = float(r.state[0]), float(r.state[1])  # pole_orientation = xmat [zz, xz]
        img = r.images["beside"].astype(int)
        orange = (img[..., 0] > 150) & (img[..., 0] - img[..., 2] > 60)
        ys, xs = np.nonzero(orange)
        assert len(xs) > 0, f"seed {seed}: no bob in the beside view"
        cx, cy = xs.mean() - img.shape[1] / 2, img.shape[0] / 2 - ys.mean()  # image frame, y up
        # the bob sits at pivot + 0.5 * (sin, cos) in (x, z); a 0.2 tolerance in direction
        if abs(sin) > 0.3:
            assert np.sign(cx) == np.sign(sin), (seed, cx, sin)
        if abs(cos) > 0.3:
            assert np.sign(cy) == np.sign(cos), (seed, cy, cos)


@pytest.mark.parametrize("task", ["reacher_blind", "pendulum_dual"])
def test_same_seed_same_frames_other_seed_differs(task, env_factory):
    a = rollout(env_factory(task, seed=7), seed=None, steps=5)
    b = rollout(env_factory(task, seed=0), seed=7, steps=5)  # reset(seed=7) == constructor seed 7
    env = env_factory(task, seed=7)
    c = rollout(env, seed=7, steps=5)
    d = rollout(env, seed=7, steps=5)  # same env, reseeded
    e = rollout(env, seed=8, steps=5)
    assert frames_equal(a, b) and frames_equal(a, c) and frames_equal(c, d)
    assert all(np.array_equal(x.state, y.state) for x, y in zip(a, d, strict=True))
    assert not frames_equal(a, e)


def test_unseeded_resets_start_new_episodes(env_factory):
    env = env_factory("pendulum_single", seed=3)
    starts = [env.reset().state for _ in range(3)]
    assert not np.array_equal(starts[0], starts[1]) and not np.array_equal(starts[1], starts[2])


@pytest.mark.parametrize("cap", [1, 7])
def test_episode_cap_truncates_at_exactly_n_steps(cap, env_factory):
    env = env_factory("pendulum_dual", episode_steps=cap)
    for _episode in range(2):
        env.reset()
        flags = [env.step(np.zeros(1)) for _ in range(cap)]
        assert [r.truncated for r in flags] == [False] * (cap - 1) + [True]
        assert not any(r.terminated for r in flags)
        assert [r.info["t"] for r in flags] == list(range(1, cap + 1))
        with pytest.raises(RuntimeError):
            env.step(np.zeros(1))  # the episode is over until reset


def test_default_dmc_episode_is_500_agent_steps(env_factory):
    env = env_factory("reacher_single", size=16)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2)).truncated for _ in range(500)]
    assert flags.index(True) == 499
    assert env._physics.data.time == pytest.approx(20.0)  # 1000 simulator steps of 0.02 s


def test_reward_sums_over_action_repeat(env_factory):
    # the pendulum's reward is 1 per simulator step while upright; start it upright and still
    one = env_factory("pendulum_single", action_repeat=1)
    four = env_factory("pendulum_single", action_repeat=4)
    for env in (one, four):
        env.reset(seed=0)
        env._physics.named.data.qpos["hinge"] = 0.0
        env._physics.named.data.qvel["hinge"] = 0.0
    r1, r4 = one.step(np.zeros(1)).reward, four.step(np.zeros(1)).reward
    assert r1 == pytest.approx(1.0) and r4 == pytest.approx(4.0)
    assert four._physics.data.time == pytest.approx(4 * 0.02)


def test_actions_are_clipped_to_bounds(env_factory):
    a, b = env_factory("reacher_single"), env_factory("reacher_single")
    ra = rollout(a, seed=2, steps=0)[0]
    rb = rollout(b, seed=2, steps=0)[0]
    assert np.array_equal(ra.state, rb.state)
    sa, sb = a.step(np.array([5.0, -9.0])), b.step(np.array([1.0, -1.0]))
    assert np.array_equal(sa.state, sb.state) and frames_equal([sa], [sb])


def test_preview_sheet_lays_out_views_by_time(tmp_path):
    from mvd_pipeline.envs.preview import contact_sheet, main

    sheet = contact_sheet("pendulum_dual", views=["above", "beside", "front"], size=16, steps=4, every=2)
    assert sheet.shape == (3 * 16, 3 * 16, 3) and sheet.dtype == np.uint8
    out = main(["reacher_blind", "--size", "16", "--steps", "2", "--every", "1", "--out", str(tmp_path / "r.png")])
    assert out.exists() and out.stat().st_size > 0


def test_close_twice_and_context_manager():
    with make_env("reacher_single", size=16) as env:
        env.reset()
    env.close()  # already closed: no error
