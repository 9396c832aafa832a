"""The paper's claims, checked against our results: one verdict per claim, computed.

:func:`check_claims` takes the results (never numbers typed in) and returns one row per claim
of :data:`CLAIMS`: where the paper makes it, the evidence (which results, which cells), our
numbers with their 95% intervals, and a verdict at our scale:

* ``holds``: the interval is on the claim's side of its threshold;
* ``does not hold``: the interval is on the other side;
* ``cannot tell``: the interval straddles the threshold (too few episodes to say), both
  policies of a comparison are at the floor (each one's interval below :data:`FLOOR`: a
  difference between two near-0% policies says nothing about which method is better), or the
  results the claim needs are missing.

Claims of equality ("about as good", "equal across relabellings") need a margin: a difference
whose whole interval lies within :data:`EQUIVALENCE_MARGIN` counts as equal; one whose whole
interval lies outside it does not; the rest cannot tell. Comparisons of two stacking policies
pair their episodes (both run the same initial states and demonstrations), so their intervals
are :func:`osil.significance.paired_difference`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pandas as pd

from osil.significance import homogeneity_test, paired_difference
from osil.stats import Rate, difference_interval

# Two rates count as "about as good" when their difference lies within this, in both
# directions: 5 points is the spread of the paper's own near-equal columns (e.g. BC and DAGGER
# in Tables 3-4 differ by up to ~4 points at a stage count).
EQUIVALENCE_MARGIN = 0.05
# "Near 100%": at least this rate.
NEAR_PERFECT = 0.95
# Relabellings count as equally good when, besides the homogeneity test not rejecting, every
# task's interval lies within this of the pooled rate (the paper's own 24 rates span 82-95%):
# with too few episodes per task the verdict is "cannot tell", not "holds".
RELABEL_MARGIN = 0.10
# "Tasks with few stages" and "many stages" in the ensemble claim (appendix B.3 contrasts
# 1-stage tasks with the harder ones).
FEW_STAGES = (1, 2)
MANY_STAGES = (5, 6, 7, 8)
# Stage counts of "tasks of 5 or more stages" (section 5.1).
LONG_STAGES = (5, 6, 7, 8)
# A comparison of two stacking policies whose success intervals both lie below this is at the
# floor: both fail nearly always, so their difference tests nothing the claim is about.
FLOOR = 0.05
# The learned stacking policies of the paper (Figure 6).
LEARNED = ("bc", "dagger", "snapshot", "final_state")

CLAIMS = (
    ("attention", "Attention beats the plain LSTM as the number of landmarks grows",
     "particle reaching, Tables 1-2 (section 5.1)"),
    ("final_state_particle", "Final state with attention reaches near 100% on particle "
     "reaching", "Tables 1-2"),
    ("bc_vs_dagger", "BC is about as good as DAGGER", "block stacking, Figure 3, Tables 3-4"),
    ("full_vs_final", "The full demonstration beats the final state on tasks of 5 or more "
     "stages", "Figure 3, Tables 3-4"),
    ("full_vs_snapshot", "The full demonstration is at least as good as the snapshot",
     "Figure 3, Tables 3-4"),
    ("ensembles", "Ensembles help most on tasks with few stages",
     "appendix B.3, Figure A5, Table 5"),
    ("relabellings", "Success is equal across the relabellings of abcd",
     "appendix B.2, Figure A4, Table 6"),
    ("failures", "Most failures are manipulation failures", "appendix B.4, Figure 6, "
     "Tables 7-11"),
)

HOLDS, FAILS, UNSURE = "holds", "does not hold", "cannot tell"


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _iv(lo: float, hi: float) -> str:
    return f"[{_pct(lo)}, {_pct(hi)}]"


def _rate(df: pd.DataFrame) -> Rate:
    """Pooled rate of rows with ``success`` (a rate) and ``episodes``: successes recovered as
    round(rate x episodes)."""
    s = int(round(float((df["success"] * df["episodes"]).sum())))
    return Rate(s, int(df["episodes"].sum()))


def above(lo: float, hi: float, threshold: float) -> str:
    """Verdict of "the quantity exceeds ``threshold``" from its interval."""
    if math.isnan(lo) or math.isnan(hi):
        return UNSURE
    return HOLDS if lo > threshold else FAILS if hi < threshold else UNSURE


def within(lo: float, hi: float, margin: float) -> str:
    """Verdict of "the difference is within +-``margin``" from its interval."""
    if math.isnan(lo) or math.isnan(hi):
        return UNSURE
    if -margin < lo and hi < margin:
        return HOLDS
    return FAILS if lo > margin or hi < -margin else UNSURE


def combine(verdicts: Sequence[str]) -> str:
    """All parts must hold; any part that does not hold decides the other way."""
    if not verdicts:
        return UNSURE
    if FAILS in verdicts:
        return FAILS
    return HOLDS if all(v == HOLDS for v in verdicts) else UNSURE


# ------------------------------------------------------------------------------ particle

def _particle_gap(particle: pd.DataFrame, split: str, n: int) -> tuple[float, float, float]:
    sel = particle[(particle["split"] == split) & (particle["landmarks"] == n)]
    a = _rate(sel[sel["architecture"] == "lstm_attention"])
    b = _rate(sel[sel["architecture"] == "plain_lstm"])
    lo, hi = difference_interval(a, b)
    return a.rate - b.rate, lo, hi


def claim_attention(particle: pd.DataFrame) -> tuple[str, str]:
    """The gap (attention - plain LSTM) at the most landmarks must be > 0 in both splits and
    larger than at the fewest."""
    parts, text = [], []
    for split in ("train", "test"):
        ns = sorted(particle.loc[particle["split"] == split, "landmarks"].unique())
        if len(ns) < 2:
            continue
        g0, _, _ = _particle_gap(particle, split, ns[0])
        g1, lo, hi = _particle_gap(particle, split, ns[-1])
        grows = above(lo, hi, 0.0)
        if grows == HOLDS and not g1 > g0:
            grows = UNSURE
        parts.append(grows)
        text.append(f"{split}: gap {_pct(g0)} points at N={ns[0]}, {_pct(g1)} {_iv(lo, hi)} at "
                    f"N={ns[-1]}")
    return combine(parts), "; ".join(text) or "no particle results"


def claim_final_state_particle(particle: pd.DataFrame) -> tuple[str, str]:
    """Final state with attention, pooled over the landmark counts per split: rate >= 95%."""
    parts, text = [], []
    for split in ("train", "test"):
        sel = particle[(particle["split"] == split)
                       & (particle["architecture"] == "final_state_attention")]
        if sel.empty:
            continue
        r = _rate(sel)
        lo, hi = r.interval
        parts.append(HOLDS if lo >= NEAR_PERFECT else FAILS if hi < NEAR_PERFECT else UNSURE)
        worst = sel.loc[sel["success"].idxmin()]
        text.append(f"{split}: {r} pooled over N; lowest {_pct(worst['success'])}% at "
                    f"N={int(worst['landmarks'])}")
    return combine(parts), "; ".join(text) or "no particle results"


# ------------------------------------------------------------------------------ stacking

class _Pair:
    """Paired outcomes of two methods: their difference and each one's own rate."""

    def __init__(self, x, y):
        self.diff = paired_difference(x, y)
        self.rates = (Rate(int(x.sum()), len(x)), Rate(int(y.sum()), len(y)))

    def at_floor(self) -> bool:
        return all(r.interval[1] < FLOOR for r in self.rates)


