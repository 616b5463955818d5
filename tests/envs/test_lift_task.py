"""robosuite Lift tasks, checked in a separate process (see lift_probe.py for why)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = Path(__file__).with_name("lift_probe.py")


@pytest.fixture(scope="module")
def probe() -> dict:
    proc = subprocess.run([sys.executable, str(PROBE)], capture_output=True, text=True, timeout=300)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("PROBE ")]
    assert proc.returncode == 0 and lines, f"probe failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("PROBE ") :])


pytestmark = pytest.mark.slow


def test_lift_views_shapes_and_dtypes(probe):
    assert probe["views"] == ["front", "side"] == probe["declared_views"]["lift"]
    assert probe["shapes"] == {"front": [64, 64, 3], "side": [64, 64, 3]}
    assert probe["dtypes"] == {"front": "uint8", "side": "uint8"}
    assert probe["views_differ"]
    assert probe["min_std"] > 10  # real pictures, not blank frames


def test_lift_state_and_actions(probe):
    assert probe["state_dim"] == 53 and probe["state_shape"] == [53]
    assert probe["state_dtype"] == "float32"
    assert probe["action_low"] == [-1.0] * 7 and probe["action_high"] == [1.0] * 7
    assert probe["first_reward"] == 0.0


def test_lift_deterministic(probe):
    assert probe["same_seed_same_frames"]
    assert probe["same_seed_other_env_same_frames"]
    assert probe["constructor_seed_first_reset"]
    assert probe["other_seed_differs"]


def test_lift_scripted_grasp_gets_shaped_reward_and_success(probe):
    # reaching earns shaped reward > 0 from the first step; grasp + lift reaches the maximum of 1
    assert 0 < probe["scripted_first_reward"] < 0.5
    assert probe["scripted_max_reward"] == pytest.approx(1.0)
    assert probe["scripted_success"] and probe["scripted_cube_z"] > 0.86
    assert all(change > 2 for change in probe["views_change"].values())  # both cameras see the arm move


def test_lift_single_and_episode_cap(probe):
    assert probe["single_views"] == ["front"] and probe["single_shape"] == [32, 32, 3]
    assert probe["truncated_flags"] == [False, False, False, True]


def test_lift_gym_env(probe):
    assert probe["gym_reset_in_space"] and probe["gym_step_in_space"]
    assert probe["gym_render_shape"] == [64, 64, 3]


def test_lift_process_never_loads_dm_control(probe):
    assert probe["robosuite_only"]
