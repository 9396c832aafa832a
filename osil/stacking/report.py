"""Block stacking reports: what a config's run costs (:func:`workload`), the tables beside the
paper's and the figures of notebook 03.

Kept apart from :mod:`osil.stacking.experiment` because nothing here changes a trained policy or
an evaluation: the learning code's version (``osil.provenance``, part of every policy's cache
key) covers that module, so a new table or plot does not retrain anything. The names are also
reachable as ``experiment.<name>``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from osil import reference
from osil.config import StackingConfig
from osil.plotting import MARKERS, OKABE_ITO, PAPER_MARK, per_point
from osil.stacking import evaluation as EV
from osil.stacking.experiment import (
    METHODS,
    PRETTY,
    _stem,
    net_config,
    resolve_methods,
    rounds_of,
    task_layouts,
)

# ------------------------------------------------------------------------------ workload

def _stagewise_points(cfg: StackingConfig, iterations: int) -> int:
    """Stage-wise evaluation points in one ``Trainer.fit(iterations)`` (a history row at every
    epoch end and at the last iteration; a point where the row's epoch is a multiple)."""
    if not cfg.stagewise_every_epochs or iterations <= 0:
        return 0
    ipe, every = cfg.iterations_per_epoch, max(1, cfg.stagewise_every_epochs)
    ends = list(range(ipe, iterations + 1, ipe))
    if not ends or ends[-1] != iterations:
        ends.append(iterations)
    return sum((it // ipe) % every == 0 for it in ends)


def workload(cfg: StackingConfig, methods: Sequence[str] | None = None) -> pd.DataFrame:
    """What :func:`run` does for ``cfg`` with no policy cached (the datasets are notebook 01's:
    ``load_data`` collects them if missing), counted from the config and the
    task set without loading data: one row per (phase, item) with ``count`` and ``unit``, and
    for episodes ``max_steps``, the control steps at the time limits (an episode ends earlier on
    success or, for full episodes, on a final failure).

    Phases: ``training`` (per training run ``<conditioning>_<head>``: iterations and
    observation-action samples, BC and every DAgger round), ``dagger rollouts`` (full episodes
    rolled out and labelled), ``stage-wise`` (one-stage episodes of the Figure 7 points),
    ``evaluation`` (full episodes per method, and ``demo``), ``earlier rounds`` (full episodes
    of the by-round evaluations).
    """
    from osil.stacking.dataset import task_name
    from osil.stacking.task import STEPS_PER_STAGE

    sps = cfg.eval_steps_per_stage or STEPS_PER_STAGE  # the policies' time limit per stage
    methods = resolve_methods(cfg, methods or cfg.methods)
    lays = task_layouts(cfg)
    train = lays["train"]
    heldout = train + lays["test"]
    train_stages = sum(len(lay.stages) for lay in train)  # (task, stage start) pairs
    split_of = {task_name(lay): "train" for lay in train}
    split_of.update({task_name(lay): "test" for lay in lays["test"]})
    stages_of = {task_name(lay): lay.num_stages for lay in heldout}

    def full(n_per_task: int, tasks_stages: int, n_tasks: int) -> tuple:
        return n_per_task * n_tasks, "episodes", n_per_task * tasks_stages * sps

    def evaluation(per_task: int, per_cell: int) -> tuple:
        counts = EV.episodes_per_cell(sorted(split_of), per_task, per_cell, split_of)
        return (sum(counts.values()), "episodes",
                sum(n * stages_of[t] for t, n in counts.items()) * sps)

    final = evaluation(cfg.eval_episodes_per_task, cfg.eval_min_episodes_per_cell)
    rows = [("evaluation", "demo", *final)]
    if cfg.stagewise_episodes_per_stage:  # per stage index, whatever the number of tasks
        max_stage = max(lay.num_stages for lay in train)
        per_point = cfg.stagewise_episodes_per_stage * max_stage
    else:
        per_point = train_stages * cfg.stagewise_episodes
    runs: dict[str, int] = {}
    for m in methods:  # a run's rounds: the most of the methods that share it
        runs[_stem(cfg, m)] = max(runs.get(_stem(cfg, m), 0), rounds_of(cfg, m))
    for stem, rounds in runs.items():
        its = [cfg.bc_iterations] + [cfg.dagger_iterations] * rounds  # per round
        total = sum(its)
        one_stage = sum(_stagewise_points(cfg, n) for n in its) * per_point
        rows += [("training", stem, total, "iterations", None),
                 ("training", stem, total * cfg.batch_tasks * cfg.pairs_per_demo, "samples",
                  None),
                 ("dagger rollouts", stem,
                  *full(rounds * cfg.dagger_episodes_per_task, train_stages, len(train))),
                 ("stage-wise", stem, one_stage, "one-stage episodes",
                  one_stage * sps)]
    count, unit, steps = evaluation(
        cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task,
        cfg.round_eval_min_episodes_per_cell)
    for m in methods:
        rows.append(("evaluation", m, *final))
        if cfg.eval_dagger_rounds and rounds_of(cfg, m) > 1:
            k = rounds_of(cfg, m) - 1
            rows.append(("earlier rounds", m, k * count, unit, k * steps))
    out = pd.DataFrame(rows, columns=["phase", "item", "count", "unit", "max_steps"])
    out["max_steps"] = out["max_steps"].astype("Int64")
    return out


# ------------------------------------------------------------------------------ tables

def success_by_stages(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Success (%) per number of stages (rows) and method (columns) for ``split``."""
    df = evals[evals["split"] == split]
    if df.empty:
        return pd.DataFrame()
    t = EV.success_table(df, by=("stages", "method"))
    return (100 * t["success"]).unstack("method")


def rates_long(evals: pd.DataFrame) -> pd.DataFrame:
    """split x stages x method: success, 95% interval, episodes."""
    return EV.success_table(evals, by=("split", "stages", "method")).reset_index()


def beside_paper(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Our success (%) with its 95% Wilson interval (``lo``/``hi``, %) and episode count beside
    the paper's (Table 3: train, Table 4: test)."""
    paper = reference.TABLE_3 if split == "train" else reference.TABLE_4
    t = EV.success_table(evals[evals["split"] == split], by=("stages", "method"))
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
               {"continuous": "l2", "discrete": "CE"}[net_config(cfg, m).action_head])
        if key not in seen:
            seen.add(key)
            parts.append(evals[evals["method"] == m].assign(algorithm=key[0], head=key[1]))
    if not parts:
        return pd.DataFrame()
    return EV.success_table(pd.concat(parts, ignore_index=True),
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
    ours = EV.outcome_breakdown(evals[evals["method"] == method])
    ours = ours.rename(columns={c: f"{c} ours" for c in ours.columns if c != "episodes"})
    if method not in reference.BREAKDOWN_TABLES:  # our extra variants have no paper table
        return ours
    paper = reference.BREAKDOWN_TABLES[method]
    return ours.join(paper.add_suffix(" paper"), how="left")


# ------------------------------------------------------------------------------ figures

# One colour per policy on every stacking figure (Okabe-Ito, osil.plotting): Demo grey (light
# enough for the black interval lines on it), the paper's four policies first, the variants after.
VIRIDIS_MAX = 0.85
"""The top of the viridis range that ordered series (stage counts) use."""

METHOD_COLOURS = {
    "demo": "#999999", "bc": OKABE_ITO["blue"], "dagger": OKABE_ITO["orange"],
    "snapshot": OKABE_ITO["bluish green"], "final_state": OKABE_ITO["vermillion"],
    "bc_discrete": OKABE_ITO["sky blue"], "dagger_discrete": OKABE_ITO["reddish purple"],
    "bc_continuous": OKABE_ITO["sky blue"], "dagger_continuous": OKABE_ITO["reddish purple"],
    "snapshot_bc": OKABE_ITO["yellow"], "final_state_bc": "#8C510A",
}
# the CE and l2 variants share a colour (a run lists one head, or compares both: then hatched)
METHOD_HATCH = {"bc_continuous": "//", "dagger_continuous": "//"}


def method_colours(methods: Sequence[str]) -> dict[str, str]:
    """The colour of each of ``methods`` (:data:`METHOD_COLOURS`); two methods of one figure
    that share a colour (the CE and l2 variants of one policy) are told apart by
    :data:`METHOD_HATCH` on bars and a dashed line on curves."""
    return {m: METHOD_COLOURS.get(m, "#7F7F7F") for m in methods}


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


def _as_table(data: pd.DataFrame, make) -> pd.DataFrame:
    """``data`` if it is already a figure's table (it has ``ci_low``), else ``make(data)``."""
    return data if "ci_low" in data.columns else make(data)


def plot_success_by_stages(table: pd.DataFrame, split: str, ax=None, paper: bool = True,
                           legend: bool = True):
    """Figure 3 (a)/(b) from :func:`success_by_stages_table` (raw evaluation episodes are
    turned into it): success by number of stages, one bar per method (Demo first), its 95%
    interval as a thin dark line without caps; the paper's values as hollow black diamonds
    when ``paper``; ``legend`` to the right of the axes (pass False on all but one panel)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from osil.plotting import interval_errorbars

    ax = ax or plt.subplots(figsize=(7, 3.5))[1]
    t = _as_table(table, success_by_stages_table)
    t = t[t["split"] == split]
    order = list(dict.fromkeys(t["method"]))
    order = [m for m in PRETTY if m in order] + [m for m in order if m not in PRETTY]
    colours = method_colours(order)
    stages = sorted(t["stages"].unique())
    width = 0.84 / max(1, len(order))
    for i, m in enumerate(order):
        sub = t[t["method"] == m].set_index("stages").reindex(stages)
        x = np.arange(len(stages)) + (i - (len(order) - 1) / 2) * width
        y = 100 * sub["success"].to_numpy(float)
        ax.bar(x, y, width * 0.92, label=PRETTY.get(m, m), color=colours[m],
               hatch=METHOD_HATCH.get(m), edgecolor="white", linewidth=0.4)
        err = interval_errorbars(sub["success"], sub["ci_low"], sub["ci_high"])
        ax.errorbar(x, y, yerr=err, fmt="none", ecolor="black", elinewidth=1.1, capsize=0,
                    zorder=3)
        if paper and sub["paper"].notna().any():
            ax.scatter(x, sub["paper"], **PAPER_MARK)
    ax.set_xticks(np.arange(len(stages)), [str(s) for s in stages])
    ax.set_xlabel("number of stages")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    ax.set_title(f"({'a' if split == 'train' else 'b'}) "
                 f"{'training' if split == 'train' else 'test'} tasks "
                 f"(ours: {per_point(t)} episodes per bar)")
    if legend:  # outside the axes: bars reach 100% at every stage count, no corner is free
        handles, labels = ax.get_legend_handles_labels()
        handles.append(Line2D([], [], color="black", marker="|", ls="none", ms=11, mew=1.1))
        labels.append("ours: 95% interval")
        if paper:
            handles.append(Line2D([], [], ls="none", marker="D", mfc="none", mec="black",
                                  mew=1.3, ms=6))
            labels.append("paper (Tables 3-4)")
        ax.legend(handles, labels, fontsize=9, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  borderaxespad=0)
    return ax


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


def plot_stagewise_curves(table, cols: int = 3):
    """Figure 7 from :func:`stagewise_table` (a ``{method: TrainResult}`` is turned into it):
    one panel for all stages pooled, then one per stage, in a grid with shared axes; per method
    its success with the 95% interval (methods dodged sideways, so that BC's curve, DAGGER's
    round 0, and points at 0% stay visible); a dotted vertical line where each DAgger round
    starts; the episodes per point in each panel's title. Returns the axes (2-D)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from osil.plotting import dodge, interval_errorbars

    t = table if isinstance(table, pd.DataFrame) else stagewise_table(table)
    t = t.assign(stage=t["stage"].astype(str))
    panels = ["all"] + sorted({s for s in t["stage"] if s != "all"}, key=int)
    methods = list(dict.fromkeys(t["method"]))
    methods = [m for m in PRETTY if m in methods] + [m for m in methods if m not in PRETTY]
    colours = method_colours(methods)
    rows = -(-len(panels) // cols)
    cols = min(cols, len(panels))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.6 * rows + 0.3),
                             squeeze=False, sharex=True, sharey=True)
    starts = sorted({(int(r), int(s)) for r, s in zip(t["round"], t["round_start"]) if r > 0})
    its = np.sort(t["iteration"].unique()) / 1000
    spread = 0.3 * (np.diff(its).min() if len(its) > 1 else 1.0)
    for ax, stage in zip(axes.flat, panels):
        sub = t[t["stage"] == stage]
        for i, m in enumerate(methods):
            g = sub[sub["method"] == m].sort_values("iteration")
            if g.empty:
                continue
            # dodged: BC's curve is DAGGER's round 0, and at 0% every method's points coincide
            x = g["iteration"] / 1000 + dodge(i, len(methods), spread)
            y = 100 * g["success"].to_numpy(float)
            ax.errorbar(x, y, yerr=interval_errorbars(g["success"], g["ci_low"], g["ci_high"]),
                        fmt="none", ecolor=colours[m], elinewidth=0.9, alpha=0.55, capsize=0)
            ax.plot(x, y, color=colours[m], ls="--" if m in METHOD_HATCH else "-",
                    marker=MARKERS[i], ms=4, lw=1.5, zorder=3)
        for _, it in starts:
            ax.axvline(it / 1000, color="0.35", ls=":", lw=1.1, zorder=0)
        label = "all stages" if stage == "all" else f"stage {stage}"
        ax.set_title(f"{label} (n = {per_point(sub)} per point)", fontsize=10)
        ax.set_ylim(-3, 105)
        ax.grid(alpha=0.3)
    top = axes.flat[0]
    for r, it in starts:
        top.text(it / 1000, 103, f" R{r}", fontsize=8, color="0.3", va="top", ha="left")
    if len(its) <= 10:
        top.set_xticks(its, [f"{v:g}" for v in its])
    for ax in axes[:, 0]:
        ax.set_ylabel("stage success (%)")
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    for j, ax in enumerate(axes.flat[:len(panels)]):
        if j + cols >= len(panels):  # the lowest panel of its column
            ax.tick_params(labelbottom=True)
            ax.set_xlabel("training iterations (thousands)")
    handles = [Line2D([], [], color=colours[m], marker=MARKERS[i], ms=4, lw=1.5,
                      ls="--" if m in METHOD_HATCH else "-") for i, m in enumerate(methods)]
    labels = [PRETTY.get(m, m) for m in methods]
    handles.append(Line2D([], [], color="0.4", marker="|", ls="none", ms=11, mew=1.0))
    labels.append("95% interval (Wilson)")
    if starts:
        handles.append(Line2D([], [], color="0.35", ls=":", lw=1.1))
        labels.append("DAgger round r starts (Rr)")
    spare = list(axes.flat)[len(panels):]
    if spare:  # the legend in the grid's first empty cell
        spare[0].legend(handles, labels, loc="center", fontsize=10, frameon=False)
        fig.tight_layout()
    else:
        fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=10,
                   frameon=False)
        fig.tight_layout(rect=(0, 0.1 if rows > 1 else 0.16, 1, 1))
    return axes


def plot_task_set(counts: pd.DataFrame, ax=None):
    """The task set from its counts table (``stacking_task_set_counts``: number of stages as
    rows, a column per split): bars per stage count, training and test side by side, each
    with its count written on it; tick labels horizontal."""
    import matplotlib.pyplot as plt

    ax = ax or plt.subplots(figsize=(6.4, 3.2))[1]
    counts = counts.rename(columns=str)
    splits = [s for s in ("train", "test") if s in counts.columns]
    splits += [s for s in counts.columns if s not in splits and s != "stages"]
    stages = [int(s) for s in counts.index]
    colours = {"train": OKABE_ITO["blue"], "test": OKABE_ITO["orange"]}
    width = 0.8 / len(splits)
    for i, split in enumerate(splits):
        x = np.arange(len(stages)) + (i - (len(splits) - 1) / 2) * width
        y = counts[split].to_numpy(int)
        bars = ax.bar(x, y, width * 0.95, color=colours.get(split, "0.5"),
                      label=f"{'training' if split == 'train' else split} "
                            f"({int(y.sum())} layouts)")
        ax.bar_label(bars, labels=[str(v) if v else "" for v in y], fontsize=8, padding=1)
    ax.set_xticks(np.arange(len(stages)), [str(s) for s in stages], rotation=0)
    ax.set_xlabel("number of stages")
    ax.set_ylabel("layouts")
    ax.set_ylim(0, 1.15 * counts[splits].to_numpy().max())
    ax.set_title("Block stacking task set: layouts per number of stages")
    ax.legend(fontsize=8, loc="upper right", frameon=False)
    return ax


def demonstrator_success_table(episodes) -> pd.DataFrame:
    """The data of :func:`plot_demonstrator_success`: from ``{setting: the scripted
    demonstrator's evaluation episodes}`` (``dataset.evaluate_demonstrator``), one row per
    setting and number of stages with ``successes``, ``episodes``, ``success``, ``ci_low``,
    ``ci_high`` (fractions, 95% Wilson) and ``paper``, the paper's Demo column (%; Table 3 for
    1-7 stages, Table 4 for 8, which only the test tasks have)."""
    from osil.stacking.dataset import success_by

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


def plot_demonstrator_success(table: pd.DataFrame, ax=None):
    """The scripted demonstrator's success by number of stages from
    :func:`demonstrator_success_table`: per setting its rates with 95% intervals (dodged
    sideways), the episodes per point in the legend; the paper's Demo column as hollow black
    diamonds on a dashed line."""
    import matplotlib.pyplot as plt

    from osil.plotting import dodge, interval_errorbars, qualitative_colours

    ax = ax or plt.subplots(figsize=(7, 3.8))[1]
    settings = list(dict.fromkeys(table["setting"]))
    colours = qualitative_colours(len(settings))
    for i, setting in enumerate(settings):
        g = table[table["setting"] == setting].sort_values("stages")
        ax.errorbar(g["stages"] + dodge(i, len(settings), 0.2), 100 * g["success"],
                    yerr=interval_errorbars(g["success"], g["ci_low"], g["ci_high"]),
                    marker=MARKERS[i], capsize=3, color=colours[i], lw=1.5,
                    label=f"ours, {setting} (n = {per_point(g)} per point)")
    paper = table.drop_duplicates("stages").sort_values("stages").dropna(subset=["paper"])
    ax.plot(paper["stages"], paper["paper"], color="black", ls="--", lw=1, marker="D",
            mfc="none", mec="black", mew=1.3, ms=6,
            label="paper's Demo (Table 3; 8 stages: Table 4)")
    ax.set_xticks(sorted(table["stages"].unique()))
    ax.set_xlabel("number of stages")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.set_title("Scripted demonstrator: success by number of stages (95% intervals)")
    ax.legend(fontsize=8, loc="lower left")
    return ax


def success_by_iterations(cfg: StackingConfig, rounds: pd.DataFrame) -> pd.DataFrame:
    """Full-episode success of every DAgger method after each round (:func:`experiment.by_round`
    rows) against the training iterations it had then (``bc_iterations + round *
    dagger_iterations``): one row per (method, split, stages, round) with the interval and
    episode count."""
    if rounds is None or not len(rounds):
        return pd.DataFrame()
    t = EV.success_table(rounds, by=("method", "split", "stages", "round")).reset_index()
    t["iterations"] = cfg.bc_iterations + t["round"] * cfg.dagger_iterations
    return t


def plot_success_by_iterations(cfg: StackingConfig, rounds: pd.DataFrame, axes=None):
    """Success against training iterations per number of stages (:func:`success_by_iterations`):
    one row of panels per DAgger method, training and test tasks side by side, one line per
    stage count with 95% intervals; the paper's final number of that method as a tick at the
    right edge."""
    import matplotlib.pyplot as plt

    from osil.plotting import interval_errorbars

    t = success_by_iterations(cfg, rounds)
    methods = [m for m in PRETTY if m in set(t["method"])]
    all_stages = sorted(t["stages"].unique())  # one colour per stage count on every panel
    # stage counts are ordered: a sequential map, stopped short of viridis' pale yellow end,
    # which is hard to see on white
    colour_of = {s: plt.cm.viridis(VIRIDIS_MAX * i / max(1, len(all_stages) - 1))
                 for i, s in enumerate(all_stages)}
    if axes is None:
        _, axes = plt.subplots(len(methods), 2, figsize=(10, 2.9 * len(methods)),
                               squeeze=False, sharex=True, sharey=True)
    for row, m in zip(axes, methods):
        for ax, split in zip(row, ("train", "test")):
            sub = t[(t["method"] == m) & (t["split"] == split)]
            ref = reference.TABLE_3 if split == "train" else reference.TABLE_4
            for s in sorted(sub["stages"].unique()):
                g = sub[sub["stages"] == s].sort_values("iterations")
                colour = colour_of[s]
                ax.errorbar(g["iterations"] / 1000, 100 * g["success"],
                            yerr=interval_errorbars(g["success"], g["ci_low"], g["ci_high"]),
                            marker="o", ms=3, capsize=2, color=colour,
                            label=f"{s} stage{'' if s == 1 else 's'}")
                if m in ref.columns and s in ref.index:
                    ax.scatter([g["iterations"].max() / 1000], [ref.loc[s, m]], marker="_",
                               s=120, color=colour, zorder=3)
            ax.set_title(f"{PRETTY[m]}, {'training' if split == 'train' else 'test'} tasks")
            ax.set_ylim(-3, 103)
            ax.grid(alpha=0.3)
        row[0].set_ylabel("success (%)")
        handles = {}
        for ax in row:
            for h, label in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(label, h)
        order = sorted(handles, key=lambda label: int(label.split()[0]))
        row[1].legend([handles[k] for k in order], order, fontsize=7, loc="upper left",
                      bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    for ax in axes[-1]:
        ax.set_xlabel("training iterations (thousands)")
    return axes


__all__ = [
    "COMPARISONS", "METHOD_COLOURS", "METHOD_HATCH", "beside_paper", "paper_table",
    "breakdown_beside_paper", "compare_methods", "demonstrator_success_table",
    "head_comparison", "method_colours", "plot_demonstrator_success", "plot_stagewise_curves",
    "plot_success_by_iterations", "plot_success_by_stages", "plot_task_set", "rates_long",
    "stagewise_table", "success_by_iterations", "success_by_stages", "success_by_stages_table",
    "workload",
]
