"""Tests of the block-stacking composer environment (osil.stacking)."""

from __future__ import annotations

import itertools

import dm_env
import numpy as np
import pytest

import osil.stacking  # noqa: F401  (sets MUJOCO_GL before dm_control is imported)
from osil.stacking.world import entities, render
from osil.stacking.world import task as task_lib
from osil.stacking.world.layouts import LayoutError

LAYOUTS = {2: "ab", 5: "abc de", 10: "abc de fgh ij"}
OBS_KEYS = {"block_rel", "gripper_state", "block_pos", "block_quat", "gripper_pos"}


@pytest.fixture(scope="module")
def envs():
    return {n: task_lib.load(lay, seed=n) for n, lay in LAYOUTS.items()}


@pytest.mark.parametrize("n", sorted(LAYOUTS))
def test_specs_and_stepping(envs, n):
    env = envs[n]
    assert isinstance(env, dm_env.Environment)
    spec = env.observation_spec()
    assert set(spec) == OBS_KEYS
    shapes = {"block_rel": (n, 3), "gripper_state": (2,), "block_pos": (n, 3),
              "block_quat": (n, 4), "gripper_pos": (3,)}
    for k, shape in shapes.items():
        assert spec[k].shape == shape and spec[k].dtype == np.float32
    a_spec = env.action_spec()
    assert a_spec.shape == (4,)
    np.testing.assert_array_equal(a_spec.minimum, -1.0)
    np.testing.assert_array_equal(a_spec.maximum, 1.0)

    ts = env.reset()
    assert ts.first()
    rng = np.random.default_rng(0)
    for _ in range(8):
        for k, shape in shapes.items():
            v = ts.observation[k]
            assert v.shape == shape and v.dtype == np.float32 and np.all(np.isfinite(v))
        o = ts.observation
        np.testing.assert_allclose(o["block_rel"], o["block_pos"] - o["gripper_pos"], atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(o["block_quat"], axis=1), 1.0, atol=1e-4)
        ts = env.step(rng.uniform(-1, 1, 4))
        assert ts.mid()
        assert ts.reward in (0.0, 1.0) and ts.discount == 1.0


def test_action_moves_gripper_and_fingers(envs):
    env = envs[2]
    ts = env.reset()
    p0 = ts.observation["gripper_pos"].copy()
    for _ in range(5):
        ts = env.step(np.array([0.0, 0.0, -1.0, -1.0]))
    p1 = ts.observation["gripper_pos"]
    dz = p1[2] - p0[2]
    assert -5 * task_lib.MAX_DELTA - 0.01 < dz < -3 * task_lib.MAX_DELTA  # ~max speed down
    assert abs(p1[0] - p0[0]) < 0.01 and abs(p1[1] - p0[1]) < 0.01
    for _ in range(5):
        ts = env.step(np.array([0.0, 0.0, 0.0, -1.0]))
    state = ts.observation["gripper_state"]
    assert state[1] == -1.0 and state[0] < 0.01  # fingers closed on nothing
    for _ in range(8):
        ts = env.step(np.array([0.0, 0.0, 0.0, 1.0]))
    assert abs(ts.observation["gripper_state"][0] - task_lib.GRIPPER_OPENING) < 2e-3
    assert ts.observation["gripper_state"][1] == 1.0
    # zero action holds still
    p2 = ts.observation["gripper_pos"].copy()
    for _ in range(10):
        ts = env.step(np.zeros(4))
    np.testing.assert_allclose(ts.observation["gripper_pos"], p2, atol=3e-3)


def test_invalid_layout_raises_layout_error():
    for bad in ["", "aa", "ab  c3", "abk", "a b"]:
        with pytest.raises(LayoutError):
            task_lib.load(bad, seed=0)


def test_seeds_and_generators():
    a = task_lib.load("ab c", seed=3).reset().observation["block_pos"]
    b = task_lib.load("ab c", seed=3).reset().observation["block_pos"]
    c = task_lib.load("ab c", seed=np.random.default_rng(3)).reset().observation["block_pos"]
    d = task_lib.load("ab c", seed=np.random.default_rng(3)).reset().observation["block_pos"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c, d)
    assert not np.allclose(a, task_lib.load("ab c", seed=4).reset().observation["block_pos"])


