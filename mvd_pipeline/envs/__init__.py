"""Task registry: the paper's Fig. 4 tasks behind one multi-view environment interface.

`TASKS` and `get_task_spec` are static and import no simulator. `make_env` imports dm_control or
robosuite lazily, so a process that only runs robosuite never loads dm_control and vice versa.

All tasks render through one `rendering.CameraRenderer` (a `mujoco.Renderer`), never through
dm_control's or robosuite's own renderers, whose EGL contexts corrupt each other's frames in one
process. With this renderer a DMC task and a lift task built in one process give bit-identical frames
to separate processes (checked), but the safe rule stays: one simulator per process (`TASK_SIMULATOR`
says which), and the tests run lift in a subprocess.

Also: `gym_env` (gymnasium envs `mvd/<Task>-v0`, lerobot's pixels/agent_pos convention) and
`python -m mvd_pipeline.envs.preview TASK` (PNG of the views, to check cameras by eye).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

from mvd_pipeline.envs.base import MultiViewEnv, StepResult, TaskSpec
from mvd_pipeline.errors import UserError
from mvd_pipeline.image_size import IMAGE_SIZE, MIN_IMAGE_SIZE
from mvd_pipeline.views import check_views

__all__ = [
    "ANGLE_STATE_GROUPS",
    "TASKS",
    "TASK_SIMULATOR",
    "MultiViewEnv",
    "StepResult",
    "TaskSpec",
    "get_task_spec",
    "make_env",
    "resolve_views",
]

MAX_SIZE = 512

_DMC_DT = 0.02  # reacher.xml and pendulum.xml: <option timestep="0.02">, one physics step per control
_LIFT_DT = 0.05  # robosuite control_freq=20 Hz (25 physics substeps of 2 ms inside each)

# The state each task records (`StepResult.state`, the dataset's `observation.state`), in order.
# DMC: the task's observation dict (reacher: position = the two joint angles, to_target = target
# minus finger (x, y), velocity = joint velocities; pendulum: orientation = (cos, sin) of the pole
# angle, velocity = angular velocity). Lift: robosuite's `robot0_proprio-state` (43) then
# `object-state` (10), each the concatenation of its observables in robosuite's order (checked
# against robosuite 1.5.1): joint_pos/cos/sin/vel (7 each), eef_pos (3), eef_quat (4),
# eef_quat_site (4), gripper = gripper_qpos (2), gripper_vel = gripper_qvel (2), then cube_pos (3),
# cube_quat (4), gripper_to_cube = gripper_to_cube_pos (3).
_REACHER_STATE = (("arm_angles", 2), ("to_target", 2), ("velocity", 2))
# State groups that are hinge angles stored raw: the reacher's shoulder has no limit, so its angle
# wraps past +-pi (measured: 5.0 in an expert episode). The probe reads them as their cos and sin.
ANGLE_STATE_GROUPS = frozenset({"arm_angles"})
_PENDULUM_STATE = (("orientation", 2), ("velocity", 1))
_LIFT_STATE = (
    ("joint_pos", 7),
    ("joint_pos_cos", 7),
    ("joint_pos_sin", 7),
    ("joint_vel", 7),
    ("eef_pos", 3),
    ("eef_quat", 4),
    ("eef_quat_site", 4),
    ("gripper", 2),
    ("gripper_vel", 2),
    ("cube_pos", 3),
    ("cube_quat", 4),
    ("gripper_to_cube", 3),
)

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="reacher_blind",
            views=("blind_right", "blind_left", "full"),
            default_views=("blind_right", "blind_left"),
            action_dim=2,
            action_repeat=2,
            episode_steps=500,
            sim_dt=_DMC_DT,
            simulator="dm_control",
            domain="reacher",
            state_groups=_REACHER_STATE,
            description="DMC reacher-easy; one top-down render per step, view 1 with its right half "
            "black, view 2 with its left half black",
        ),
        TaskSpec(
            name="reacher_single",
            views=("full", "blind_right", "blind_left"),
            default_views=("full",),
            action_dim=2,
            action_repeat=2,
            episode_steps=500,
            sim_dt=_DMC_DT,
            simulator="dm_control",
            domain="reacher",
            state_groups=_REACHER_STATE,
            description="DMC reacher-easy, the full top-down view (single-view baseline)",
        ),
        TaskSpec(
            name="pendulum_dual",
            views=("above", "beside", "front", "edge"),
            default_views=("above", "beside"),
            action_dim=1,
            action_repeat=2,
            episode_steps=500,
            sim_dt=_DMC_DT,
            simulator="dm_control",
            domain="pendulum",
            state_groups=_PENDULUM_STATE,
            description="DMC pendulum-swingup seen from directly above the pivot and from directly "
            "beside it, facing the swing plane",
        ),
        TaskSpec(
            name="pendulum_single",
            views=("front", "above", "beside", "edge"),
            default_views=("front",),
            action_dim=1,
            action_repeat=2,
            episode_steps=500,
            sim_dt=_DMC_DT,
            simulator="dm_control",
            domain="pendulum",
            state_groups=_PENDULUM_STATE,
            description="DMC pendulum-swingup, DMC's own default camera (single-view baseline)",
        ),
        TaskSpec(
            name="lift",
            views=("front", "side"),
            default_views=("front", "side"),
            action_dim=7,
            action_repeat=1,
            episode_steps=500,
            sim_dt=_LIFT_DT,
            simulator="robosuite",
            domain="lift",
            state_groups=_LIFT_STATE,
            description="robosuite Lift, Panda, OSC pose + gripper, shaped reward; close front and "
            "side cameras on the table",
        ),
        TaskSpec(
            name="lift_single",
            views=("front", "side"),
            default_views=("front",),
            action_dim=7,
            action_repeat=1,
            episode_steps=500,
            sim_dt=_LIFT_DT,
            simulator="robosuite",
            domain="lift",
            state_groups=_LIFT_STATE,
            description="robosuite Lift, front camera only (single-view baseline)",
        ),
    )
}

# Which simulator each task runs on (from the task records); tasks of different simulators must not share
# a process.
TASK_SIMULATOR: dict[str, str] = {name: spec.simulator for name, spec in TASKS.items()}


def get_task_spec(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise UserError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


def resolve_views(spec: TaskSpec, views: Sequence[str] | None) -> tuple[str, ...]:
    """The views to render: the task's defaults for None, else the named ones (checked)."""
    if views is None:
        return spec.default_views
    return check_views(views, spec.views, f"task {spec.name!r}", "choose among them (--views a,b)")


