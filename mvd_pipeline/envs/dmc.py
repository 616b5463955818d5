"""DeepMind Control Suite tasks of the paper's Fig. 4: blind reacher and dual-view pendulum.

Cameras
- reacher: DMC's own top-down camera `fixed` (0, 0, 0.75), rendered ONCE per agent step. The views
  are cut from that one frame: `full`; `blind_right` (right half black, the paper's viewpoint 1);
  `blind_left` (left half black, viewpoint 2).
- pendulum (pivot at (0, 0, 0.6), pole of 0.5 m swinging in the x-z plane about the y axis):
  `above`  at (0, 0, 2.2) looking straight down on the pivot (image right = +x): sees the pole's
           horizontal extent (sin of the angle); up and down both look like a dot, told apart only by
           the bob's apparent size and shadow.
  `beside` at (0, -1.6, 0.6), level with the pivot, looking along the hinge axis at the swing plane
           (face-on): the whole swing circle fits in the frame.
  `front`  DMC's default camera `fixed` (0, -1.5, 2), looking down at 45 degrees: DMC's usual
           pixel observation, the single-view baseline.
  `edge`   (not default) at (1.6, 0, 0.6), level with the pivot, looking along the swing plane
           (edge-on): sees only the pole's height (cos of the angle). The strict partial-view reading
           of "directly beside"; `above` + `edge` together give the angle, neither alone does.

Time: physics dt 0.02 s, no episode time limit inside dm_control (the wrapper counts agent steps);
rewards are summed over the action-repeat substeps; DMC tasks never terminate, only truncate.
"""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import pendulum, reacher

from mvd_pipeline.envs.base import SimulatorEnvBase, StepResult, TaskSpec
from mvd_pipeline.envs.rendering import CameraRenderer, blind

# view -> (camera name in the model, half to black out or None)
_REACHER_VIEWS = {
    "full": ("fixed", None),
    "blind_right": ("fixed", "right"),
    "blind_left": ("fixed", "left"),
}
_PENDULUM_VIEWS = {
    "above": ("mvd_above", None),
    "beside": ("mvd_beside", None),
    "front": ("fixed", None),
    "edge": ("mvd_edge", None),
}
# Cameras added to pendulum.xml (pos, xyaxes); see the module docstring.
_PENDULUM_CAMERAS = {
    "mvd_above": ((0.0, 0.0, 2.2), (1, 0, 0, 0, 1, 0)),
    "mvd_beside": ((0.0, -1.6, 0.6), (1, 0, 0, 0, 0, 1)),
    "mvd_edge": ((1.6, 0.0, 0.6), (0, 1, 0, 0, 0, 1)),
}


def _fmt(values) -> str:
    return " ".join(f"{v:g}" for v in values)


def _build_reacher(seed: int):
    physics = reacher.Physics.from_xml_string(*reacher.get_model_and_assets())
    task = reacher.Reacher(target_size=reacher._BIG_TARGET, random=seed)  # reacher-easy
    return control.Environment(physics, task, time_limit=float("inf"))


def _build_pendulum(seed: int):
    xml, assets = pendulum.get_model_and_assets()
    xml = xml.decode() if isinstance(xml, bytes) else xml
    cameras = "".join(
        f'\n    <camera name="{name}" pos="{_fmt(pos)}" xyaxes="{_fmt(axes)}"/>'
        for name, (pos, axes) in _PENDULUM_CAMERAS.items()
    )
    assert xml.count("<worldbody>") == 1
    xml = xml.replace("<worldbody>", "<worldbody>" + cameras)
    physics = pendulum.Physics.from_xml_string(xml, assets)
    task = pendulum.SwingUp(random=seed)
    return control.Environment(physics, task, time_limit=float("inf"))


_BUILDERS = {  # by TaskSpec.domain
    "reacher": (_build_reacher, _REACHER_VIEWS),
    "pendulum": (_build_pendulum, _PENDULUM_VIEWS),
}


class DMCMultiViewEnv(SimulatorEnvBase):
    """A dm_control task that renders several views per agent step (see module docstring)."""

    def __init__(self, spec: TaskSpec, *, size: int, action_repeat: int, seed: int, views, episode_steps: int):
        build, view_table = _BUILDERS[spec.domain]
        self.spec = spec
        self.views = tuple(views)
        self.size = size
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        self._seed = seed
        self._env = build(seed)
        self._physics = self._env.physics
        self._plan = {v: view_table[v] for v in self.views}
        cameras = list(dict.fromkeys(cam for cam, _ in self._plan.values()))  # each camera once
        self._renderer = CameraRenderer(self._physics.model.ptr, size, cameras)
        action_spec = self._env.action_spec()
        assert action_spec.shape == (spec.action_dim,), (action_spec.shape, spec.action_dim)
        self.action_low = np.full(spec.action_dim, -1.0, dtype=np.float32)
        self.action_high = np.full(spec.action_dim, 1.0, dtype=np.float32)
        obs_spec = self._env.observation_spec()
        self.state_dim = int(sum(int(np.prod(s.shape)) for s in obs_spec.values()))
        self._t = 0
        self._needs_reset = True

    # -- helpers -----------------------------------------------------------------------------------
    def _state(self, observation) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).reshape(-1) for v in observation.values()])

    def _images(self) -> dict[str, np.ndarray]:
        frames = self._renderer.render(self._physics.data.ptr)
        images = {}
        for view, (cam, half) in self._plan.items():
            images[view] = frames[cam] if half is None else blind(frames[cam], half)
        return images

    # -- interface ---------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> StepResult:
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
        time_step = self._env.reset()
        self._t = 0
        self._needs_reset = False
        self._observation = time_step.observation
        return StepResult(images=self._images(), state=self._state(time_step.observation), info={"t": 0})

    def step(self, action) -> StepResult:
        action = self._checked_action(action)
        reward = 0.0
        for _ in range(self.action_repeat):
            time_step = self._env.step(action)
            reward += float(time_step.reward or 0.0)
        self._t += 1
        truncated = self._t >= self.episode_steps
        self._needs_reset = truncated
        self._observation = time_step.observation
        return StepResult(
            images=self._images(),
            state=self._state(time_step.observation),
            reward=reward,
            terminated=False,
            truncated=truncated,
            info={"t": self._t},
        )

    def expert_state(self) -> dict[str, np.ndarray]:
        """The simulator's named state at the latest step (dm_control's observation dict), for the
        scripted experts (`envs/experts.py`): privileged, never shown to the agent."""
        return {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in self._observation.items()}


def make_dmc_env(spec: TaskSpec, **kwargs) -> DMCMultiViewEnv:
    return DMCMultiViewEnv(spec, **kwargs)
