"""The task registry: static specs and input checks (only tiny DMC envs are built here)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from mvd_pipeline.envs import TASK_SIMULATOR, TASKS, get_task_spec, make_env, resolve_views
from mvd_pipeline.errors import UserError
from mvd_pipeline.views import parse_views

EXPECTED = {
    # task: (default views, action dim, action repeat, agent steps per episode, fps)
    "reacher_blind": (("blind_right", "blind_left"), 2, 2, 500, 25.0),
    "reacher_single": (("full",), 2, 2, 500, 25.0),
    "pendulum_dual": (("above", "beside"), 1, 2, 500, 25.0),
    "pendulum_single": (("front",), 1, 2, 500, 25.0),
    "lift": (("front", "side"), 7, 1, 500, 20.0),
    "lift_single": (("front",), 7, 1, 500, 20.0),
}


def test_registry_lists_the_paper_tasks():
    assert set(TASKS) == set(EXPECTED) == set(TASK_SIMULATOR)
    for name, (views, action_dim, repeat, steps, fps) in EXPECTED.items():
        spec = get_task_spec(name)
        assert spec.name == name
        assert spec.default_views == views
        assert set(spec.default_views) <= set(spec.views)
        assert spec.views[: len(views)] == views  # default views come first
        assert (spec.action_dim, spec.action_repeat, spec.episode_steps) == (action_dim, repeat, steps)
        assert spec.fps() == pytest.approx(fps)
    # DMC's default episode: 1000 simulator steps = 500 agent steps at action repeat 2
    assert TASKS["pendulum_dual"].episode_steps * TASKS["pendulum_dual"].action_repeat == 1000
    assert TASKS["reacher_blind"].fps(action_repeat=4) == pytest.approx(12.5)


def test_specs_import_no_simulator():
    code = textwrap.dedent(
        """
        import sys
        import mvd_pipeline.envs as envs
        envs.get_task_spec("lift"); envs.resolve_views(envs.TASKS["lift"], None)
        loaded = [m for m in ("dm_control", "robosuite", "mujoco") if m in sys.modules]
        assert not loaded, loaded
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_unknown_task_lists_known_ones():
    with pytest.raises(UserError) as err:
        get_task_spec("cheetah_run")
    message = str(err.value)
    assert "cheetah_run" in message and all(name in message for name in TASKS)
    assert "\n" not in message
    with pytest.raises(UserError):
        make_env("cheetah_run")


@pytest.mark.parametrize("task", ["reacher_blind", "pendulum_dual", "lift"])
def test_unknown_view_lists_the_tasks_views(task):
    # checked before any simulator is built, so this holds for lift too without loading robosuite
    with pytest.raises(UserError) as err:
        make_env(task, views=["nope"])
    message = str(err.value)
    assert "nope" in message and all(v in message for v in TASKS[task].views)


def test_view_selection():
    spec = TASKS["pendulum_dual"]
    assert resolve_views(spec, None) == ("above", "beside")
    assert resolve_views(spec, ["front"]) == ("front",)
    assert resolve_views(spec, parse_views("beside, above")) == ("beside", "above")
    with pytest.raises(TypeError, match="parse_views"):
        resolve_views(spec, "beside")
    with pytest.raises(UserError):
        resolve_views(spec, [])
    with pytest.raises(UserError):
        resolve_views(spec, ["above", "above"])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"size": 8},
        {"size": 15},
        {"size": 4096},
        {"size": 64.5},
        {"size": "64"},
        {"size": float("nan")},
        {"action_repeat": 0},
        {"episode_steps": 0},
        {"episode_steps": -3},
        {"seed": -1},
    ],
)
def test_bad_arguments_are_user_errors(kwargs):
    with pytest.raises(UserError):
        make_env("pendulum_single", **kwargs)


def test_integer_like_arguments_are_accepted():
    import numpy as np

    env = make_env("reacher_single", size=np.int64(16), seed=np.int32(3), episode_steps=4.0)
    try:
        assert (env.size, env.episode_steps) == (16, 4) and type(env.size) is int
    finally:
        env.close()


def test_each_task_record_holds_its_simulator_scene_and_robot():
    robots = {name: spec.robot_type for name, spec in TASKS.items()}
    assert robots == {
        "reacher_blind": "dm_control.reacher",
        "reacher_single": "dm_control.reacher",
        "pendulum_dual": "dm_control.pendulum",
        "pendulum_single": "dm_control.pendulum",
        "lift": "panda",
        "lift_single": "panda",
    }
    assert TASK_SIMULATOR == {name: spec.simulator for name, spec in TASKS.items()}


def test_an_interrupt_inside_an_egl_call_stays_an_interrupt():
    """SIGINT landing while ctypes converts an EGL call's argument surfaces as ctypes.ArgumentError
    (seen once in the Ctrl-C test of collect); the renderer gives it back as KeyboardInterrupt, and
    any other ArgumentError unchanged."""
    import ctypes

    import pytest

    from mvd_pipeline.envs.rendering import CameraRenderer

    class Failing:
        def __init__(self, error):
            self.error = error

        def update_scene(self, *args, **kwargs):
            pass

        def render(self):
            raise self.error

    renderer = object.__new__(CameraRenderer)
    renderer.cameras, renderer._option = ["cam"], None
    renderer._renderer = Failing(ctypes.ArgumentError("argument 1: KeyboardInterrupt: "))
    with pytest.raises(KeyboardInterrupt):
        renderer.render(None)
    renderer._renderer = Failing(ctypes.ArgumentError("argument 2: TypeError: wrong type"))
    with pytest.raises(ctypes.ArgumentError):
        renderer.render(None)
