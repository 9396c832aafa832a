"""Tests and intervals for comparing success rates beyond :mod:`osil.stats`.

* :func:`paired_difference`: two policies run on the *same* episodes (same initial states and
  conditioning demonstrations, e.g. ensembles of different sizes): the difference of their rates
  with Newcombe's score interval for paired proportions (method 10 of Newcombe 1998, "Improved
  confidence intervals for the difference between binomial proportions based on paired data"),
  and the exact McNemar test on the discordant episodes.
* :func:`homogeneity_test`: are k success rates equal (e.g. the 24 relabellings of ``abcd``)?
  Pearson's chi-square test of homogeneity on the k x 2 table, with its asymptotic p-value and a
  seeded Monte Carlo p-value that stays valid when expected counts are small (rates near 100%
  leave few expected failures per task, where the chi-square approximation is poor).

Kept apart from :mod:`osil.stats` so that the cached particle results, whose key holds that
module's source, do not depend on these helpers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from osil.stats import wilson_interval

_Z95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class PairedDifference:
    """Rate of A minus rate of B on ``n`` paired episodes.

    ``both``/``a_only``/``b_only``/``neither``: episodes that both, only A, only B, neither
    solved; ``interval``: 95% score interval of the difference; ``p_value``: exact two-sided
    McNemar test (binomial on the discordant episodes; 1.0 when there are none)."""

    both: int
    a_only: int
    b_only: int
    neither: int
    interval: tuple[float, float]
    p_value: float

    @property
    def n(self) -> int:
        return self.both + self.a_only + self.b_only + self.neither

    @property
    def difference(self) -> float:
        return (self.a_only - self.b_only) / self.n if self.n else float("nan")

    def as_dict(self) -> dict[str, float]:
        lo, hi = self.interval
        return {"difference": self.difference, "diff_low": lo, "diff_high": hi,
                "a_only": self.a_only, "b_only": self.b_only, "pairs": self.n,
                "p_value": self.p_value}


def paired_difference(a: Sequence[bool], b: Sequence[bool], z: float = _Z95) -> PairedDifference:
    """Compare the outcomes ``a[i]``, ``b[i]`` of two policies on the same episode ``i``."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"need two equal-length 1-d outcome arrays, got shapes {a.shape} and "
                         f"{b.shape}: pass one outcome per shared episode, in the same order")
    both, a_only = int(np.sum(a & b)), int(np.sum(a & ~b))
    b_only, neither = int(np.sum(~a & b)), int(np.sum(~a & ~b))
    return PairedDifference(both, a_only, b_only, neither,
                            paired_difference_interval(both, a_only, b_only, neither, z),
                            mcnemar_exact(a_only, b_only))


def paired_difference_interval(both: int, a_only: int, b_only: int, neither: int,
                               z: float = _Z95) -> tuple[float, float]:
    """Newcombe's method 10 for ``p_A - p_B`` from a paired 2 x 2 table; ``(nan, nan)`` for no
    pairs. Built from the Wilson intervals of the two marginal rates and the correlation of the
    pairs (0 when a margin is empty)."""
    counts = (both, a_only, b_only, neither)
    if min(counts) < 0:
        raise ValueError(f"counts must be >= 0, got {counts}")
    n = sum(counts)
    if n == 0:
        return (float("nan"), float("nan"))
    pa, pb = (both + a_only) / n, (both + b_only) / n
    la, ua = wilson_interval(both + a_only, n, z)
    lb, ub = wilson_interval(both + b_only, n, z)
    margins = (both + a_only) * (b_only + neither) * (both + b_only) * (a_only + neither)
    # Newcombe's phi*: the correlation with the continuity correction of his method 10 (a
    # positive cross-product difference below n/2 counts as no correlation)
    cross = both * neither - a_only * b_only
    cross = cross - n / 2 if cross > n / 2 else (cross if cross < 0 else 0.0)
    phi = 0.0 if margins == 0 else cross / math.sqrt(margins)
    d = pa - pb
    low = d - math.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb)
                            + (ub - pb) ** 2))
    high = d + math.sqrt(max(0.0, (ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb)
                             + (pb - lb) ** 2))
    return (max(-1.0, low), min(1.0, high))


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value: under equal rates each discordant pair is A's with
    probability 1/2."""
    from scipy.stats import binomtest

    k = a_only + b_only
    if k == 0:
        return 1.0
    return float(binomtest(a_only, k, 0.5).pvalue)


@dataclass(frozen=True)
class Homogeneity:
    """Chi-square test that ``k`` success rates are equal."""

    statistic: float  # Pearson's X^2 of the k x 2 table
    dof: int  # k - 1
    p_value: float  # asymptotic (chi-square with dof degrees of freedom)
    p_monte_carlo: float  # (1 + #simulated X^2 >= observed) / (1 + simulations)
    simulations: int
    min_expected: float  # the smallest expected cell count (the approximation wants >= 5)

    def as_dict(self) -> dict[str, float]:
        return {"chi2": self.statistic, "dof": self.dof, "p_value": self.p_value,
                "p_monte_carlo": self.p_monte_carlo, "simulations": self.simulations,
                "min_expected": self.min_expected}


def _chi2(successes: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Pearson's X^2 of k x 2 tables; ``successes`` (..., k), ``n`` (k,)."""
    total = n.sum()
    p = successes.sum(-1, keepdims=True) / total  # (..., 1) pooled rate
    exp_s, exp_f = n * p, n * (1 - p)  # (..., k) expected successes and failures
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = ((successes - exp_s) ** 2 / exp_s + ((n - successes) - exp_f) ** 2 / exp_f)
    return np.nan_to_num(terms, nan=0.0, posinf=0.0).sum(-1)  # an all-equal column adds 0


def homogeneity_test(successes: Sequence[int], n: Sequence[int], simulations: int = 20_000,
                     seed: int = 0) -> Homogeneity:
    """Pearson's chi-square test of homogeneity of ``k`` rates ``successes[i] / n[i]``.

    The Monte Carlo p-value draws the k x 2 tables with both margins fixed (the successes dealt
    at random among the episodes, as a permutation test does), from ``seed``: exact in the
    limit whatever the expected counts, and reproducible."""
    s, m = np.asarray(successes, np.int64), np.asarray(n, np.int64)
    if s.shape != m.shape or s.ndim != 1 or len(s) < 2:
        raise ValueError("need at least two groups, one success count and one episode count "
                         f"each, got {s.shape} successes and {m.shape} counts")
    if np.any(m <= 0) or np.any(s < 0) or np.any(s > m):
        raise ValueError("every group needs n > 0 episodes and 0 <= successes <= n; got "
                         f"successes {s.tolist()} of {m.tolist()}")
    from scipy.stats import chi2

    stat = float(_chi2(s.astype(float), m.astype(float)))
    dof = len(s) - 1
    p = float(chi2.sf(stat, dof))
    total, pooled = int(m.sum()), int(s.sum())
    rng = np.random.default_rng(seed)
    # fixed margins: the pooled successes fall among the groups as a multivariate
    # hypergeometric draw
    sims = rng.multivariate_hypergeometric(m, pooled, size=simulations).astype(float)
    sim_stat = _chi2(sims, m.astype(float))  # (simulations,)
    p_mc = float((1 + np.sum(sim_stat >= stat - 1e-9)) / (1 + simulations))
    expected = np.concatenate([m * pooled / total, m * (total - pooled) / total])
    return Homogeneity(stat, dof, p, p_mc, simulations, float(expected.min()))


__all__ = ["Homogeneity", "PairedDifference", "homogeneity_test", "mcnemar_exact",
           "paired_difference", "paired_difference_interval"]