def _paired(evals: pd.DataFrame, a: str, b: str, stages=None) -> _Pair | None:
    """Paired outcomes of methods ``a`` and ``b`` on the episodes both ran."""
    key = ["task", "episode", "start_stage"]
    sel = evals if stages is None else evals[evals["stages"].isin(list(stages))]
    x = sel[sel["method"] == a].set_index(key)["success"]
    y = sel[sel["method"] == b].set_index(key)["success"]
    both = x.index.intersection(y.index)
    if not len(both):
        return None
    return _Pair(x.loc[both].to_numpy(bool), y.loc[both].to_numpy(bool))


def _pair_text(name: str, p: _Pair) -> str:
    d = p.diff
    lo, hi = d.interval
    text = f"{name}: {_pct(d.difference)} points {_iv(lo, hi)} (n={d.n} paired episodes)"
    if p.at_floor():
        text += f"; both at the floor ({p.rates[0]}, {p.rates[1]})"
    return text


def _pair_verdict(p: _Pair, verdict: str) -> str:
    return UNSURE if p.at_floor() else verdict


def claim_bc_vs_dagger(evals: pd.DataFrame) -> tuple[str, str]:
    p = _paired(evals, "bc", "dagger")
    if p is None:
        return UNSURE, "BC or DAGGER not evaluated"
    return (_pair_verdict(p, within(*p.diff.interval, EQUIVALENCE_MARGIN)),
            _pair_text("BC - DAGGER, all stages", p))


