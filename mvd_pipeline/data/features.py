"""The LeRobot feature schema every mvd dataset uses, and the check that an existing one matches.

One row t of a LeRobot dataset holds the observation at t, the action taken at t and what followed
it (`next.reward`, `next.done`), as lerobot's own gym recorders do. The sequence sampler shifts
action and reward by one step for the RSSM, which consumes (x_t, a_{t-1}, r_t).
"""

from __future__ import annotations

# lerobot's own key names. DONE: terminated or truncated, the episode ended after this step;
# TRUNCATED: ended by the time limit only, which Dreamer bootstraps through.
from lerobot.utils.constants import ACTION, DONE, OBS_IMAGES, REWARD, TRUNCATED
from lerobot.utils.constants import OBS_STATE as STATE

IMAGE_PREFIX = OBS_IMAGES + "."

__all__ = [
    "ACTION",
    "DONE",
    "IMAGE_PREFIX",
    "REWARD",
    "STATE",
    "TRUNCATED",
    "dataset_features",
    "image_key",
    "schema_mismatch",
    "views_of",
]


def image_key(view: str) -> str:
    return IMAGE_PREFIX + view


def views_of(features: dict) -> list[str]:
    """Camera names of a dataset, in the order its features list them."""
    return [
        k[len(IMAGE_PREFIX) :]
        for k, ft in features.items()
        if k.startswith(IMAGE_PREFIX) and ft.get("dtype") in ("video", "image")
    ]


def dataset_features(
    views: list[str] | tuple[str, ...],
    size: int,
    state_dim: int,
    action_dim: int,
    use_videos: bool,
    state_names: list[str] | None = None,
) -> dict:
    """state_names: one name per state dimension ("group.i", `TaskSpec.state_names`), or None."""
    if state_names is not None and len(state_names) != state_dim:
        raise ValueError(f"{len(state_names)} state names for a {state_dim}-dim state")
    image_dtype = "video" if use_videos else "image"
    features: dict = {
        image_key(v): {"dtype": image_dtype, "shape": (size, size, 3), "names": ["height", "width", "channels"]}
        for v in views
    }
    features[STATE] = {
        "dtype": "float32",
        "shape": (state_dim,),
        "names": None if state_names is None else list(state_names),
    }
    features[ACTION] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    features[REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    features[DONE] = {"dtype": "bool", "shape": (1,), "names": None}
    features[TRUNCATED] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def _signature(features: dict) -> dict[str, tuple[str, tuple[int, ...]]]:
    # lerobot adds its own bookkeeping columns and video info; compare only what we define.
    return {
        k: (("visual" if ft["dtype"] in ("video", "image") else ft["dtype"]), tuple(ft["shape"]))
        for k, ft in features.items()
        if k.startswith(IMAGE_PREFIX) or k in (STATE, ACTION, REWARD, DONE, TRUNCATED)
    }


def schema_mismatch(existing: dict, wanted: dict, existing_fps: float, wanted_fps: float) -> str | None:
    """A one-line description of why `wanted` cannot be appended to `existing`, or None."""
    if abs(float(existing_fps) - float(wanted_fps)) > 1e-6:
        return f"fps {existing_fps} on disk, {wanted_fps} requested"
    have, want = _signature(existing), _signature(wanted)
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing)}")
        if extra:
            parts.append(f"unexpected {', '.join(extra)}")
        return "features differ: " + "; ".join(parts)
    for key in want:
        if have[key] != want[key]:
            return f"feature {key} is {have[key][0]} {have[key][1]} on disk, {want[key][0]} {want[key][1]} requested"
    kinds = {existing[k]["dtype"] for k in existing if k.startswith(IMAGE_PREFIX)}
    wanted_kinds = {wanted[k]["dtype"] for k in wanted if k.startswith(IMAGE_PREFIX)}
    if kinds != wanted_kinds:
        return f"images are stored as {'/'.join(sorted(kinds))} on disk, {'/'.join(sorted(wanted_kinds))} requested"
    return None


def state_groups_of(feature: dict | None) -> list[tuple[str, int]]:
    """(group, size) in state order from an `observation.state` feature's names ("group.i", as
    `dataset_features` writes them); one group "state" when the names are absent or of another kind."""
    if not feature:
        return []
    dim = 1
    for n in feature.get("shape") or (0,):
        dim *= int(n)
    names = feature.get("names")
    if not isinstance(names, (list, tuple)) or len(names) != dim or not all(isinstance(n, str) for n in names):
        return [("state", dim)]
    groups: list[tuple[str, int]] = []
    for name in names:
        head, _, tail = name.rpartition(".")
        group = head if head and tail.isdigit() else name
        if groups and groups[-1][0] == group:
            groups[-1] = (group, groups[-1][1] + 1)
        else:
            groups.append((group, 1))
    if len({g for g, _ in groups}) != len(groups):  # a group split in two places: not ours
        return [("state", dim)]
    return groups
