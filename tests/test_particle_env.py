import dm_env
import numpy as np
import pytest

from osil.particle import env as P
from osil.particle.demonstrator import demonstrator_actions


@pytest.mark.parametrize("n", [2, 5, 10])
def test_specs_and_episode(n):
    env = P.load(n, target=1, seed=0)
    spec = env.observation_spec()
    assert spec["landmarks"].shape == (n, 2)
    ts = env.reset()
    assert ts.first()
    for key, s in spec.items():
        s.validate(ts.observation[key])
    steps = 0
    while not ts.last():
        ts = env.step(np.zeros(2, np.float32))
        steps += 1
    assert steps == P.EPISODE_STEPS
    assert ts.step_type == dm_env.StepType.LAST


@pytest.mark.parametrize("n", [0, 1, 11, 2.5])
def test_bad_number_of_landmarks(n):
    with pytest.raises(ValueError, match="between 2 and 10 landmarks"):
        P.load(n)


def test_configurations_are_separated_and_inside(rng):
    pos, lm = P.sample_configurations(rng, 500, 10)
    pts = np.concatenate([lm, pos[:, None]], axis=1)  # (E, N+1, 2)
    d = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
    d[:, np.arange(11), np.arange(11)] = np.inf
    assert d.min() >= P.MIN_SEPARATION
    assert np.abs(pts).max() <= P.SPAWN


def test_batched_matches_single_instance():
    single = P.ParticleReaching(4, target=2, seed=7)
    ts = single.reset()
    batch = P.BatchedParticleReaching(3, 4, np.random.default_rng(0))
    obs = batch.reset(np.array([2, 2, 2]),
                      np.repeat(ts.observation["position"][None], 3, 0),
                      np.repeat(ts.observation["landmarks"][None], 3, 0))
    actions = np.random.default_rng(3).uniform(-1, 1, size=(P.EPISODE_STEPS, 2))
    for a in actions:
        ts = single.step(a)
        obs, _, _ = batch.step(np.repeat(a[None], 3, 0))
        np.testing.assert_allclose(obs["position"][1], ts.observation["position"], atol=1e-6)
    assert batch.success()[0] == single.success()


def test_walls_stop_the_agent():
    env = P.BatchedParticleReaching(1, 2, np.random.default_rng(0))
    env.reset(np.array([0]))
    for _ in range(50):
        obs, _, _ = env.step(np.array([[1.0, 1.0]]))
    assert np.all(np.abs(obs["position"]) <= P.ARENA)


def test_success_radius_is_the_rule():
    env = P.BatchedParticleReaching(2, 2, np.random.default_rng(0))
    lm = np.array([[[0.5, 0.5], [-0.5, -0.5]]] * 2)
    r = P.SUCCESS_RADIUS
    env.reset(np.array([0, 0]), np.array([[0.5 + 0.9 * r, 0.5], [0.5 + 1.1 * r, 0.5]]), lm)
    assert env.success().tolist() == [True, False]


@pytest.mark.parametrize("n", [2, 10])
def test_demonstrator_reaches_and_is_deterministic(n):
    def run(seed, noise):
        rng = np.random.default_rng(seed)
        env = P.BatchedParticleReaching(300, n, rng)
        targets = np.arange(300) % n
        obs, done, acts = env.reset(targets), False, []
        while not done:
            a = demonstrator_actions(obs, targets, noise, rng)
            acts.append(a)
            obs, _, done = env.step(a)
        return env.success(), np.stack(acts)

    ok, a1 = run(5, 0.1)
    assert ok.all()
    _, a2 = run(5, 0.1)
    np.testing.assert_array_equal(a1, a2)
    ok0, a0 = run(5, 0.0)
    assert ok0.all() and not np.allclose(a0, a1)


def test_noise_needs_a_generator():
    obs = {"position": np.zeros((1, 2)), "velocity": np.zeros((1, 2)),
           "landmarks": np.ones((1, 2, 2))}
    with pytest.raises(ValueError, match="explicit rng"):
        demonstrator_actions(obs, np.array([0]), noise_std=0.1)