def claim_full_vs_final(evals: pd.DataFrame) -> tuple[str, str]:
    p = _paired(evals, "dagger", "final_state", LONG_STAGES)
    if p is None:
        return UNSURE, "no tasks of 5 or more stages evaluated for both"
    return (_pair_verdict(p, above(*p.diff.interval, 0.0)),
            _pair_text("DAGGER - final state, 5-8 stages", p))


def claim_full_vs_snapshot(evals: pd.DataFrame) -> tuple[str, str]:
    """Non-inferiority: the difference's interval above -margin holds; below 0 fails."""
    p = _paired(evals, "dagger", "snapshot")
    if p is None:
        return UNSURE, "DAGGER or snapshot not evaluated"
    lo, hi = p.diff.interval
    verdict = HOLDS if lo > -EQUIVALENCE_MARGIN else FAILS if hi < 0 else UNSURE
    return _pair_verdict(p, verdict), _pair_text("DAGGER - snapshot, all stages", p)


def claim_ensembles(pairs: pd.DataFrame | None, copies: int = 10) -> tuple[str, str]:
    """The gain of ``copies`` over 1 copy on tasks of few stages exceeds that on many stages:
    the two gains are on disjoint episodes, so their difference's interval combines the two
    (the square-and-add construction of Newcombe's interval)."""
    if pairs is None or pairs.empty or copies not in set(pairs.index.get_level_values(0)):
        return UNSURE, "no ensemble sweep"
    p = pairs.xs(copies, level=0)
    stages = set(p.index)

    def pooled(group):
        g = p.loc[[s for s in group if s in stages]]
        if g.empty:
            return None
        n = g["pairs"].sum()
        gain = float((g["a_only"].sum() - g["b_only"].sum()) / n)
        # within a group the stage counts are disjoint episodes: add the half-widths' squares
        w = g["pairs"] / n
        lo = gain - math.sqrt(float((w ** 2 * (g["difference"] - g["diff_low"]) ** 2).sum()))
        hi = gain + math.sqrt(float((w ** 2 * (g["diff_high"] - g["difference"]) ** 2).sum()))
        return gain, lo, hi, int(n)

    few, many = pooled(FEW_STAGES), pooled(MANY_STAGES)
    if few is None or many is None:
        return UNSURE, "the sweep lacks tasks of few or of many stages"
    d = few[0] - many[0]
    lo = d - math.sqrt((few[0] - few[1]) ** 2 + (many[2] - many[0]) ** 2)
    hi = d + math.sqrt((few[2] - few[0]) ** 2 + (many[0] - many[1]) ** 2)
    text = (f"gain of {copies} copies over 1: {_pct(few[0])} points {_iv(few[1], few[2])} at "
            f"{FEW_STAGES[0]}-{FEW_STAGES[-1]} stages (n={few[3]}), {_pct(many[0])} "
            f"{_iv(many[1], many[2])} at {MANY_STAGES[0]}-{MANY_STAGES[-1]} (n={many[3]}); "
            f"difference {_pct(d)} {_iv(lo, hi)}")
    return above(lo, hi, 0.0), text


