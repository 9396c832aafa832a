"""Plots and side-by-side tables shared by the notebooks (ours beside the paper's numbers).

Figures are drawn here and *saved* only through :class:`osil.figures.Outputs`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from osil.stats import wilson_interval


def rate_cell(successes: int, n: int) -> str:
    """``"97.0% [91.5, 99.0] (n=100)"``: a rate with its 95% interval and episode count."""
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] (n={n})"


def side_by_side(
    ours: pd.DataFrame,
    paper: pd.DataFrame,
    index: str,
    column: str,
    names: Mapping[str, str] | None = None,
) -> pd.DataFrame:
    """A table with, per ``column`` value, our rate (with interval and n) and the paper's.

    ``ours`` has one row per (index, column) with ``success`` (fraction) and ``episodes``;
    ``paper`` is indexed like ``index`` with one column per ``column`` value, in percent.
    """
    names = names or {}
    out = {}
    for key in ours[column].unique():
        sub = ours[ours[column] == key].set_index(index).sort_index()
        label = names.get(key, key)
        succ = np.rint(sub["success"] * sub["episodes"]).astype(int)
        out[(label, "ours")] = [rate_cell(int(s), int(n)) for s, n in zip(succ, sub["episodes"])]
        out[(label, "paper")] = [
            f"{paper.loc[i, key]:.1f}%" if key in paper and i in paper.index else "-"
            for i in sub.index
        ]
        idx = sub.index
    table = pd.DataFrame(out, index=idx)
    table.columns = pd.MultiIndex.from_tuples(table.columns)
    return table


def breakdown_side_by_side(ours: dict[str, pd.DataFrame], paper: pd.DataFrame) -> pd.DataFrame:
    """Failure breakdowns (percent per outcome class, by stages) of ours beside the paper's.

    ``ours`` maps a label to a table with the outcome classes as columns plus ``episodes``.
    Rows are our stage counts; each class gets one column per source.
    """
    index = sorted(set().union(*(df.index for df in ours.values())))
    cols = {}
    for cls in paper.columns:
        for label, df in ours.items():
            cols[(cls, label)] = df.reindex(index)[cls]
        cols[(cls, "paper")] = paper.reindex(index)[cls]
    for label, df in ours.items():
        cols[("episodes", label)] = df.reindex(index)["episodes"]
    table = pd.DataFrame(cols, index=pd.Index(index, name="stages"))
    table.columns = pd.MultiIndex.from_tuples(table.columns)
    return table


def moving_average(values: pd.Series, window: int) -> pd.Series:
    return values.rolling(window, min_periods=1).mean()


def interval_errorbars(rate, low, high, scale: float = 100.0) -> np.ndarray:
    """``yerr`` (2, n) for matplotlib from rates and interval bounds (clipped at 0 against
    floating-point round-off at rates of exactly 0 or 1)."""
    rate, low, high = (np.asarray(x, dtype=float) for x in (rate, low, high))
    return np.clip(scale * np.vstack([rate - low, high - rate]), 0.0, None)


def plot_success_vs(ax, results: pd.DataFrame, x: str, group: str, paper: pd.DataFrame | None,
                    names: Mapping[str, str] | None = None, title: str = ""):
    """Our success (with 95% interval bars) against ``x``, one line per ``group``; the paper's
    numbers as open markers on dashed lines of the same colour."""
    names = names or {}
    for i, (key, sub) in enumerate(results.groupby(group, sort=False)):
        sub = sub.sort_values(x)
        colour = f"C{i}"
        y = 100 * sub["success"].to_numpy()
        err = interval_errorbars(sub["success"], sub["ci_low"], sub["ci_high"])
        ax.errorbar(sub[x], y, yerr=err, color=colour, marker="o", capsize=3,
                    label=f"{names.get(key, key)} (ours)")
        if paper is not None and key in paper:
            ax.plot(paper.index, paper[key], color=colour, ls="--", marker="s", mfc="none",
                    label=f"{names.get(key, key)} (paper)")
    ax.set_xlabel(x)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(title)
    ax.grid(alpha=0.3)


class LiveCurves:
    """A trainer callback that redraws loss and success curves in a notebook as training goes.

    Redraws at most every ``min_seconds`` (and at the end), replacing its previous output.
    """

    def __init__(self, title: str = "", min_seconds: float = 5.0):
        self.title = title
        self.min_seconds = min_seconds
        self._last = 0.0

    def on_epoch_end(self, trainer, row) -> None:
        import time

        now = time.monotonic()
        if now - self._last >= self.min_seconds:
            self._last = now
            self._draw(trainer.rows + [row])

    def on_fit_end(self, trainer) -> None:
        self._draw(trainer.rows)

    def _draw(self, rows) -> None:
        import matplotlib.pyplot as plt
        from IPython.display import clear_output, display

        hist = pd.DataFrame(rows)
        if hist.empty:
            return
        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3))
        a.plot(hist["epoch"], hist["loss"])
        a.set_yscale("log")
        a.set_xlabel("epoch")
        a.set_ylabel("loss")
        for split in ("train", "test"):
            col = f"{split}_success"
            if col in hist:
                h = hist.dropna(subset=[col])
                b.plot(h["epoch"], 100 * h[col], marker=".", label=split)
        b.set_xlabel("epoch")
        b.set_ylabel("success (%)")
        b.set_ylim(-3, 103)
        b.legend()
        fig.suptitle(self.title)
        clear_output(wait=True)
        display(fig)
        plt.close(fig)
