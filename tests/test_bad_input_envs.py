"""Malformed actions and constructor arguments are refused by both environments.

A refused action raises ``ValueError`` naming the problem and leaves the environment exactly as
it was: every test steps a twin environment (same seed) that never got the bad action and
asserts bit-identical timesteps and state afterwards.
"""

from __future__ import annotations

import dm_env
import numpy as np
import pytest

import osil.stacking  # noqa: F401  (sets MUJOCO_GL before dm_control is imported)
from osil.particle import env as P
from osil.stacking.world import task as task_lib


# ----------------------------------------------------------------------------- bad actions
# (action, message) pairs shared by both environments; ``n`` is the action size.
def _bad_actions(n: int) -> list:
    def a(i, v):
        x = np.zeros(n)
        x[i] = v
        return x

    return [
        pytest.param(a(0, np.nan), "action contains NaN at index 0", id="nan"),
        pytest.param(a(1, np.inf), "action contains inf at index 1", id="inf"),
        pytest.param(a(0, -np.inf), "action contains -inf at index 0", id="-inf"),
        pytest.param(np.float32(np.nan) * np.ones(n, np.float32), "NaN at index 0", id="nan32"),
        pytest.param(None, r"action must be an array of numbers, got None \(dtype object\)",
                     id="none"),
        pytest.param("ab" * n, "action must be an array of numbers, got 'ab", id="string"),
        pytest.param(["0"] * n, "action must be an array of numbers", id="strings"),
        pytest.param([0.0] * (n - 1) + [None], "must be an array of numbers.*dtype object",
                     id="object"),
        pytest.param(np.ones(n, bool), "must be an array of numbers.*dtype bool", id="bool"),
        pytest.param(np.ones(n, complex), "must be an array of numbers.*complex", id="complex"),
        pytest.param([[0.0, 0.0], [0.0]], "action is not an array of numbers", id="ragged"),
        pytest.param(np.zeros(1), rf"action has shape \(1,\) but action_spec is \({n},\)",
                     id="shape1"),
        pytest.param(0.5, rf"action has shape \(\) but action_spec is \({n},\)", id="scalar"),
        pytest.param(np.zeros((2, 2)), r"action has shape \(2, 2\) but", id="shape2x2"),
        pytest.param(np.zeros((1, n)), rf"action has shape \(1, {n}\) but", id="batched"),
        pytest.param(np.zeros(n + 1), rf"action has shape \({n + 1},\) but", id="one_more"),
    ]


BAD_PARTICLE_ACTIONS = _bad_actions(2)
BAD_STACKING_ACTIONS = _bad_actions(4) + [
    pytest.param(np.zeros(3), r"action has shape \(3,\) but action_spec is \(4,\)", id="shape3"),
    pytest.param([0.1, 0.2, 0.3, np.nan], r"action contains NaN at index 3 \(grip\)",
                 id="nan_grip"),
    pytest.param([0.1, 0.2, 0.3, -np.inf], r"-inf at index 3 \(grip\)", id="-inf_grip"),
]


def _arg_table(rows):
    """``(kwargs, exception, message)`` rows as params named after the argument."""
    return [pytest.param(kw, exc, msg, id=",".join(f"{k}={v!r}" for k, v in kw.items()))
            for kw, exc, msg in rows]


def _assert_same_timestep(ts, ref):
    assert ts.step_type == ref.step_type
    assert ts.reward == ref.reward and ts.discount == ref.discount
    assert ts.observation.keys() == ref.observation.keys()
    for k in ref.observation:
        np.testing.assert_array_equal(ts.observation[k], ref.observation[k], err_msg=k)


def _actions(n: int, count: int, seed: int = 0) -> np.ndarray:
    # Some components beyond the bounds, to exercise the clipping too.
    return np.random.default_rng(seed).uniform(-1.2, 1.2, size=(count, n))


# ----------------------------------------------------------------------------- particle
def _particle_twins():
    return [P.ParticleReaching(4, seed=5, episode_steps=6) for _ in range(2)]


def _particle_state(env):
    b = env._batch
    return (b.position.copy(), b.velocity.copy(), b.landmarks.copy(), b.targets.copy(), b.t,
            env._needs_reset)