def claim_relabellings(table: pd.DataFrame | None, simulations: int = 20_000, seed: int = 0
                       ) -> tuple[str, str]:
    """``table``: one row per relabelled task with ``success`` (rate), ``ci_low``, ``ci_high``
    and ``episodes``. Does not hold if the chi-square homogeneity test rejects at 5%; holds if
    it does not and every task's interval lies within :data:`RELABEL_MARGIN` of the pooled
    rate; cannot tell otherwise (too few episodes to show equality)."""
    if table is None or table.empty:
        return UNSURE, "no relabelling evaluation"
    s = (table["success"] * table["episodes"]).round().astype(int)
    h = homogeneity_test(s, table["episodes"].astype(int), simulations, seed)
    pooled = s.sum() / table["episodes"].sum()
    reach = float(max((pooled - table["ci_low"]).max(), (table["ci_high"] - pooled).max()))
    text = (f"{len(table)} tasks, {_pct(table['success'].min())}-"
            f"{_pct(table['success'].max())}% (pooled {_pct(pooled)}%); chi-square "
            f"{h.statistic:.1f} on {h.dof} dof, p = {h.p_monte_carlo:.3f} (Monte Carlo, "
            f"{h.simulations} tables); the task intervals reach {_pct(reach)} points from the "
            f"pooled rate (equal within {_pct(RELABEL_MARGIN)})")
    if h.p_monte_carlo < 0.05:
        return FAILS, text
    return (HOLDS if reach <= RELABEL_MARGIN else UNSURE), text


def claim_failures(evals: pd.DataFrame, methods: Sequence[str] = LEARNED) -> tuple[str, str]:
    """Among the failed episodes of the learned policies, the share of manipulation failures
    exceeds one half."""
    sel = evals[evals["method"].isin(list(methods)) & ~evals["success"].astype(bool)]
    if sel.empty:
        return UNSURE, "no failed episodes"
    r = Rate(int((sel["outcome"] == "manipulation failure").sum()), len(sel))
    lo, hi = r.interval
    per = sel.groupby("method")["outcome"].apply(
        lambda o: f"{_pct((o == 'manipulation failure').mean())}% of {len(o)}")
    text = (f"manipulation failures among failures: {r}; "
            + ", ".join(f"{m} {v}" for m, v in per.items()))
    return above(lo, hi, 0.5), text


def check_claims(particle: pd.DataFrame | None = None, evals: pd.DataFrame | None = None,
                 ensemble_pairs: pd.DataFrame | None = None,
                 relabelling: pd.DataFrame | None = None) -> pd.DataFrame:
    """Every claim of :data:`CLAIMS`, from

    * ``particle``: particle results, one row per (architecture, landmarks, split) with
      ``success`` (rate) and ``episodes`` (notebook 02's ``particle_results_raw``);
    * ``evals``: stacking evaluation rows, one per (method, episode) with ``task``,
      ``episode``, ``start_stage``, ``stages``, ``success``, ``outcome``;
    * ``ensemble_pairs``: :func:`osil.stacking.reports.ensembles.ensemble_pairs` against 1 copy;
    * ``relabelling``: :func:`osil.stacking.reports.relabelling.relabelling_table`.

    A missing input leaves its claims at ``cannot tell``."""
    none = (UNSURE, "not evaluated")
    results = {
        "attention": claim_attention(particle) if particle is not None else none,
        "final_state_particle": (claim_final_state_particle(particle)
                                 if particle is not None else none),
        "bc_vs_dagger": claim_bc_vs_dagger(evals) if evals is not None else none,
        "full_vs_final": claim_full_vs_final(evals) if evals is not None else none,
        "full_vs_snapshot": claim_full_vs_snapshot(evals) if evals is not None else none,
        "ensembles": claim_ensembles(ensemble_pairs),
        "relabellings": claim_relabellings(relabelling),
        "failures": claim_failures(evals) if evals is not None else none,
    }
    rows = [{"claim": text, "paper": where, "ours": results[key][1],
             "verdict": results[key][0]} for key, text, where in CLAIMS]
    return pd.DataFrame(rows, index=pd.Index([k for k, _, _ in CLAIMS], name="id"))


__all__ = ["CLAIMS", "EQUIVALENCE_MARGIN", "NEAR_PERFECT", "RELABEL_MARGIN", "above",
           "check_claims", "combine", "within"]
