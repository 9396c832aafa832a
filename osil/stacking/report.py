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

    methods = resolve_methods(cfg, methods or cfg.methods)
    lays = task_layouts(cfg)
    train = lays["train"]
    heldout = train + lays["test"]
    train_stages = sum(len(lay.stages) for lay in train)  # (task, stage start) pairs
    split_of = {task_name(lay): "train" for lay in train}
    split_of.update({task_name(lay): "test" for lay in lays["test"]})
    stages_of = {task_name(lay): lay.num_stages for lay in heldout}

    def full(n_per_task: int, tasks_stages: int, n_tasks: int) -> tuple:
        return n_per_task * n_tasks, "episodes", n_per_task * tasks_stages * STEPS_PER_STAGE

    def evaluation(per_task: int, per_cell: int) -> tuple:
        counts = EV.episodes_per_cell(sorted(split_of), per_task, per_cell, split_of)
        return (sum(counts.values()), "episodes",
                sum(n * stages_of[t] for t, n in counts.items()) * STEPS_PER_STAGE)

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
                  one_stage * STEPS_PER_STAGE)]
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

def plot_success_by_stages(evals: pd.DataFrame, split: str, ax=None, paper: bool = True,
                           legend: bool = True):
    """Figure 3 (a)/(b): success by number of stages, one bar per method (Demo first), with
    95% intervals; the paper's values as black ticks when ``paper``; ``legend`` to the right of
    the axes (pass False on all but one panel of a row)."""
    import matplotlib.pyplot as plt

    from osil.plotting import interval_errorbars

    ax = ax or plt.subplots(figsize=(7, 3.5))[1]
    t = rates_long(evals)
    t = t[t["split"] == split]
    order = [m for m in PRETTY if m in set(t["method"])]
    stages = sorted(t["stages"].unique())
    ref = reference.TABLE_3 if split == "train" else reference.TABLE_4
    width = 0.8 / max(1, len(order))
    for i, m in enumerate(order):
        sub = t[t["method"] == m].set_index("stages").reindex(stages)
        x = np.arange(len(stages)) + (i - (len(order) - 1) / 2) * width
        y = 100 * sub["success"].to_numpy()
        err = interval_errorbars(sub["success"], sub["ci_low"], sub["ci_high"])
        ax.bar(x, y, width, yerr=err, capsize=2, label=PRETTY[m],
               color=plt.cm.viridis(i / max(1, len(order) - 1)))
        if paper and m in ref.columns:
            py = [ref[m].get(s, np.nan) for s in stages]
            ax.scatter(x, py, marker="_", color="k", s=80, zorder=3,
                       label="paper" if i == 0 else None)
    ax.set_xticks(np.arange(len(stages)), [str(s) for s in stages])
    ax.set_xlabel("number of stages")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{'training' if split == 'train' else 'test'} tasks")
    if legend:  # outside the axes: bars reach 100% at every stage count, no corner is free
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    return ax


def plot_stagewise_curves(trained: dict, axes=None):
    """Figure 7: stage-wise success (appendix B.5) against training iterations, one panel per
    method, one line per stage."""
    import matplotlib.pyplot as plt

    methods = list(trained)
    if axes is None:
        _, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 2.8),
                               squeeze=False, sharey=True)
        axes = axes[0]
    for ax, m in zip(axes, methods):
        curves = EV.stagewise_curves(trained[m].history)
        for stage, g in curves.groupby("stage"):
            ax.plot(g["iteration"], 100 * g["success"], marker="o", ms=3, label=f"stage {stage}")
        ax.set_title(PRETTY[m])
        ax.set_xlabel("iteration")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("stage success (%)")
    return axes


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
    colour_of = {s: plt.cm.viridis(i / max(1, len(all_stages) - 1))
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
                            marker="o", ms=3, capsize=2, color=colour, label=f"{s} stages")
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
    "COMPARISONS", "beside_paper", "paper_table", "breakdown_beside_paper", "compare_methods",
    "head_comparison", "plot_stagewise_curves",
    "plot_success_by_iterations", "plot_success_by_stages", "rates_long",
    "success_by_iterations", "success_by_stages", "workload",
]
