"""Ensembles (Table 5, appendix Figure 5): one policy evaluated with K = 1, 2, 5, 10, 20
downsampled copies of each conditioning demonstration on the *same* episodes (initial states and
demonstrations), so that :func:`ensemble_pairs` compares sizes episode by episode. The episodes
are the first ones of the main evaluation's, so the size the main evaluation used is read from
its cached rows, not run again. Each evaluation is cached in the run's folder, keyed by the
weights, the ensemble and the episodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from osil.io import load_pickle
from osil.plotting import interval_errorbars, rate_fraction_cell
from osil.significance import paired_difference
from osil.stacking.config import StackingConfig
from osil.stacking.data import splits
from osil.stacking.learning import evaluation, experiment, network, training
from osil.stacking.learning.runs import Run

# The ensemble sizes of Table 5 and appendix Figure 5.
ENSEMBLE_SIZES = (1, 2, 5, 10, 20)


def ensemble_episodes(cfg: StackingConfig | Run, data: splits.StackingData, min_per_cell: int
                      ) -> dict[str, int]:
    """Episodes per task for the sweep: ``min_per_cell`` per number of stages (training and
    test tasks pooled, as Table 5 pools them) spread over its tasks, but never more per task
    than the main evaluation's (so they are its first episodes; a cell can then get fewer)."""
    full = experiment.eval_episodes(cfg, data)
    # cells: stages only
    sweep = evaluation.episodes_per_cell(sorted(data.heldout), 1, min_per_cell)
    return {t: min(n, full[t]) for t, n in sweep.items()}


def _first_episodes(rows: pd.DataFrame, episodes: Mapping[str, int]) -> pd.DataFrame:
    keep = rows["episode"] < rows["task"].map(episodes).fillna(0)
    return rows[keep].reset_index(drop=True)


def ensemble_sweep(cfg: StackingConfig | Run, data: splits.StackingData, method: str = "dagger",
                   sizes: Sequence[int] = ENSEMBLE_SIZES, min_per_cell: int = 30,
                   net: network.StackingPolicyNet | None = None, progress: bool = True,
                   main: pd.DataFrame | None = None) -> pd.DataFrame:
    """``method``'s policy with each ensemble size in ``sizes`` on the same episodes
    (:func:`ensemble_episodes`); one row per (size, episode), column ``copies``. A size's
    evaluation is cached; the main evaluation's size reuses that evaluation's rows when they
    are cached, or ``main`` (the main evaluation of this run, e.g. the shipped one, whose rows
    of ``method`` are taken; every episode depends on its own seed alone, so the rows are the
    same)."""
    run = Run.of(cfg)
    cfg = run.cfg
    if not sizes or min(sizes) < 1:
        raise ValueError(f"ensemble sizes must be >= 1, got {list(sizes)}")
    net = net if net is not None else training.load_policy(run, method)
    episodes = ensemble_episodes(run, data, min_per_cell)
    out = []
    for k in sizes:
        spec = experiment.policy_spec(run, method, net, int(k))
        full = run.evaluation_path(method, spec, experiment.eval_episodes(run, data))
        if full.exists():
            rows = _first_episodes(load_pickle(full), episodes)
        elif main is not None and int(k) == cfg.ensemble and (main["method"] == method).any():
            rows = _first_episodes(main[main["method"] == method], episodes)
            if len(rows) != sum(episodes.values()):
                raise ValueError(f"the main evaluation given lacks some of the sweep's "
                                 f"{sum(episodes.values())} episodes of {method!r}: pass the "
                                 "whole main evaluation of this run")
        else:
            rows = experiment.evaluate_method(run, method, net, data, progress,
                                              episodes=episodes, copies=int(k))
        out.append(rows.assign(copies=int(k)))
    return pd.concat(out, ignore_index=True)


def ensemble_table(sweep: pd.DataFrame, by: Sequence[str] = ("stages",)) -> pd.DataFrame:
    """Success per ensemble size and group (Table 5 pools the training and test tasks by
    number of stages): rate, 95% interval, episodes; columns ``(copies, field)``."""
    parts = {}
    for k, g in sweep.groupby("copies"):
        parts[int(k)] = evaluation.success_table(g, by=list(by))
    return pd.concat(parts, axis=1, names=["copies", None])


def ensemble_pairs(sweep: pd.DataFrame, reference: int = 1, by: Sequence[str] = ("stages",)
                   ) -> pd.DataFrame:
    """Each size against ``reference`` copies on the same episodes, per group: the difference
    of success rates with Newcombe's paired 95% interval and the exact McNemar p-value
    (:func:`osil.significance.paired_difference`)."""
    key = list(evaluation.EPISODE_KEY)
    ref = sweep[sweep["copies"] == reference].set_index(key)
    if ref.empty:
        raise ValueError(f"no rows with {reference} copies to compare against: include it in "
                         "the sweep's sizes")
    rows = []
    for k, g in sweep[sweep["copies"] != reference].groupby("copies"):
        g = g.set_index(key)
        if not g.index.equals(ref.index) and not set(g.index) == set(ref.index):
            raise ValueError(f"{k} copies were not run on the same episodes as {reference}")
        g = g.loc[ref.index]
        for group, sub in ref.groupby(list(by)):
            group = group if isinstance(group, tuple) else (group,)
            d = paired_difference(g.loc[sub.index, "success"].to_numpy(),
                                  sub["success"].to_numpy())
            rows.append({"copies": int(k), **dict(zip(by, group)), **d.as_dict()})
    return pd.DataFrame(rows).set_index(["copies", *by])