def test_initialiser_no_overlap_and_in_reach(envs):
    env = envs[10]
    gp = None
    for _ in range(25):
        ts = env.reset()
        p = ts.observation["block_pos"].astype(np.float64)
        gp = ts.observation["gripper_pos"]
        for i, j in itertools.combinations(range(len(p)), 2):
            assert np.hypot(*(p[i, :2] - p[j, :2])) >= task_lib.MIN_SEPARATION - 1e-6
        np.testing.assert_allclose(p[:, 2], entities.TABLE_Z + entities.BLOCK_SIZE / 2,
                                   atol=1e-3)
        assert np.all((p[:, 0] >= task_lib.SPAWN_X[0]) & (p[:, 0] <= task_lib.SPAWN_X[1]))
        assert np.all((p[:, 1] >= task_lib.SPAWN_Y[0]) & (p[:, 1] <= task_lib.SPAWN_Y[1]))
        r = np.hypot(p[:, 0] - task_lib.SHOULDER_XY[0], p[:, 1] - task_lib.SHOULDER_XY[1])
        assert np.all(r <= task_lib.REACH + 1e-9)
        # the parked gripper is clear of every block
        assert np.all(np.abs(p[:, 0] - gp[0]) > 0.08)
    assert env.task.stages_completed() == 0


def test_episode_length_proportional_to_stages():
    env = task_lib.load("abc de", seed=0)  # 3 stages
    assert env.task.time_limit_steps == 3 * task_lib.STEPS_PER_STAGE
    env.task.set_start_stage(2)
    assert env.task.time_limit_steps == task_lib.STEPS_PER_STAGE
    env = task_lib.load("ab", seed=0, steps_per_stage=7)
    ts = env.reset()
    n = 0
    while not ts.last():
        ts = env.step(np.zeros(4))
        n += 1
    assert n == 7
    assert env.step(np.zeros(4)).first()  # dm_env: the step after LAST resets


@pytest.mark.parametrize("k", [1, 2, 3])
def test_start_stage(k):
    env = task_lib.load("abc de", seed=k, start_stage=k)
    hold = np.array([0.0, 0.0, 0.0, 1.0])
    for _ in range(2):  # two episodes
        ts = env.reset()
        for _ in range(15):  # offset towers settle in ~10 control steps
            ts = env.step(hold)
            if ts.last():
                break
        assert env.task.stages_completed() == k
        speeds = env.task.block_speeds()
        assert np.all(speeds < 0.02)
        if k == 3:  # every stage done: success (episode ends) once settled
            assert ts.last() and ts.reward == 1.0
        else:
            assert ts.mid()
    # set_start_stage on an existing environment
    env.task.set_start_stage(0)
    env.reset()
    for _ in range(3):
        env.step(hold)
    assert env.task.stages_completed() == 0
    with pytest.raises(ValueError):
        env.task.set_start_stage(4)


def test_tall_tower_start_stage_is_stable():
    env = task_lib.load("abcdefghi", seed=0, start_stage=7)  # 8-block tower + 1 block
    env.reset()
    for _ in range(25):
        env.step(np.array([0.0, 0.0, 0.0, 1.0]))
    assert env.task.stages_completed() == 7
    assert np.all(env.task.block_speeds() < 0.02)


@pytest.mark.skipif(not render.gl_available(), reason=render.gl_unavailable_reason())
def test_render_frames_and_video(envs, tmp_path):
    env = envs[5]
    env.reset()
    img = render.frame(env, height=120, width=160)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.std() > 5  # not blank
    for cam in ("top", "side"):
        assert render.frame(env, cam, height=60, width=80).shape == (60, 80, 3)
    frames = [img, render.frame(env, height=120, width=160)]
    path = render.video(frames, tmp_path / "clip.gif", fps=10)
    assert (tmp_path / "clip.gif").stat().st_size > 0 and path.endswith(".gif")
