"""Tests of the scripted stacking demonstrator (osil.stacking.world.demonstrator)."""

from __future__ import annotations

import numpy as np
import pytest

import osil.stacking  # noqa: F401
from osil.stacking.world import outcomes
from osil.stacking.world import task as task_lib
from osil.stacking.world.demonstrator import DEFAULT_NOISE_STD, ScriptedPolicy, run_episode


def _episode(layout, seed, noise=0.0, start_stage=0):
    env = task_lib.load(layout, seed=seed, start_stage=start_stage)
    rng = np.random.default_rng(seed)
    pol = ScriptedPolicy.for_env(env, noise_std=noise, rng=rng if noise else None)
    return env, run_episode(env, pol, rng)


@pytest.mark.parametrize("layout,seed", [("ab", 0), ("ab", 1), ("a bc", 2), ("ab cd", 3),
                                         ("abc", 4)])
def test_stacks_one_and_two_stage_layouts(layout, seed):
    env, out = _episode(layout, seed)
    stages = env.task.layout.num_stages
    assert out["success"], (layout, seed, out["outcome"], out["stages_completed"])
    assert out["outcome"] == outcomes.Outcome.SUCCESS
    assert out["stages_completed"] == stages
    b = out["stage_boundaries"]
    assert len(b) == stages and b == sorted(b) and 0 < b[0] and b[-1] <= out["num_steps"]
    assert out["num_steps"] <= 70 * stages  # ~45-55 control steps per stage
    T = out["num_steps"]
    assert out["actions"].shape == (T, 4) and out["actions"].dtype == np.float32
    assert np.all(np.abs(out["actions"]) <= 1.0)
    obs = out["observations"]
    n = env.task.num_blocks
    assert obs["block_rel"].shape == (T + 1, n, 3) and obs["gripper_state"].shape == (T + 1, 2)
    assert obs["block_pos"].shape == (T + 1, n, 3) and obs["gripper_pos"].shape == (T + 1, 3)


@pytest.mark.parametrize("layout,seed", [("ab c", 5), ("abc", 6)])
def test_stacks_with_collection_noise(layout, seed):
    _, out = _episode(layout, seed, noise=DEFAULT_NOISE_STD)
    assert out["success"], (layout, seed, out["outcome"])


def test_start_stage_episode():
    env, out = _episode("abc de", 7, start_stage=2)
    assert out["success"]
    assert out["start_stage"] == 2 and len(out["stage_boundaries"]) == 1


def test_determinism_same_seed_same_actions():
    _, a = _episode("ab c", 11, noise=DEFAULT_NOISE_STD)
    _, b = _episode("ab c", 11, noise=DEFAULT_NOISE_STD)
    np.testing.assert_array_equal(a["actions"], b["actions"])
    np.testing.assert_array_equal(a["observations"]["block_pos"], b["observations"]["block_pos"])
    _, c = _episode("ab c", 12, noise=DEFAULT_NOISE_STD)
    assert a["actions"].shape != c["actions"].shape or not np.allclose(a["actions"],
                                                                         c["actions"])


def test_stateless_labels_from_observation_dict():
    """The action depends on the observation alone: relabelling stored observations in any
    order (as DAgger does) reproduces the noise-free actions of the rollout."""
    env = task_lib.load("ab", seed=0)
    pol = ScriptedPolicy.for_env(env)
    out = run_episode(env, pol)
    obs = out["observations"]
    T = out["num_steps"]
    fresh = ScriptedPolicy("ab", env.task.geometry)
    for t in np.random.default_rng(0).permutation(T)[:30]:
        o = {k: v[t] for k, v in obs.items()}
        np.testing.assert_array_equal(fresh.act(o), out["actions"][t])
        assert fresh.stage(o) in (0, 1)
    # works from a bare dict with only the keys it needs
    o = {k: obs[k][0] for k in ("block_pos", "gripper_pos", "gripper_state")}
    assert fresh(o).shape == (4,)


def test_noise_needs_generator():
    with pytest.raises(ValueError):
        ScriptedPolicy("ab", noise_std=0.1)