def _assert_same_particle(env, twin):
    for x, y in zip(_particle_state(env), _particle_state(twin), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("bad, message", BAD_PARTICLE_ACTIONS)
def test_particle_refuses_bad_action_and_keeps_state(bad, message):
    env, twin = _particle_twins()
    _assert_same_timestep(env.reset(), twin.reset())
    before, after = _actions(2, 2), _actions(2, 6, seed=1)
    for a in before:
        env.step(a), twin.step(a)
    with pytest.raises(ValueError, match=message):
        env.step(bad)
    _assert_same_particle(env, twin)
    # 2 + 4 steps end the episode (LAST), the 7th starts the next one: still in lockstep.
    kinds = []
    for a in after:
        ts = env.step(a)
        _assert_same_timestep(ts, twin.step(a))
        kinds.append(ts.step_type)
    assert kinds[3] == dm_env.StepType.LAST and kinds[4] == dm_env.StepType.FIRST
    _assert_same_particle(env, twin)


@pytest.mark.parametrize("bad, message", [p for p in BAD_PARTICLE_ACTIONS
                                          if p.id in {"nan", "none", "shape1", "scalar"}])
def test_particle_refuses_bad_action_on_the_resetting_step(bad, message):
    env, twin = _particle_twins()
    with pytest.raises(ValueError, match=message):  # never reset: this step would reset
        env.step(bad)
    _assert_same_timestep(env.step(np.zeros(2)), twin.step(np.zeros(2)))
    for a in _actions(2, 6):
        ts = env.step(a)
        _assert_same_timestep(ts, twin.step(a))
    assert ts.last()
    with pytest.raises(ValueError, match=message):  # after LAST: this step would reset
        env.step(bad)
    ts = env.step(np.zeros(2))
    assert ts.first()
    _assert_same_timestep(ts, twin.step(np.zeros(2)))
    _assert_same_particle(env, twin)


def _batched_twins(num_envs=3):
    out = []
    for _ in range(2):
        env = P.BatchedParticleReaching(num_envs, 4, np.random.default_rng(2), episode_steps=5)
        env.reset(np.arange(num_envs) % 4)
        out.append(env)
    return out


def _batched_state(env):
    return (env.position.copy(), env.velocity.copy(), env.landmarks.copy(), env.t)


BAD_BATCHED_ACTIONS = [
    pytest.param(np.zeros((2, 2)), r"actions has shape \(2, 2\) but must be \(num_envs, 2\) = "
                 r"\(3, 2\)", id="fewer_envs"),
    pytest.param(np.zeros((4, 2)), r"actions has shape \(4, 2\)", id="more_envs"),
    pytest.param(np.zeros((3, 3)), r"actions has shape \(3, 3\)", id="wide"),
    pytest.param(np.zeros((3, 2, 1)), r"actions has shape \(3, 2, 1\)", id="extra_dim"),
    pytest.param(np.zeros(2), r"actions has shape \(2,\)", id="single_action"),
    pytest.param(np.zeros(3), r"actions has shape \(3,\)", id="flat"),
    pytest.param(0.0, r"actions has shape \(\)", id="scalar"),
    pytest.param(np.array([[0, 0], [0, np.nan], [0, 0]]), r"actions contains NaN at index "
                 r"\(1, 1\)", id="nan"),
    pytest.param(np.array([[0, 0], [0, 0], [np.inf, 0]]), r"inf at index \(2, 0\)", id="inf"),
    pytest.param(None, "actions must be an array of numbers", id="none"),
    pytest.param([["a", "b"]] * 3, "actions must be an array of numbers", id="strings"),
    pytest.param([[0.0, None]] * 3, "actions must be an array of numbers", id="object"),
]


@pytest.mark.parametrize("bad, message", BAD_BATCHED_ACTIONS)
def test_batched_particle_refuses_bad_actions_and_keeps_state(bad, message):
    env, twin = _batched_twins()
    for a in _actions(6, 2):
        env.step(a.reshape(3, 2)), twin.step(a.reshape(3, 2))
    with pytest.raises(ValueError, match=message):
        env.step(bad)
    for x, y in zip(_batched_state(env), _batched_state(twin), strict=True):
        np.testing.assert_array_equal(x, y)
    for a in _actions(6, 3, seed=1):
        (o1, r1, d1), (o2, r2, d2) = env.step(a.reshape(3, 2)), twin.step(a.reshape(3, 2))
        assert d1 == d2
        np.testing.assert_array_equal(r1, r2)
        for k in o2:
            np.testing.assert_array_equal(o1[k], o2[k])
    assert d1  # 2 + 3 steps: the episode is over, as in the twin


def test_particle_clips_finite_out_of_range_actions():
    env, twin = _particle_twins()
    env.reset(), twin.reset()
    for big, clipped in [([5.0, -5.0], [1.0, -1.0]), ([1e300, -3], [1, -1]), ([7, 0], [1, 0])]:
        _assert_same_timestep(env.step(np.array(big)), twin.step(np.array(clipped)))
    b, bt = _batched_twins()
    o, _, _ = b.step(np.full((3, 2), 9.0))
    ot, _, _ = bt.step(np.ones((3, 2)))
    np.testing.assert_array_equal(o["velocity"], ot["velocity"])


BAD_PARTICLE_ARGS = [
    ({"num_landmarks": 1}, ValueError, "between 2 and 10 landmarks, got 1"),
    ({"num_landmarks": 2.5}, ValueError, "between 2 and 10 landmarks, got 2.5"),
    ({"num_landmarks": "3"}, ValueError, "between 2 and 10 landmarks, got '3'"),
    ({"target": 1.5}, TypeError, r"target must be an integer, got 1.5 \(float\)"),
    ({"target": "1"}, TypeError, "target must be an integer, got '1'"),
    ({"target": True}, TypeError, "target must be an integer, got True"),
    ({"target": 4}, ValueError, "target must be >= 0 and <= 3, got 4"),
    ({"target": -1}, ValueError, "target must be >= 0 and <= 3, got -1"),
    ({"seed": "abc"}, TypeError, "seed must be an integer, got 'abc'"),
    ({"seed": 1.5}, TypeError, "seed must be an integer, got 1.5"),
    ({"seed": -1}, ValueError, "seed must be >= 0 and <= 4294967295, got -1"),
    ({"seed": 2**40}, ValueError, f"seed must be >= 0 and <= 4294967295, got {2**40}"),
    ({"seed": [1, 2]}, TypeError, r"seed must be an integer, got \[1, 2\] \(list\)"),
    ({"episode_steps": 0}, ValueError, "episode_steps must be >= 1, got 0"),
    ({"episode_steps": -5}, ValueError, "episode_steps must be >= 1, got -5"),
    ({"episode_steps": 2.5}, TypeError, "episode_steps must be an integer, got 2.5"),
]


@pytest.mark.parametrize("make", [P.ParticleReaching, P.load], ids=["class", "load"])
@pytest.mark.parametrize("kwargs, exc, message", _arg_table(BAD_PARTICLE_ARGS))
def test_particle_constructor_refuses_bad_arguments(make, kwargs, exc, message):
    kwargs = {"num_landmarks": 4, **kwargs}
    with pytest.raises(exc, match=message):
        make(kwargs.pop("num_landmarks"), **kwargs)


BAD_BATCHED_ARGS = [
    ({"num_envs": 0}, ValueError, "num_envs must be >= 1, got 0"),
    ({"num_envs": 2.0}, TypeError, "num_envs must be an integer, got 2.0"),
    ({"num_landmarks": 11}, ValueError, "between 2 and 10 landmarks, got 11"),
    ({"rng": None}, TypeError, "rng must be a numpy.random.Generator or RandomState, got None"),
    ({"rng": 0}, TypeError, r"rng must be .* got 0 \(int\)"),
    ({"episode_steps": 0}, ValueError, "episode_steps must be >= 1, got 0"),
]


@pytest.mark.parametrize("kwargs, exc, message", _arg_table(BAD_BATCHED_ARGS))
def test_batched_particle_constructor_refuses_bad_arguments(kwargs, exc, message):
    kwargs = {"num_envs": 2, "num_landmarks": 3, "rng": np.random.default_rng(0), **kwargs}
    with pytest.raises(exc, match=message):
        P.BatchedParticleReaching(**kwargs)


@pytest.mark.parametrize("seed", [0, np.int64(7), 2**32 - 1, None, np.random.default_rng(3),
                                  np.random.RandomState(5), np.random.SeedSequence(4)],
                         ids=["0", "int64", "max", "none", "generator", "randomstate",
                              "seedsequence"])
def test_particle_accepts_good_seeds(seed):
    env = P.load(3, target=np.int64(2), seed=seed, episode_steps=np.int32(3))
    assert env.reset().first() and env.target == 2
    b = P.BatchedParticleReaching(np.int64(2), 3, np.random.RandomState(0))
    b.reset(np.array([0, 1]))
    b.step(np.zeros((2, 2)))


def test_particle_same_int_seed_same_episodes():
    a, b = P.load(3, seed=2**32 - 1), P.load(3, seed=np.uint32(2**32 - 1))
    _assert_same_timestep(a.reset(), b.reset())


# ----------------------------------------------------------------------------- stacking
STEPS = 6  # steps_per_stage of the twins: "ab" has one stage, so episodes of 6 steps


def _stacking_twins():
    return [task_lib.load("ab", seed=11, steps_per_stage=STEPS) for _ in range(2)]


def _assert_same_stacking(env, twin):
    d, e = env.physics.data, twin.physics.data
    for name in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart"):
        np.testing.assert_array_equal(getattr(d, name), getattr(e, name), err_msg=name)
    assert d.time == e.time
    assert env.task.num_steps == twin.task.num_steps
    assert env.task._grip_cmd == twin.task._grip_cmd
    assert env._reset_next_step == twin._reset_next_step
    obs, ref = env.task.observe(), twin.task.observe()
    for k in ref:
        np.testing.assert_array_equal(obs[k], ref[k], err_msg=k)


@pytest.fixture
def stacking_twins():
    return _stacking_twins()


@pytest.mark.parametrize("bad, message", BAD_STACKING_ACTIONS)
def test_stacking_refuses_bad_action_and_keeps_state(stacking_twins, bad, message):
    env, twin = stacking_twins
    _assert_same_timestep(env.reset(), twin.reset())
    # Fingers open before: a NaN grip, once read as "close", would show in the grip command too.
    for a in _actions(4, 2) * [1, 1, 1, 0] + [0, 0, 0, 1]:
        env.step(a), twin.step(a)
    with pytest.raises(ValueError, match=message):
        env.step(bad)
    _assert_same_stacking(env, twin)
    kinds = []
    for a in _actions(4, STEPS - 1, seed=1):
        ts = env.step(a)
        _assert_same_timestep(ts, twin.step(a))
        kinds.append(ts.step_type)
    assert kinds[-2] == dm_env.StepType.LAST and kinds[-1] == dm_env.StepType.FIRST
    _assert_same_stacking(env, twin)


def test_stacking_refuses_bad_action_on_the_resetting_step(stacking_twins):
    env, twin = stacking_twins
    hold = np.array([0.0, 0.0, 0.0, 1.0])
    bad = [0.0, 0.0, np.nan, 1.0]
    with pytest.raises(ValueError, match="NaN at index 2"):  # never reset: this would reset
        env.step(bad)
    ts = env.step(hold)
    assert ts.first()
    _assert_same_timestep(ts, twin.step(hold))
    for a in _actions(4, STEPS):
        ts = env.step(a)
        _assert_same_timestep(ts, twin.step(a))
    assert ts.last()
    for b in (bad, None, np.zeros(5)):  # after LAST: this step would reset
        with pytest.raises(ValueError, match="action"):
            env.step(b)
    _assert_same_stacking(env, twin)
    ts = env.step(hold)
    assert ts.first()
    _assert_same_timestep(ts, twin.step(hold))
    _assert_same_timestep(env.step(hold), twin.step(hold))
    _assert_same_stacking(env, twin)


def test_stacking_before_step_checks_too(stacking_twins):
    """composer.Environment calls ``task.before_step`` with the raw action."""
    env, twin = stacking_twins
    env.reset(), twin.reset()
    for bad, message in [([0.1, 0.1, 0.1, np.nan], "NaN at index 3"), (np.zeros(5), "shape")]:
        with pytest.raises(ValueError, match=message):
            env.task.before_step(env.physics, bad, None)
        _assert_same_stacking(env, twin)


def test_stacking_keeps_clipping_finite_out_of_range_actions(stacking_twins):
    env, twin = stacking_twins
    env.reset(), twin.reset()
    pairs = [([3.0, -3.0, 2.0, 0.5], [1.0, -1.0, 1.0, 1.0]),
             ([1e300, 0.0, -7.0, -9.0], [1.0, 0.0, -1.0, -1.0]),
             (np.array([2, -2, 0, 5]), [1.0, -1.0, 0.0, 1.0])]  # an int array works too
    for big, clipped in pairs:
        _assert_same_timestep(env.step(big), twin.step(np.array(clipped, np.float32)))
    _assert_same_stacking(env, twin)


BAD_STACKING_ARGS = [
    ({"start_stage": 1.7}, TypeError, r"start_stage must be an integer, got 1.7 \(float\)"),
    ({"start_stage": "1"}, TypeError, r"start_stage must be an integer, got '1' \(str\)"),
    ({"start_stage": 2}, ValueError, "start_stage must be >= 0 and <= 1, got 2"),
    ({"start_stage": -1}, ValueError, "start_stage must be >= 0 and <= 1, got -1"),
    ({"steps_per_stage": 0}, ValueError, "steps_per_stage must be >= 1, got 0"),
    ({"steps_per_stage": -5}, ValueError, "steps_per_stage must be >= 1, got -5"),
    ({"steps_per_stage": 2.5}, TypeError, "steps_per_stage must be an integer, got 2.5"),
    ({"seed": "abc"}, TypeError, "seed must be an integer, got 'abc'"),
    ({"seed": 1.5}, TypeError, "seed must be an integer, got 1.5"),
    ({"seed": -1}, ValueError, "seed must be >= 0 and <= 4294967295, got -1"),
    ({"seed": 2**40}, ValueError, f"seed must be >= 0 and <= 4294967295, got {2**40}"),
    ({"block_size": 0.0}, ValueError, "block_size must be > 0.0 and < 0.085, got 0.0"),
    ({"block_size": -0.05}, ValueError, "block_size must be > 0.0 and < 0.085, got -0.05"),
    ({"block_size": 0.1}, ValueError, "block_size must be > 0.0 and < 0.085, got 0.1"),
    ({"block_size": float("nan")}, ValueError, "block_size must be finite, got nan"),
    ({"block_size": "5cm"}, TypeError, "block_size must be a number, got '5cm'"),
    ({"block_mass": 0.0}, ValueError, "block_mass must be > 0.0, got 0.0"),
    ({"block_mass": -1}, ValueError, "block_mass must be > 0.0, got -1.0"),
    ({"max_delta": 0}, ValueError, "max_delta must be > 0.0, got 0.0"),
    ({"max_delta": float("inf")}, ValueError, "max_delta must be finite, got inf"),
    ({"noslip_iterations": -1}, ValueError, "noslip_iterations must be >= 0, got -1"),
    ({"noslip_iterations": 1.5}, TypeError, "noslip_iterations must be an integer, got 1.5"),
    ({"min_separation": -0.1}, ValueError, "min_separation must be >= 0.0, got -0.1"),
    ({"tower_jitter": -0.001}, ValueError, "tower_jitter must be >= 0.0, got -0.001"),
    ({"yaw_jitter": float("nan")}, ValueError, "yaw_jitter must be finite, got nan"),
    ({"terminate_on_outcome": "no"}, TypeError, "terminate_on_outcome must be a bool, got 'no'"),
]


@pytest.mark.parametrize("kwargs, exc, message", _arg_table(BAD_STACKING_ARGS))
def test_stacking_load_refuses_bad_arguments(kwargs, exc, message):
    with pytest.raises(exc, match=message):
        task_lib.load("ab", **kwargs)
    if "seed" not in kwargs:
        with pytest.raises(exc, match=message):
            task_lib.StackingTask("ab", **kwargs)


def test_stacking_set_start_stage_refuses_bad_stages(stacking_twins):
    env, _ = stacking_twins
    for k, exc in [(1.7, TypeError), ("1", TypeError), (2, ValueError), (-1, ValueError),
                   (True, TypeError)]:
        with pytest.raises(exc, match="start_stage"):
            env.task.set_start_stage(k)
        assert env.task.start_stage == 0
    env.task.set_start_stage(np.int64(1))
    assert env.task.start_stage == 1 and env.task.time_limit_steps == STEPS


@pytest.mark.parametrize("seed", [np.uint32(2**32 - 1), None, np.random.default_rng(3),
                                  np.random.RandomState(4)],
                         ids=["max", "none", "generator", "randomstate"])
def test_stacking_accepts_good_seeds(seed):
    env = task_lib.load("ab", seed=seed, start_stage=np.int64(0), steps_per_stage=np.int32(3),
                        block_size=np.float32(0.05), terminate_on_outcome=np.bool_(True))
    assert env.reset().first() and env.step(np.zeros(4)).mid()
