"""Particle reaching (paper Appendix A) as a dm_env environment, plus a batched numpy variant.

A point mass in the square arena ``[-1, 1]^2`` is driven by a 2-D force. ``N`` landmarks
(``2 <= N <= 10``) lie in the arena; a *task* is the identity of the landmark to reach (its index
in the observation). Agent and landmark positions are drawn anew every episode.

Observation (a dict; arrays float32):

* ``position`` ``(2,)``: the agent's position;
* ``velocity`` ``(2,)``: its velocity. The paper lists only positions; with force control the
  position alone is not a Markov state, so the velocity is observed too;
* ``landmarks`` ``(N, 2)``: landmark positions, in task-identity order.

Action: ``(2,)`` force in ``[-1, 1]``. Every action is checked before any state changes: it must
be numeric (not bool, None, strings or objects), of exactly the spec's shape and finite, else
``ValueError`` and the environment is as before the call. Finite values outside ``[-1, 1]`` are
clipped rather than refused: noisy demonstrators and regression policies overshoot the bounds
by design, and a saturated force is the physical reading of such an action.
Dynamics (semi-implicit Euler, step ``DT``): ``v <- v + DT * (FORCE_SCALE * a - DAMPING * v)``,
``x <- x + DT * v``; the arena walls stop the agent (position clipped, that velocity component
zeroed).

Success: at the end of the episode (after ``episode_steps`` actions) the agent is within
``SUCCESS_RADIUS`` of the target landmark. Landmarks are at least ``MIN_SEPARATION`` apart (three
success radii), so at most one landmark can be within the radius. The reward is 1 on every step
where the agent is within the radius of the target, else 0.
"""

from __future__ import annotations

import dm_env
import numpy as np
from dm_env import specs

from osil.validate import check_action, check_int, check_seed
from osil.validate import short_repr as _short

MIN_LANDMARKS = 2
MAX_LANDMARKS = 10
DT = 0.1  # seconds per control step
FORCE_SCALE = 2.0  # acceleration of a full-force action (unit mass)
DAMPING = 1.0  # viscous damping: top speed FORCE_SCALE / DAMPING = 2 arena units/s
ARENA = 1.0  # the arena is [-ARENA, ARENA]^2
SPAWN = 0.9  # agent and landmarks start inside [-SPAWN, SPAWN]^2, clear of the walls
SUCCESS_RADIUS = 0.1
MIN_SEPARATION = 0.3  # between landmarks and from the agent's start: 3 success radii
EPISODE_STEPS = 50  # 5 s; the scripted demonstrator needs about 30 from the farthest start
_MAX_REJECTIONS = 1000  # resampling rounds per point before giving up (never reached at N=10)


def check_num_landmarks(n: int) -> int:
    """Validate a number of landmarks; returns it as an int."""
    if not isinstance(n, (int, np.integer)) or not MIN_LANDMARKS <= n <= MAX_LANDMARKS:
        raise ValueError(
            f"particle reaching needs between {MIN_LANDMARKS} and {MAX_LANDMARKS} landmarks, got "
            f"{n!r}: pick an integer N in {MIN_LANDMARKS}..{MAX_LANDMARKS}"
        )
    return int(n)


