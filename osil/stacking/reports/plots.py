"""Block stacking figures of notebooks 01 and 03 (Figure 3, Figure 7, the task set, the
demonstrator's success, success by DAgger round), each drawn from one table
(:mod:`.tables`), in one colour per policy."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from osil import reference
from osil.plotting import MARKERS, OKABE_ITO, PAPER_MARK, per_point
from osil.stacking.methods import PRETTY
from osil.stacking.reports import tables

# One colour per policy on every stacking figure (Okabe-Ito, osil.plotting): Demo grey (light
# enough for the black interval lines on it), the paper's four policies first, the variants after.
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
    t = _as_table(table, tables.success_by_stages_table)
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


def plot_stagewise_curves(table, cols: int = 3):
    """Figure 7 from :func:`stagewise_table` (a ``{method: TrainResult}`` is turned into it):
    one panel for all stages pooled, then one per stage, numbered as the paper's Figure 7
    ("stage k": k stackings done before the episode, the policy does the next; the table's
    ``stage`` is k + 1), in a grid with shared axes; per method
    its success with the 95% interval (methods dodged sideways, so that BC's curve, DAGGER's
    round 0, and points at 0% stay visible); a dotted vertical line where each DAgger round
    starts; the episodes per point in each panel's title. Returns the axes (2-D)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from osil.plotting import dodge, interval_errorbars

    t = table if isinstance(table, pd.DataFrame) else tables.stagewise_table(table)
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
        # numbered as the paper's Figure 7: "stage k" = k stackings done, the (k+1)-th to do
        label = "all stages" if stage == "all" else f"stage {int(stage) - 1}"
        ax.set_title(f"{label} (n = {per_point(sub)} per point)", fontsize=10)
        ax.set_ylim(-3, 105)
        ax.grid(alpha=0.3)
    top = axes.flat[0]
    for r, it in starts:  # upright, left of its line: rounds a few thousand iterations apart
        top.text(it / 1000, 101, f"R{r} ", fontsize=8, color="0.3", va="top", ha="right",
                 rotation=90)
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


# The panel titles of the learning curve, by ``evaluation.plateau_verdicts``.
VERDICT_TITLES = {
    "plateau": "at a plateau (last two points agree, training loss flat)",
    "loss falls": "still learning (points agree, training loss falls)",
    "changing": "still changing (last two points disagree)",
    "one point": "one point: no verdict",
}


def plot_learning_curve(curve: pd.DataFrame, bc_iterations: int | None = None, axes=None,
                        method: str = "dagger"):
    """The full-demonstration policy's learning curve (``evaluation.learning_curve``): success
    on the fixed probe against training iterations, training and test tasks side by side; per
    split the pooled success (thick black, its 95% interval shaded) and one line per stage count
    (thin, one colour and marker each); the paper's final number for each stage count
    (``method``'s column of Tables 3-4) as a hollow marker at the right edge, in the legend;
    a dotted line where BC ends and the DAgger rounds begin (``bc_iterations``). Each panel's
    title gives its plateau verdict (``evaluation.plateau_verdicts``: the last two pooled points
    and the training loss between them)."""
    import matplotlib.pyplot as plt

    from osil.plotting import qualitative_colours
    from osil.stacking.learning.evaluation import plateau_verdicts

    verdicts = plateau_verdicts(curve)
    stages = sorted(s for s in curve["stages"].unique() if s > 0)
    colour_of = dict(zip(stages, qualitative_colours(len(stages))))
    marker_of = dict(zip(stages, MARKERS))
    if axes is None:
        _, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    right = curve["iteration"].max() / 1000
    for ax, split in zip(axes, ("train", "test")):
        sub = curve[curve["split"] == split]
        ref = reference.TABLE_3 if split == "train" else reference.TABLE_4
        for s in stages:
            g = sub[sub["stages"] == s].sort_values("iteration")
            if g.empty:
                continue
            ax.plot(g["iteration"] / 1000, 100 * g["success"], marker=marker_of[s], ms=4,
                    lw=1, color=colour_of[s], label=f"{s} stage{'' if s == 1 else 's'} "
                    f"(n = {int(g['episodes'].iloc[-1])} a point)")
            if method in ref.columns and s in ref.index:
                ax.scatter([right * 1.02], [ref.loc[s, method]], marker=marker_of[s], s=40,
                           facecolors="none", edgecolors=colour_of[s], linewidths=1.3,
                           zorder=4, clip_on=False)
        pooled = sub[sub["stages"] == 0].sort_values("iteration")
        if len(pooled):
            x = pooled["iteration"] / 1000
            ax.fill_between(x, 100 * pooled["lo"], 100 * pooled["hi"], color="black",
                            alpha=0.12, lw=0)
            ax.plot(x, 100 * pooled["success"], color="black", lw=2.5, marker="o", ms=5,
                    label=f"all stage counts (n = {int(pooled['episodes'].iloc[-1])} a "
                    "point, 95% interval shaded)")
        if bc_iterations and bc_iterations / 1000 < right:
            ax.axvline(bc_iterations / 1000, color="grey", ls=":", lw=1)
            ax.text(bc_iterations / 1000, 101, " DAgger rounds", fontsize=8, color="grey",
                    va="bottom")
        verdict = VERDICT_TITLES[verdicts.get(split, "one point")]
        # Two lines: the verdict is longer than half the figure's width.
        ax.set_title(f"{'Training' if split == 'train' else 'Test'} tasks:\n{verdict}",
                     fontsize=10)
        ax.set_xlabel("training iterations (thousands)")
        ax.set_ylim(-3, 108)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success on the probe (%)")
    seen: dict = {}  # every stage count of either panel, once, in order (pooled last)
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(label.split(" (")[0], (h, label))
    order = sorted(seen, key=lambda k: (k.startswith("all"), int(k.split()[0])
                                        if k[0].isdigit() else 0))
    handles, labels = [seen[k][0] for k in order], [seen[k][1] for k in order]
    paper = plt.Line2D([], [], ls="none", marker="o", mfc="none", mec="black",
                       label="paper, after its training (Tables 3-4; marker = stage count)")
    axes[1].legend(handles + [paper], labels + [paper.get_label()], fontsize=7,
                   loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    return axes
