"""Block stacking tables: success by stages beside the paper's (Tables 3-4, 7-11), the head
comparison, the paired method comparisons, the stage-wise curves and success by DAgger round.

Nothing here changes a trained policy or an evaluation, so no cache key holds this module: a
new table does not retrain anything."""

from __future__ import annotations

import numpy as np
import pandas as pd

from osil import reference
from osil.stacking.config import StackingConfig
from osil.stacking.learning import evaluation
from osil.stacking.methods import METHODS, PRETTY


def success_by_stages(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Success (%) per number of stages (rows) and method (columns) for ``split``."""
    df = evals[evals["split"] == split]
    if df.empty:
        return pd.DataFrame()
    t = evaluation.success_table(df, by=("stages", "method"))
    return (100 * t["success"]).unstack("method")


def rates_long(evals: pd.DataFrame) -> pd.DataFrame:
    """split x stages x method: success, 95% interval, episodes."""
    return evaluation.success_table(evals, by=("split", "stages", "method")).reset_index()


def beside_paper(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Our success (%) with its 95% Wilson interval (``lo``/``hi``, %) and episode count beside
    the paper's (Table 3: train, Table 4: test)."""
    paper = reference.TABLE_3 if split == "train" else reference.TABLE_4
    t = evaluation.success_table(evals[evals["split"] == split], by=("stages", "method"))
    cols = {}
    ours_methods = set(t.index.get_level_values("method"))
    order = [m for m in [*PRETTY] if m in set(evals["method"])]
    for m in order:
        if m in ours_methods:
            sub = t.xs(m, level="method")
            cols[f"{m} ours"] = 100 * sub["success"]
            cols[f"{m} lo"] = 100 * sub["ci_low"]
            cols[f"{m} hi"] = 100 * sub["ci_high"]
            cols[f"{m} n"] = sub["episodes"]
        if m in paper.columns:
            cols[f"{m} paper"] = paper[m]
    out = pd.DataFrame(cols).rename_axis("stages")
    ours = sorted(set(t.index.get_level_values("stages")))
    return out.loc[[s for s in out.index if s in ours]]  # the stage counts we evaluated


def paper_table(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Table 3 (``split="train"``) or 4 (``"test"``) as a reader sees it: one row per number of
    stages we evaluated; per method (the paper's names, in its order) our cell
    ``"91.8% [88.6, 94.1] (n=400)"`` (95% Wilson interval) beside the paper's number, ``"-"``
    where the paper has none (a method or stage count it did not report)."""
    from osil.plotting import rate_cell

    paper = reference.TABLE_3 if split == "train" else reference.TABLE_4
    ev = evals[evals["split"] == split]
    if ev.empty:
        raise ValueError(f"no evaluation episodes of split {split!r}: the evaluations hold "
                         f"{sorted(evals['split'].unique())}")
    counts = ev.groupby(["stages", "method"])["success"].agg(["sum", "count"])
    stages = sorted(ev["stages"].unique())
    out = {}
    for m in [m for m in PRETTY if m in set(ev["method"])]:
        name = PRETTY[m]
        out[(name, "ours")] = [rate_cell(int(counts.loc[(s, m), "sum"]),
                                         int(counts.loc[(s, m), "count"]))
                               if (s, m) in counts.index else "-" for s in stages]
        out[(name, "paper")] = [f"{paper.loc[s, m]:.1f}%" if m in paper and s in paper.index
                                else "-" for s in stages]
    table = pd.DataFrame(out, index=pd.Index(stages, name="stages"))
    table.columns = pd.MultiIndex.from_tuples(table.columns, names=["policy", ""])
    return table


def head_comparison(cfg: StackingConfig, evals: pd.DataFrame) -> pd.DataFrame:
    """BC and DAGGER on the full demonstration with each action head: success, 95% interval,
    episodes per split, stages, ``algorithm`` (BC / DAGGER) and ``head`` (``l2`` / ``CE``), from
    whichever full-demonstration methods ``evals`` holds (``bc`` and ``bc_discrete`` are one
    policy when ``action_head`` is ``discrete``: it appears once)."""
    parts, seen = [], set()
    for m in evals["method"].unique():
        if m not in METHODS or METHODS[m]["conditioning"] != "full":
            continue
        key = ("DAGGER" if METHODS[m]["dagger"] else "BC",
               {"continuous": "l2", "discrete": "CE"}[METHODS[m].get("action_head",
                                                            cfg.action_head)])
        if key not in seen:
            seen.add(key)
            parts.append(evals[evals["method"] == m].assign(algorithm=key[0], head=key[1]))
    if not parts:
        return pd.DataFrame()
    return evaluation.success_table(pd.concat(parts, ignore_index=True),
                            by=("split", "stages", "algorithm", "head"))


# The paper's comparisons (section 5) that notebook 03 checks: (name, method a, method b, stage
# counts pooled (None: all), what the paper found).
COMPARISONS = (
    ("full demonstration vs final state, 5+ stages", "dagger", "final_state", range(5, 9),
     "the full demonstration better"),
    ("full demonstration vs snapshot", "dagger", "snapshot", None, "about as good or better"),
    ("BC vs DAGGER", "bc", "dagger", None, "about as good"),
)


def compare_methods(evals: pd.DataFrame, comparisons=COMPARISONS) -> pd.DataFrame:
    """Each comparison per split: the two methods' success pooled over the stage counts named
    (episodes, rate), the difference a - b (points) with its 95% interval
    (:func:`osil.stats.difference_interval`, as for independent samples: both methods run the
    same episodes, which a paired test would exploit, so the interval is on the wide side), and
    what the interval says: ``a better``, ``b better`` or ``cannot tell``."""
    from osil.stats import Rate, difference_interval

    rows = []
    for name, a, b, stages, paper in comparisons:
        for split in ("train", "test"):
            sel = evals[evals["split"] == split]
            if stages is not None:
                sel = sel[sel["stages"].isin(list(stages))]
            ra, rb = (Rate(int(sel.loc[sel["method"] == m, "success"].sum()),
                           int((sel["method"] == m).sum())) for m in (a, b))
            if not ra.n or not rb.n:
                continue
            lo, hi = difference_interval(ra, rb)
            verdict = "a better" if lo > 0 else "b better" if hi < 0 else "cannot tell"
            used = sorted(sel["stages"].unique())
            rows.append({"comparison": name, "split": split,
                         "stages": f"{min(used)}-{max(used)}" if len(used) > 1 else str(used[0]),
                         "a": PRETTY[a], "b": PRETTY[b], "a_%": 100 * ra.rate, "a_n": ra.n,
                         "b_%": 100 * rb.rate, "b_n": rb.n, "a-b_points": 100 * (ra.rate - rb.rate),
                         "lo": 100 * lo, "hi": 100 * hi, "ours": verdict, "paper": paper})
    return pd.DataFrame(rows).set_index(["comparison", "split"]) if rows else pd.DataFrame()


def breakdown_beside_paper(evals: pd.DataFrame, method: str) -> pd.DataFrame:
    """Outcome classes (%) by stages for ``method`` beside the paper's Tables 7-11."""
    ours = evaluation.outcome_breakdown(evals[evals["method"] == method])
    ours = ours.rename(columns={c: f"{c} ours" for c in ours.columns if c != "episodes"})
    if method not in reference.BREAKDOWN_TABLES:  # our extra variants have no paper table
        return ours
    paper = reference.BREAKDOWN_TABLES[method]
    return ours.join(paper.add_suffix(" paper"), how="left")


def success_by_stages_table(evals: pd.DataFrame) -> pd.DataFrame:
    """The data of Figure 3 (:func:`plot_success_by_stages`): one row per split, number of
    stages and method (``demo`` and the policies, in :data:`PRETTY`'s order) with ``name``,
    ``successes``, ``episodes``, ``success``, ``ci_low``, ``ci_high`` (fractions, 95% Wilson)
    and ``paper``, the paper's success (%, Tables 3-4; empty where it has none)."""
    t = rates_long(evals)
    order = {m: i for i, m in enumerate(PRETTY)}
    t = t.assign(order=t["method"].map(order)).sort_values(["split", "stages", "order"])
    t["name"] = t["method"].map(PRETTY)
    t["successes"] = np.rint(t["success"] * t["episodes"]).astype(int)
    ref = {"train": reference.TABLE_3, "test": reference.TABLE_4}
    t["paper"] = [float(ref[sp].loc[st, m]) if m in ref[sp] and st in ref[sp].index
                  else np.nan for sp, st, m in zip(t["split"], t["stages"], t["method"])]
    cols = ["split", "stages", "method", "name", "successes", "episodes", "success", "ci_low",
            "ci_high", "paper"]
    return t[cols].reset_index(drop=True)


def stagewise_table(trained: dict) -> pd.DataFrame:
    """The data of Figure 7 (:func:`plot_stagewise_curves`) from each method's training
    history (``{method: TrainResult or history}``; the history's ``stage{s}_success`` and
    ``stage{s}_episodes`` columns, appendix B.5): one row per method, stage and stage-wise
    point with ``iteration`` (cumulative), ``round`` (0: BC, r: DAgger round r) and
    ``round_start`` (the iteration that round started at), ``successes``, ``episodes``,
    ``success``, ``ci_low``, ``ci_high`` (fractions, 95% Wilson). ``stage`` is ``"all"``
    (every stage's episodes pooled: the paper's first panel) or the stage index ``"k"`` as
    text (the k-th stacking, k - 1 of them done at the reset)."""
    from osil.stats import wilson_interval

    rows = []
    for m, tr in trained.items():
        h = getattr(tr, "history", tr)
        rnd = h["round"] if "round" in h else pd.Series(0, index=h.index)
        ends = h.assign(round=rnd).groupby("round")["iteration"].max()
        starts = {r: (0 if r == min(ends.index) else int(ends.loc[:r - 1].max()))
                  for r in ends.index}
        stages = sorted(int(c[5:-8]) for c in h.columns if c.startswith("stage")
                        and c.endswith("_success") and c != "stagewise_success")
        for i, r in h.iterrows():
            counts = {}
            for s in stages:
                p, n = r.get(f"stage{s}_success"), r.get(f"stage{s}_episodes")
                if pd.notna(p):
                    if pd.isna(n):
                        raise ValueError(f"{m}: stage-wise point at iteration "
                                         f"{r['iteration']} has no stage{s}_episodes")
                    counts[str(s)] = (int(round(p * n)), int(n))
            if not counts:
                continue
            counts = {"all": tuple(map(sum, zip(*counts.values()))), **counts}
            for stage, (k, n) in counts.items():
                lo, hi = wilson_interval(k, n)
                rows.append({"method": m, "name": PRETTY.get(m, m), "stage": stage,
                             "iteration": int(r["iteration"]), "round": int(rnd[i]),
                             "round_start": starts[int(rnd[i])], "successes": k,
                             "episodes": n, "success": k / n, "ci_low": lo, "ci_high": hi})
    return pd.DataFrame(rows, columns=["method", "name", "stage", "iteration", "round",
                                       "round_start", "successes", "episodes", "success",
                                       "ci_low", "ci_high"])


def demonstrator_success_table(episodes) -> pd.DataFrame:
    """The data of :func:`plot_demonstrator_success`: from ``{setting: the scripted
    demonstrator's evaluation episodes}`` (``dataset.evaluate_demonstrator``), one row per
    setting and number of stages with ``successes``, ``episodes``, ``success``, ``ci_low``,
    ``ci_high`` (fractions, 95% Wilson) and ``paper``, the paper's Demo column (%; Table 3 for
    1-7 stages, Table 4 for 8, which only the test tasks have)."""
    from osil.stacking.data.dataset import success_by

    demo = pd.concat([reference.TABLE_3["demo"],
                      reference.TABLE_4["demo"].drop(index=reference.TABLE_3.index,
                                                     errors="ignore")])
    parts = []
    for setting, df in episodes.items():
        t = success_by(df).reset_index()
        t.insert(0, "setting", setting)
        t["successes"] = np.rint(t["success"] * t["episodes"]).astype(int)
        t["paper"] = [float(demo[s]) if s in demo.index else np.nan for s in t["stages"]]
        parts.append(t)
    cols = ["setting", "stages", "successes", "episodes", "success", "ci_low", "ci_high",
            "paper"]
    return pd.concat(parts, ignore_index=True)[cols]
