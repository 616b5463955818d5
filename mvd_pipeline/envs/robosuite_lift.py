"""robosuite Lift (Panda) with two close cameras on the table: the paper's Fig. 4 (right).

robosuite's stock `frontview` sits 1.6 m from the table centre; at 64x64 the 4 cm cube is ~3x3 px.
Two cameras are added to the model instead (`_CAMERAS`), both aimed at a point just above the table
centre (the cube starts within +-3 cm of it, the gripper 20 cm above), close enough that the cube is
~8 px wide and the gripper and cube stay in the frame while lifting:
  `front`  from the far side of the table, facing the robot (the arm is behind the cube, so it never
           hides the cube from this camera),
  `side`   from the robot's right, across the table (the arm and gripper can hide the cube here,
           the occlusion the paper's multi-view setting is about).

Settings: OSC pose controller + gripper (7-dim action in [-1, 1]), shaped reward (max 1 per step),
control at 20 Hz (25 physics steps of 2 ms each), action repeat 1, so 20 agent steps per second;
500 agent steps (25 s) per episode by default; no terminal state (success is `info["success"]`);
`hard_reset=False` (a hard reset rebuilds the sim
and corrupts EGL frames; it would also invalidate the renderer), no robosuite rendering at all
(`has_offscreen_renderer=False`, `use_camera_obs=False`): frames come from `rendering.CameraRenderer`.
robosuite draws its random initial state from numpy's *global* RNG; the env keeps its own RNG state
and swaps it in only around construction and `reset`, so seeds are reproducible and other code's RNG
is untouched. robosuite also draws the cube's size (half-side 2.0-2.2 cm) once, when the model is
built: it follows the constructor's `seed` and stays fixed for the env's life (`hard_reset=False`).
So frames are a function of (constructor seed, reset seed); the first `reset()` uses the
constructor's seed.
State = `robot0_proprio-state` (43) + `object-state` (10) = 53 floats.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import robosuite.macros as macros
from robosuite import load_composite_controller_config
from robosuite.environments.manipulation.lift import Lift

from mvd_pipeline.envs.base import SimulatorEnvBase, StepResult, TaskSpec
from mvd_pipeline.envs.rendering import CameraRenderer, look_at

# view -> (camera name, position, look-at target, vertical field of view in degrees).
# Both look from 0.65 m away, 25 degrees above the horizontal, with fovy 33: the frame spans ~0.38 m
# at the target, from the table top to ~1.15 m, so the 4.2 cm cube is ~8x8 px at 64x64 and stays
# in frame until lifted ~30 cm (success is 4 cm). The table top is z=0.8, the cube's centre starts at
# ~0.82 within +-3 cm of (0, 0), the gripper at (-0.11, 0, 1.01).
_CAMERAS = {
    # +x, the table's far side, facing the robot; aimed between cube and gripper
    "front": ("mvd_front", (0.549, 0.0, 1.225), (-0.04, 0.0, 0.95), 33.0),
    # -y, the robot's right; aimed 3 cm further toward the robot so the wandering gripper stays in view
    "side": ("mvd_side", (-0.07, -0.589, 1.225), (-0.07, 0.0, 0.95), 33.0),
}
CONTROL_FREQ = 20
_COLLISION_GEOM_GROUP = 0  # robosuite draws visual meshes from group 1 and hides collision group 0


class MVDLift(Lift):
    """A Lift subclass that adds the cameras to the XML before it is compiled."""

    def _load_model(self):
        super()._load_model()
        for _view, (name, pos, target, fovy) in _CAMERAS.items():
            xyaxes, _quat = look_at(pos, target)
            attrs = {
                "name": name,
                "mode": "fixed",
                "pos": " ".join(f"{v:.6g}" for v in pos),
                "xyaxes": " ".join(f"{v:.6g}" for v in xyaxes),
                "fovy": f"{fovy:g}",
            }
            self.model.worldbody.append(ET.Element("camera", attrs))


class LiftMultiViewEnv(SimulatorEnvBase):
    def __init__(self, spec: TaskSpec, *, size: int, action_repeat: int, seed: int, views, episode_steps: int):
        macros.IMAGE_CONVENTION = "opencv"  # only matters to robosuite's own renderer; kept upright
        self.spec = spec
        self.views = tuple(views)
        self.size = size
        self.action_repeat = action_repeat
        self.episode_steps = episode_steps
        controller = load_composite_controller_config(controller="BASIC", robot="Panda")
        self._rng_state = np.random.RandomState(seed).get_state()
        self._env = self._with_own_rng(
            lambda: MVDLift(
                robots="Panda",
                controller_configs=controller,
                reward_shaping=True,
                use_camera_obs=False,
                use_object_obs=True,
                has_renderer=False,
                has_offscreen_renderer=False,
                control_freq=CONTROL_FREQ,
                horizon=10**9,  # the wrapper counts agent steps itself
                ignore_done=True,
                hard_reset=False,
            )
        )
        # construction already drew from the RNG (robosuite resets once inside); start over so the
        # first reset() equals reset(seed=seed)
        self._rng_state = np.random.RandomState(seed).get_state()
        self._model = self._env.sim.model._model
        self._data = self._env.sim.data._data
        self._cameras = {v: _CAMERAS[v][0] for v in self.views}
        self._renderer = CameraRenderer(
            self._model,
            size,
            list(self._cameras.values()),
            hide_geom_groups=(_COLLISION_GEOM_GROUP,),
            reflections=False,  # only the table legs reflect; skipping the mirror pass halves the cost
        )
        low, high = self._env.action_spec
        assert low.shape == (spec.action_dim,), (low.shape, spec.action_dim)
        self.action_low = np.full(spec.action_dim, -1.0, dtype=np.float32)
        self.action_high = np.full(spec.action_dim, 1.0, dtype=np.float32)
        self._state_keys = ("robot0_proprio-state", "object-state")
        self.state_dim = int(self._state(self._env._get_observations(force_update=True)).shape[0])
        self._t = 0
        self._needs_reset = True

    def _with_own_rng(self, fn):
        saved = np.random.get_state()
        np.random.set_state(self._rng_state)
        try:
            return fn()
        finally:
            self._rng_state = np.random.get_state()
            np.random.set_state(saved)

    def _state(self, obs) -> np.ndarray:
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in self._state_keys])

    def _images(self) -> dict[str, np.ndarray]:
        frames = self._renderer.render(self._data)
        return {v: frames[cam] for v, cam in self._cameras.items()}

    def reset(self, seed: int | None = None) -> StepResult:
        if seed is not None:
            self._rng_state = np.random.RandomState(seed).get_state()
        obs = self._with_own_rng(self._env.reset)
        self._t = 0
        self._needs_reset = False
        self._obs = obs
        return StepResult(images=self._images(), state=self._state(obs), info={"t": 0, "success": False})

    def step(self, action) -> StepResult:
        action = self._checked_action(action)
        reward = 0.0
        for _ in range(self.action_repeat):
            obs, r, _done, _info = self._env.step(action)
            reward += float(r)
        self._t += 1
        truncated = self._t >= self.episode_steps
        self._needs_reset = truncated
        self._obs = obs
        success = bool(self._env._check_success())
        return StepResult(
            images=self._images(),
            state=self._state(obs),
            reward=reward,
            terminated=False,  # Lift has no terminal state; success is reported in info
            truncated=truncated,
            info={"t": self._t, "success": success},
        )

    def expert_state(self) -> dict[str, np.ndarray]:
        """Positions the scripted expert (`envs/experts.py`) needs, from robosuite's latest
        observation and the eef site's rotation matrix (what the OSC controller rotates): privileged,
        never shown to the agent. `table_z` is the table top's height."""
        return {
            "cube_pos": np.asarray(self._obs["cube_pos"], dtype=np.float64),
            "eef_pos": np.asarray(self._obs["robot0_eef_pos"], dtype=np.float64),
            "eef_rot": self._data.site_xmat[self._env.robots[0].eef_site_id["right"]].reshape(3, 3).copy(),
            "table_z": np.asarray([self._env.table_offset[2]], dtype=np.float64),
        }


def make_lift_env(spec: TaskSpec, **kwargs) -> LiftMultiViewEnv:
    return LiftMultiViewEnv(spec, **kwargs)