def _make_rng(seed) -> np.random.Generator:
    """A Generator from ``seed``: a Generator (used as is), ``None`` (fresh entropy), a
    ``RandomState`` / ``SeedSequence`` / ``BitGenerator`` (as ``numpy.random.default_rng`` takes
    them), or an int seed in ``[0, 2**32 - 1]``."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(
        seed, (np.random.RandomState, np.random.SeedSequence, np.random.BitGenerator)
    ):
        return np.random.default_rng(seed)
    return np.random.default_rng(check_seed("seed", seed))


def sample_configurations(
    rng: np.random.Generator, num_envs: int, num_landmarks: int
) -> tuple[np.ndarray, np.ndarray]:
    """Initial agent positions ``(E, 2)`` and landmarks ``(E, N, 2)``, all pairwise separated.

    Points are drawn one at a time for every environment at once; only the environments whose
    new point is too close to an earlier one redraw it (vectorised rejection sampling).
    """
    check_num_landmarks(num_landmarks)
    pts = np.empty((num_envs, num_landmarks + 1, 2))
    for k in range(num_landmarks + 1):
        todo = np.arange(num_envs)
        for _ in range(_MAX_REJECTIONS):
            cand = rng.uniform(-SPAWN, SPAWN, size=(len(todo), 2))
            pts[todo, k] = cand
            if k == 0:
                break
            d = np.linalg.norm(pts[todo, :k] - cand[:, None], axis=-1).min(axis=1)
            todo = todo[d < MIN_SEPARATION]
            if len(todo) == 0:
                break
        else:
            raise RuntimeError("could not place separated landmarks; lower MIN_SEPARATION")
    return pts[:, -1].copy(), pts[:, :-1].copy()


class BatchedParticleReaching:
    """``num_envs`` particle-reaching instances stepped together in numpy.

    ``reset(targets)`` starts new episodes (targets ``(E,)`` landmark indices); ``step(actions)``
    advances all of them; ``observation()`` returns the batched observation dict. ``rng`` (a
    ``Generator`` or ``RandomState``) draws the configurations.
    """

    def __init__(
        self,
        num_envs: int,
        num_landmarks: int,
        rng: np.random.Generator,
        episode_steps: int = EPISODE_STEPS,
    ):
        num_envs = check_int("num_envs", num_envs, min=1)
        self.num_envs = num_envs
        self.num_landmarks = check_num_landmarks(num_landmarks)
        if not isinstance(rng, (np.random.Generator, np.random.RandomState)):
            raise TypeError(
                f"rng must be a numpy.random.Generator or RandomState, got {_short(rng)} "
                f"({type(rng).__name__})")
        self.rng = rng
        self.episode_steps = check_int("episode_steps", episode_steps, min=1)
        self.position = np.zeros((num_envs, 2))
        self.velocity = np.zeros((num_envs, 2))
        self.landmarks = np.zeros((num_envs, num_landmarks, 2))
        self.targets = np.zeros(num_envs, dtype=np.int64)
        self.t = 0

    def reset(
        self,
        targets: np.ndarray,
        position: np.ndarray | None = None,
        landmarks: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """New episodes for ``targets``; positions drawn unless given (to replay a config)."""
        targets = np.asarray(targets, dtype=np.int64)
        if targets.shape != (self.num_envs,):
            raise ValueError(f"targets must have shape ({self.num_envs},), got {targets.shape}")
        if targets.min() < 0 or targets.max() >= self.num_landmarks:
            raise ValueError(f"targets must be landmark indices in 0..{self.num_landmarks - 1}")
        if position is None or landmarks is None:
            position, landmarks = sample_configurations(
                self.rng, self.num_envs, self.num_landmarks
            )
        self.position = np.array(position, dtype=np.float64)
        self.landmarks = np.array(landmarks, dtype=np.float64)
        self.velocity = np.zeros((self.num_envs, 2))
        self.targets = targets
        self.t = 0
        return self.observation()

    def observation(self) -> dict[str, np.ndarray]:
        return {
            "position": self.position.astype(np.float32),
            "velocity": self.velocity.astype(np.float32),
            "landmarks": self.landmarks.astype(np.float32),
        }

    def target_distance(self) -> np.ndarray:
        goal = self.landmarks[np.arange(self.num_envs), self.targets]
        return np.linalg.norm(self.position - goal, axis=-1)

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
        """Apply ``actions`` ``(E, 2)``; returns ``(observation, reward (E,), done)``.

        ``actions`` must be numeric, of shape exactly ``(E, 2)`` and finite, else ``ValueError``
        with the state untouched; finite values are clipped to ``[-1, 1]``.
        """
        a = check_action(actions, (self.num_envs, 2), "actions", "must be (num_envs, 2) = {}")
        return self._advance(a)

    def _advance(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
        """``step`` for already checked float64 ``actions``."""
        a = np.clip(actions, -1.0, 1.0)
        self.velocity = self.velocity + DT * (FORCE_SCALE * a - DAMPING * self.velocity)
        pos = self.position + DT * self.velocity
        hit = np.abs(pos) > ARENA
        self.velocity[hit] = 0.0
        self.position = np.clip(pos, -ARENA, ARENA)
        self.t += 1
        reward = (self.target_distance() < SUCCESS_RADIUS).astype(np.float64)
        return self.observation(), reward, self.t >= self.episode_steps

    def success(self) -> np.ndarray:
        """``(E,)`` bool: within the success radius of the target (read at the episode's end)."""
        return self.target_distance() < SUCCESS_RADIUS


class ParticleReaching(dm_env.Environment):
    """One particle-reaching instance as a ``dm_env.Environment``.

    Args:
        num_landmarks: N in 2..10.
        target: the task (landmark index in ``0..N-1``); ``None`` draws one per episode.
        seed: an int in ``[0, 2**32 - 1]``, a ``Generator`` (used as is), a ``RandomState``
            or ``None``; drives every random choice.
        episode_steps: actions per episode (>= 1).

    ``step`` checks the action before anything changes (see the module docstring), also on the
    step that follows a LAST timestep, whose action dm_env ignores: a malformed action is a
    caller's bug wherever it appears.
    """

    def __init__(
        self,
        num_landmarks: int,
        target: int | None = None,
        seed: int | np.random.Generator = 0,
        episode_steps: int = EPISODE_STEPS,
    ):
        num_landmarks = check_num_landmarks(num_landmarks)
        if target is not None:
            target = check_int("target", target, min=0, max=num_landmarks - 1)
        self._rng = _make_rng(seed)
        self._batch = BatchedParticleReaching(1, num_landmarks, self._rng, episode_steps)
        self._fixed_target = target
        self._needs_reset = True

    @property
    def target(self) -> int:
        return int(self._batch.targets[0])

    def _obs(self, batched):
        return {k: v[0] for k, v in batched.items()}

    def reset(self) -> dm_env.TimeStep:
        target = self._fixed_target
        if target is None:
            target = int(self._rng.integers(self._batch.num_landmarks))
        self._needs_reset = False
        return dm_env.restart(self._obs(self._batch.reset(np.array([target]))))

    def step(self, action) -> dm_env.TimeStep:
        a = check_action(action, (2,))
        if self._needs_reset:
            return self.reset()
        obs, reward, done = self._batch._advance(a[None])
        if done:
            self._needs_reset = True
            return dm_env.termination(float(reward[0]), self._obs(obs))
        return dm_env.transition(float(reward[0]), self._obs(obs))

    def success(self) -> bool:
        return bool(self._batch.success()[0])

    def observation_spec(self):
        n = self._batch.num_landmarks
        return {
            "position": specs.Array((2,), np.float32, "position"),
            "velocity": specs.Array((2,), np.float32, "velocity"),
            "landmarks": specs.Array((n, 2), np.float32, "landmarks"),
        }

    def action_spec(self):
        return specs.BoundedArray((2,), np.float32, -1.0, 1.0, "force")


def load(
    num_landmarks: int, target: int | None = None, seed: int | np.random.Generator | None = 0,
    **kwargs
) -> ParticleReaching:
    """The particle reaching environment with ``num_landmarks`` landmarks (arguments checked
    as in :class:`ParticleReaching`)."""
    return ParticleReaching(num_landmarks, target=target, seed=seed, **kwargs)