def ensemble_paper_table(table: pd.DataFrame) -> pd.DataFrame:
    """Table 5 as a reader sees it, from :func:`ensemble_table`: per number of stages and
    ensemble size our ``"83.3% [66.4, 92.7] (n=30)"`` beside the paper's number (``"-"``
    where it has none)."""
    from osil import reference

    out = {}
    for k in table.columns.get_level_values("copies").unique():
        t = table[k]
        name = f"{k} cop{'y' if k == 1 else 'ies'}"
        out[(name, "ours")] = [rate_fraction_cell(r, n)
                               for r, n in zip(t["success"], t["episodes"])]
        out[(name, "paper")] = [
            f"{reference.TABLE_5.loc[s, k]:.1f}%" if k in reference.TABLE_5
            and s in reference.TABLE_5.index else "-" for s in t.index]
    res = pd.DataFrame(out, index=table.index)
    res.columns = pd.MultiIndex.from_tuples(res.columns, names=["ensemble", ""])
    return res


def ensemble_pairs_table(pairs: pd.DataFrame, reference_copies: int = 1) -> pd.DataFrame:
    """:func:`ensemble_pairs` as a reader sees it: per ensemble size and number of stages, the
    difference in points with its paired 95% interval, the discordant episodes and the exact
    McNemar p-value."""
    rows = []
    for key, r in pairs.iterrows():
        copies, stages = key if isinstance(key, tuple) else (key, None)
        rows.append({
            "comparison": f"{copies} copies, {stages} stage{'s' if stages != 1 else ''}",
            f"difference to {reference_copies} copy (points)":
                f"{100 * r['difference']:+.1f} [{100 * r['diff_low']:+.1f}, "
                f"{100 * r['diff_high']:+.1f}]",
            "only this size succeeded": int(r["a_only"]),
            f"only {reference_copies} copy succeeded": int(r["b_only"]),
            "paired episodes": int(r["pairs"]), "McNemar p": float(r["p_value"])})
    return pd.DataFrame(rows).set_index("comparison")


def _errorbar(ax, x, t, label, color, marker="o", offset=0.0):
    y = 100 * t["success"].to_numpy()
    err = interval_errorbars(t["success"], t["ci_low"], t["ci_high"])
    ax.errorbar(np.asarray(x, float) + offset, y, yerr=err, fmt=marker + "-",
                color=color, capsize=2, lw=1, ms=4, label=label)


def ensemble_figure_table(sweep: pd.DataFrame) -> pd.DataFrame:
    """What appendix Figure 5 is drawn from: per ensemble size and number of stages, success,
    its 95% interval and episodes (index ``(copies, stages)``), from the sweep's rows."""
    parts = [evaluation.success_table(g, by=["stages"]).assign(copies=int(k)).reset_index()
             for k, g in sweep.groupby("copies")]
    return pd.concat(parts, ignore_index=True).set_index(["copies", "stages"]).sort_index()


def plot_ensembles(data: pd.DataFrame, ax=None, paper: bool = True):
    """Appendix Figure 5: success (95% intervals) by number of stages for each ensemble size,
    training and test tasks pooled; the paper's Table 5 as open markers. ``data``: the sweep's
    rows, or their :func:`ensemble_figure_table` (e.g. read back from its csv)."""
    import matplotlib.pyplot as plt

    from osil import reference

    table = ensemble_figure_table(data) if "episode" in data.columns else data
    ax = ax or plt.subplots(figsize=(9.5, 3.8))[1]
    sizes = sorted(table.index.get_level_values("copies").unique())
    from osil.plotting import qualitative_colours

    colours = qualitative_colours(len(sizes))
    for i, k in enumerate(sizes):
        t = table.xs(k, level="copies")
        # each size in a column of its own, ours and the paper's in it: the paper's sizes are
        # within a few points of each other, so their markers would hide one another otherwise
        offset = 0.13 * (i - (len(sizes) - 1) / 2)
        _errorbar(ax, t.index, t, f"{k} ours", colours[i], offset=offset)
        if paper and k in reference.TABLE_5.columns:
            ref = reference.TABLE_5[k].reindex(t.index)
            ax.plot(ref.index + offset, ref.to_numpy(), "D", mfc="none", color=colours[i],
                    ms=4.5, mew=1.2, label=f"{k} paper")
    n = table["episodes"].groupby(level="stages").first().astype(int)
    ax.set_xticks(list(n.index), [f"{s}\n(n={c})" for s, c in n.items()])
    ax.set(xlabel="number of stages (episodes per size)", ylabel="success (%)",
           title="Ensembles of downsampled demonstrations", ylim=(0, 105))
    ax.legend(ncol=2, fontsize=7, title="copies", title_fontsize=7)
    return ax
