"""Fast offscreen rendering shared by the DMC and robosuite tasks.

Both simulators are MuJoCo underneath, so every task renders the same way: one `mujoco.Renderer`
per environment, sized exactly to the requested image, drawing each named camera once per agent
step. Neither dm_control's nor robosuite's own renderer is used (they are ~10x slower at 64x64 and
they fight over the EGL context when both live in one process).

Speed settings (measured on CPU/llvmpipe, 64x64): multisampling off (`OFFSCREEN_SAMPLES`, or
`$MVD_RENDER_SAMPLES`), a small shadow map and an offscreen buffer of exactly `size` x `size`;
together ~8x faster than dm_control's `physics.render` at its defaults. They must be set on the model
*before* the GL context is made.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import weakref
from collections.abc import Sequence

import mujoco  # mvd_pipeline/__init__.py has set MUJOCO_GL; only the simulator modules import this one
import numpy as np

from mvd_pipeline.errors import UserError

# Small but non-zero: shadows help depth perception (the pendulum's bob above the floor, the cube on
# the table) and a 256 map costs ~1 ms per frame at 64x64; 0 would turn shadows off.
SHADOW_SIZE = 256
# Multisampling off. MuJoCo's default of 4 draws the 2-pixel reacher arm anti-aliased but cuts
# reacher_blind's env steps/s 2.2-3x (`bench/bench_envs.py --samples 4`; docs/speed.md).
OFFSCREEN_SAMPLES = 0
# The environment variable that overrides it for every renderer of a run, the actor's and the
# evaluator's processes included (they inherit it): e.g. MVD_RENDER_SAMPLES=4 for MuJoCo's default.
RENDER_SAMPLES_VARIABLE = "MVD_RENDER_SAMPLES"

_LIVE: weakref.WeakSet = weakref.WeakSet()  # renderers not yet closed
_ATEXIT_REGISTERED = False


def _close_all() -> None:
    # Runs before mujoco.egl's own atexit eglTerminate (registered earlier, so it runs later):
    # freeing a context after the display is gone prints EGL tracebacks at interpreter exit.
    for renderer in list(_LIVE):
        renderer.close()


def look_at(pos: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)):
    """Orientation of a MuJoCo camera at `pos` looking at `target`.

    MuJoCo cameras look along their local -z with +y up and +x to the right. Returns `(xyaxes, quat)`:
    `xyaxes` (6 floats, for XML `xyaxes=`) and `quat` (w, x, y, z, for `model.cam_quat`).
    """
    pos, target, up = (np.asarray(v, dtype=np.float64) for v in (pos, target, up))
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: `up` is parallel to the viewing direction; pass another `up`")
    right /= np.linalg.norm(right)
    z_axis = -forward
    y_axis = np.cross(z_axis, right)
    rot = np.stack([right, y_axis, z_axis], axis=1)  # columns: camera axes in world frame
    quat = _mat2quat(rot)
    return np.concatenate([right, y_axis]), quat


def _mat2quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).reshape(-1))
    return quat


def offscreen_samples() -> int:
    """The multisampling new renderers get: $MVD_RENDER_SAMPLES if set, else `OFFSCREEN_SAMPLES`."""
    raw = os.environ.get(RENDER_SAMPLES_VARIABLE)
    if raw is None:
        return OFFSCREEN_SAMPLES
    if not raw.strip().isdecimal():
        raise UserError(
            f"{RENDER_SAMPLES_VARIABLE}={raw!r} is not a number of samples: set it to 0 (off) or e.g. 4, or unset it"
        )
    return int(raw)


def configure_offscreen(model, size: int, shadow_size: int = SHADOW_SIZE) -> None:
    """Set the model's visual options for fast small renders (before any GL context exists)."""
    model.vis.global_.offwidth = size
    model.vis.global_.offheight = size
    model.vis.quality.offsamples = offscreen_samples()
    model.vis.quality.shadowsize = shadow_size


class CameraRenderer:
    """Renders named cameras of one MuJoCo model into upright (size, size, 3) uint8 arrays."""

    def __init__(
        self,
        model,
        size: int,
        cameras: Sequence[str],
        hide_geom_groups: Sequence[int] = (),
        reflections: bool = True,
    ):
        self._mujoco = mujoco
        missing = [c for c in cameras if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if missing:
            raise ValueError(f"cameras not in the model: {missing}")
        configure_offscreen(model, size)
        self.model = model
        self.size = size
        self.cameras = tuple(cameras)
        self._renderer = mujoco.Renderer(model, height=size, width=size)
        global _ATEXIT_REGISTERED
        if not _ATEXIT_REGISTERED:  # after the first GL context exists, see _close_all
            atexit.register(_close_all)
            _ATEXIT_REGISTERED = True
        _LIVE.add(self)
        self._option = mujoco.MjvOption()
        for group in hide_geom_groups:
            self._option.geomgroup[group] = 0
        if not reflections:  # a reflective material makes MuJoCo draw the scene twice
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render(self, data) -> dict[str, np.ndarray]:
        """One image per camera for the current state of `data` (fresh arrays, safe to keep)."""
        frames = {}
        try:
            for cam in self.cameras:
                self._renderer.update_scene(data, camera=cam, scene_option=self._option)
                frames[cam] = self._renderer.render()  # upright, new array each call
        except ctypes.ArgumentError as e:
            # A Ctrl-C or SIGTERM (raised as KeyboardInterrupt, signals.py) that lands while ctypes
            # converts an argument of an EGL call comes out as ctypes.ArgumentError; give it back as the
            # interrupt it is, so every stage stops cleanly on it.
            if isinstance(e.__context__, KeyboardInterrupt) or "KeyboardInterrupt" in str(e):
                raise KeyboardInterrupt from None
            raise
        return frames

    def close(self) -> None:
        _LIVE.discard(self)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def blind(image: np.ndarray, half: str) -> np.ndarray:
    """A copy of `image` with its `half` ('left' or 'right') filled black; size unchanged."""
    out = image.copy()
    mid = image.shape[1] // 2
    if half == "right":
        out[:, mid:] = 0
    elif half == "left":
        out[:, :mid] = 0
    else:
        raise ValueError(f"half must be 'left' or 'right', not {half!r}")
    return out
