"""Argument checks shared by configs and environments: each raises ``ValueError`` (``TypeError``
for a value of the wrong type) naming the argument, the value given and what is allowed, at the
moment the object is made rather than deep inside a pool worker later."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

import numpy as np

# numpy's legacy RandomState (MuJoCo / dm_control placements) takes seeds below 2**32; the
# project's derived seeds (osil.config.seed_for) are 32-bit too.
MAX_SEED = 2**32 - 1


def _is_int(value: Any) -> bool:
    return isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, bool)


def check_int(name: str, value: Any, *, min: int | None = None, max: int | None = None) -> int:
    """``value`` as an int: an integer (not a bool, float or string) in ``[min, max]``."""
    if not _is_int(value):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    value = int(value)
    if (min is not None and value < min) or (max is not None and value > max):
        lo = "" if min is None else f">= {min}"
        hi = "" if max is None else f"<= {max}"
        raise ValueError(f"{name} must be {' and '.join(p for p in (lo, hi) if p)}, "
                         f"got {value}")
    return value


def check_float(name: str, value: Any, *, min: float | None = None, max: float | None = None,
                min_open: bool = False, max_open: bool = False) -> float:
    """``value`` as a finite float (an int is accepted, a bool or string is not) in the given
    range; ``min_open`` / ``max_open`` exclude the bound itself."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, np.floating, np.integer)):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    bad_lo = min is not None and (value <= min if min_open else value < min)
    bad_hi = max is not None and (value >= max if max_open else value > max)
    if bad_lo or bad_hi:
        lo = "" if min is None else f"{'>' if min_open else '>='} {min}"
        hi = "" if max is None else f"{'<' if max_open else '<='} {max}"
        raise ValueError(f"{name} must be {' and '.join(p for p in (lo, hi) if p)}, "
                         f"got {value}")
    return value


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> Any:
    """``value`` if it is one of ``choices``."""
    choices = list(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def check_seed(name: str, value: Any) -> int:
    """A seed: an integer in ``[0, 2**32 - 1]`` (what numpy's RandomState accepts)."""
    return check_int(name, value, min=0, max=MAX_SEED)


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (for error messages)."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def check_action(action: Any, shape: tuple[int, ...], name: str = "action",
                 expected: str = "action_spec is {}") -> np.ndarray:
    """``action`` as a float64 array if it is numeric, of exactly ``shape`` and finite; else
    ``ValueError`` naming the problem (``expected.format(shape)`` says the shape wanted).

    Cheap enough for every control step: a dtype and shape test, then ``math.isfinite`` on the
    values of a small action (~0.3 us for 4 values; ``np.isfinite(a).all()`` costs ~1.3 us at
    any size, so it serves only large batches). ``action_spec().validate`` is not used: it lets
    NaN through and refuses the out-of-range values the environments clip.
    """
    try:
        a = np.asarray(action)
    except (TypeError, ValueError) as e:  # ragged nested sequences
        raise ValueError(f"{name} is not an array of numbers: {short_repr(action)} ({e})"
                         ) from None
    if a.dtype.kind not in "iuf":  # bool, None, strings, objects, complex
        raise ValueError(
            f"{name} must be an array of numbers, got {short_repr(action)} (dtype {a.dtype})")
    if a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape} but {expected.format(shape)}")
    if not (all(map(math.isfinite, a.ravel().tolist())) if a.size <= 8 else np.isfinite(a).all()):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        v = a[idx]
        what = "NaN" if np.isnan(v) else ("inf" if v > 0 else "-inf")
        raise ValueError(f"{name} contains {what} at index {idx[0] if len(idx) == 1 else idx}")
    return a.astype(np.float64, copy=False)