def _check_int(name: str, value, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not float(value).is_integer():
        raise UserError(f"{name} must be an integer, not {value!r}")
    value = int(value)
    if value < low or (high is not None and value > high):
        bound = f"between {low} and {high}" if high is not None else f"at least {low}"
        raise UserError(f"{name} must be {bound}, not {value}")
    return value


def make_env(
    task: str,
    *,
    size: int = IMAGE_SIZE,
    action_repeat: int | None = None,
    seed: int = 0,
    views: Sequence[str] | None = None,
    episode_steps: int | None = None,
) -> MultiViewEnv:
    """Build the environment of `task`.

    size: image height = width in pixels. action_repeat: simulator steps per agent step (default the
    task's). seed: seeds the first reset (and every `reset(seed=...)` reseeds). views: cameras to
    render (default the task's `default_views`). episode_steps: agent steps per episode; the step that
    reaches it returns truncated=True (default the task's own length).
    """
    spec = get_task_spec(task)
    size = _check_int("size", size, MIN_IMAGE_SIZE, MAX_SIZE)
    action_repeat = spec.action_repeat if action_repeat is None else _check_int("action_repeat", action_repeat, 1)
    episode_steps = spec.episode_steps if episode_steps is None else _check_int("episode_steps", episode_steps, 1)
    seed = _check_int("seed", seed, 0, 2**32 - 1)
    views = resolve_views(spec, views)
    kwargs = dict(size=size, action_repeat=action_repeat, seed=seed, views=views, episode_steps=episode_steps)
    # lazy: one simulator per process: dm_control and robosuite must not share an EGL process, and they cost
    # ~1.4 s and ~2.2 s to import (measured); `mvd tasks` and the task specs load neither
    if spec.simulator == "dm_control":
        from mvd_pipeline.envs.dmc import make_dmc_env

        return make_dmc_env(spec, **kwargs)
    from mvd_pipeline.envs.robosuite_lift import make_lift_env

    return make_lift_env(spec, **kwargs)
