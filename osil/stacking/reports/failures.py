"""Failure classes (Figure 6): success, recoverable and unrecoverable failures by stage count,
from the main evaluation's rows."""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from osil.stacking.learning import evaluation

# Okabe-Ito colours (osil.plotting.OKABE_ITO), told apart with colour-vision deficiencies
OUTCOME_COLORS = {"success": "#009E73", "recoverable failure": "#F0E442",
                  "manipulation failure": "#D55E00", "wrong move": "#CC79A7"}


def plot_breakdown(evals: pd.DataFrame, methods: Sequence[str], axes=None, paper: bool = True):
    """Figure 6: the outcome classes' share of episodes by number of stages, one stacked-area
    panel per method; the paper's Tables 7-11 as dashed boundaries."""
    import matplotlib.pyplot as plt

    from osil import reference
    from osil.stacking.methods import PRETTY

    methods = [m for m in methods if m in set(evals["method"])]
    if axes is None:
        _, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 3.2),
                               sharey=True, squeeze=False)
        axes = axes[0]
    classes = list(OUTCOME_COLORS)
    for ax, m in zip(axes, methods):
        b = evaluation.outcome_breakdown(evals[evals["method"] == m])
        b = b.reindex(columns=[*classes, "episodes"], fill_value=0.0)
        x = b.index.to_numpy()
        ax.stackplot(x, *[b[c].to_numpy() for c in classes], colors=list(OUTCOME_COLORS.values()),
                     labels=classes, alpha=0.85)
        if paper and m in reference.BREAKDOWN_TABLES:
            ref = reference.BREAKDOWN_TABLES[m].reindex(x)
            ax.plot(x, ref[classes].cumsum(axis=1).iloc[:, :-1].to_numpy(), "k--", lw=0.8)
        ax.set(title=f"{PRETTY.get(m, m)} (n={int(b['episodes'].sum())})", xlabel="stages",
               xlim=(x.min(), x.max()), ylim=(0, 100))
        ax.set_xticks(x)
    axes[0].set_ylabel("% of episodes")
    handles, labels = axes[0].get_legend_handles_labels()
    handles.append(plt.Line2D([], [], color="k", ls="--", lw=0.8))
    labels.append("paper (boundaries)")
    # below the panels: inside, it would cover the areas of some policy
    axes[0].figure.legend(handles, labels, fontsize=8, loc="lower center", ncol=len(labels),
                          bbox_to_anchor=(0.5, -0.1), frameon=False)
    axes[0].figure.subplots_adjust(bottom=0.25)
    return axes
