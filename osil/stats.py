"""Success rates with their episode counts and 95% intervals (Wilson score interval)."""

from __future__ import annotations

import math
from dataclasses import dataclass

_Z95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class Rate:
    """A success rate: ``successes`` out of ``n`` episodes, with a 95% Wilson interval."""

    successes: int
    n: int

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else float("nan")

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)

    def __str__(self) -> str:
        lo, hi = self.interval
        return f"{100 * self.rate:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] (n={self.n})"

    def as_dict(self, prefix: str = "") -> dict[str, float]:
        lo, hi = self.interval
        return {
            f"{prefix}success": self.rate,
            f"{prefix}ci_low": lo,
            f"{prefix}ci_high": hi,
            f"{prefix}episodes": self.n,
        }


def wilson_interval(successes: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; ``(nan, nan)`` when ``n == 0``."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def difference_interval(a: Rate, b: Rate, z: float = _Z95) -> tuple[float, float]:
    """95% interval of ``a.rate - b.rate`` for two independent rates: Newcombe's hybrid score
    interval (method 10 of Newcombe 1998), built from the two Wilson intervals; ``(nan, nan)``
    when either has no episodes."""
    if not a.n or not b.n:
        return (float("nan"), float("nan"))
    (l1, u1), (l2, u2) = wilson_interval(a.successes, a.n, z), wilson_interval(b.successes, b.n, z)
    d = a.rate - b.rate
    return (d - math.sqrt((a.rate - l1) ** 2 + (u2 - b.rate) ** 2),
            d + math.sqrt((u1 - a.rate) ** 2 + (b.rate - l2) ** 2))
