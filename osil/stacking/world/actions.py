"""Per-dimension discretisation of the 4-D continuous action (dx, dy, dz, grip) in [-1, 1].

Each dimension ``d`` is split into ``bins[d]`` equal-width bins over [-1, 1]; bin ``k`` has
centre ``-1 + (k + 0.5) * 2 / bins[d]``.  :func:`discretise` maps an action to the index of
the bin containing it (values outside [-1, 1] are clipped first), :func:`undiscretise` maps
indices back to the bin centres.  ``undiscretise(discretise(a))`` is within half a bin width
of ``clip(a, -1, 1)``, and ``discretise(undiscretise(i)) == i`` exactly.

With an odd number of bins the centre bin is exactly 0 (no motion), which is what a
discretised policy needs to hold still; the default uses 21 bins per dimension for motion
(0.1 apart) and 2 for the gripper (open / close, centres -0.5 and 0.5).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

ACTION_DIM = 4
DEFAULT_BINS: tuple[int, ...] = (21, 21, 21, 2)


def _bins(bins: int | Sequence[int], dim: int) -> np.ndarray:
    b = np.broadcast_to(np.asarray(bins, dtype=np.int64), (dim,))
    if np.any(b < 1):
        raise ValueError(f"bins must be >= 1 per dimension, got {bins!r}")
    return b


def bin_centres(bins: int) -> np.ndarray:
    """Centres of ``bins`` equal-width bins over [-1, 1] (float32)."""
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    return (-1.0 + (np.arange(bins) + 0.5) * (2.0 / bins)).astype(np.float32)


def discretise(actions, bins: int | Sequence[int] = DEFAULT_BINS) -> np.ndarray:
    """Bin indices (int64, same shape as ``actions``) of actions ``(..., D)`` in [-1, 1]."""
    a = np.asarray(actions, dtype=np.float64)
    b = _bins(bins, a.shape[-1])
    idx = np.floor((np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * b).astype(np.int64)
    return np.minimum(idx, b - 1)  # a == 1.0 falls into the last bin


def undiscretise(indices, bins: int | Sequence[int] = DEFAULT_BINS) -> np.ndarray:
    """Bin centres (float32, same shape) of bin indices ``(..., D)``."""
    i = np.asarray(indices)
    if not np.issubdtype(i.dtype, np.integer):
        raise TypeError(f"indices must be integers, got {i.dtype}")
    b = _bins(bins, i.shape[-1])
    if np.any(i < 0) or np.any(i >= b):
        raise ValueError(f"indices out of range for bins {tuple(int(x) for x in b)}")
    return (-1.0 + (i + 0.5) * (2.0 / b)).astype(np.float32)
