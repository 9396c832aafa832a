"""Scripted particle-reaching demonstrator: a saturated PD controller, with noise injection.

It acts from the current observation and the task alone (no memory), so it can label any state.
"""

from __future__ import annotations

import numpy as np

KP = 3.0  # proportional gain on the offset to the target (saturates beyond 1/3 arena unit)
KD = 2.0  # derivative gain; with the env's damping this settles without overshooting the radius


def demonstrator_actions(
    obs: dict[str, np.ndarray],
    targets: np.ndarray,
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Batched actions ``(E, 2)`` for observations ``obs`` (batched dict) and ``targets (E,)``.

    With ``noise_std > 0`` Gaussian noise of that std is added before clipping to ``[-1, 1]``.
    """
    goal = obs["landmarks"][np.arange(len(targets)), targets]  # (E, 2)
    a = KP * (goal - obs["position"]) - KD * obs["velocity"]
    if noise_std > 0:
        if rng is None:
            raise ValueError("noise injection needs an explicit rng (np.random.Generator)")
        a = a + rng.normal(0.0, noise_std, size=a.shape)
    return np.clip(a, -1.0, 1.0).astype(np.float32)
