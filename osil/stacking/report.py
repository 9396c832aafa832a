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
    from osil.stacking.task import STEPS_PER_STAGE

    methods = resolve_methods(cfg, methods or cfg.methods)
    lays = task_layouts(cfg)
    train = lays["train"]
    heldout = train + lays["test"]
    train_stages = sum(len(lay.stages) for lay in train)  # (task, stage start) pairs
    heldout_stages = sum(len(lay.stages) for lay in heldout)

    def full(n_per_task: int, tasks_stages: int, n_tasks: int) -> tuple:
        return n_per_task * n_tasks, "episodes", n_per_task * tasks_stages * STEPS_PER_STAGE

    rows = [("evaluation", "demo",
             *full(cfg.eval_episodes_per_task, heldout_stages, len(heldout)))]
    runs: dict[str, int] = {}
    for m in methods:  # a run's rounds: the most of the methods that share it
        runs[_stem(cfg, m)] = max(runs.get(_stem(cfg, m), 0), rounds_of(cfg, m))
    for stem, rounds in runs.items():
        its = [cfg.bc_iterations] + [cfg.dagger_iterations] * rounds  # per round
        total = sum(its)
        one_stage = sum(_stagewise_points(cfg, n) for n in its) * train_stages \
            * cfg.stagewise_episodes
        rows += [("training", stem, total, "iterations", None),
                 ("training", stem, total * cfg.batch_tasks * cfg.pairs_per_demo, "samples",
                  None),
                 ("dagger rollouts", stem,
                  *full(rounds * cfg.dagger_episodes_per_task, train_stages, len(train))),
                 ("stage-wise", stem, one_stage, "one-stage episodes",
                  one_stage * STEPS_PER_STAGE)]
    n_round = cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task
    for m in methods:
        rows.append(("evaluation", m,
                     *full(cfg.eval_episodes_per_task, heldout_stages, len(heldout))))
        if cfg.eval_dagger_rounds and rounds_of(cfg, m) > 1:
            rows.append(("earlier rounds", m,
                         *full((rounds_of(cfg, m) - 1) * n_round, heldout_stages, len(heldout))))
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


__all__ = [
    "beside_paper", "breakdown_beside_paper", "head_comparison", "plot_stagewise_curves",
    "plot_success_by_stages", "rates_long", "success_by_stages", "workload",
]
