"""Plots and side-by-side tables shared by the notebooks (ours beside the paper's numbers).

Figures are drawn here and *saved* only through :class:`osil.figures.Outputs`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from osil.stats import wilson_interval


def rate_fraction_cell(rate: float, episodes: int) -> str:
    """:func:`rate_cell` of a success rate over ``episodes`` episodes."""
    n = int(episodes)
    return rate_cell(int(round(rate * n)), n)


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


# Okabe & Ito's qualitative palette (https://jfly.uni-koeln.de/color/): eight colours told
# apart with every common colour-vision deficiency; black is kept for the paper's marks.
OKABE_ITO = {
    "black": "#000000", "orange": "#E69F00", "sky blue": "#56B4E9", "bluish green": "#009E73",
    "yellow": "#F0E442", "blue": "#0072B2", "vermillion": "#D55E00", "reddish purple": "#CC79A7",
}
# After Okabe-Ito's seven colours (black left out): a grey and a brown, for up to nine series.
QUALITATIVE = (OKABE_ITO["blue"], OKABE_ITO["orange"], OKABE_ITO["bluish green"],
               OKABE_ITO["vermillion"], OKABE_ITO["sky blue"], OKABE_ITO["reddish purple"],
               OKABE_ITO["yellow"], "#7F7F7F", "#8C510A")
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">")
LINESTYLES = ("-", "--", "-.", ":")
PAPER_MARK = {"marker": "D", "s": 24, "facecolors": "none", "edgecolors": "black",
              "linewidths": 1.3, "zorder": 4}
"""The paper's values on a bar chart: hollow black diamonds (scatter keywords)."""


def qualitative_colours(n: int) -> list[str]:
    """``n`` distinct colours of :data:`QUALITATIVE`, in order (at most nine)."""
    if n > len(QUALITATIVE):
        raise ValueError(f"{n} series: the qualitative palette has {len(QUALITATIVE)} colours")
    return list(QUALITATIVE[:n])


def dodge(i: int, n: int, width: float) -> float:
    """The x offset of series ``i`` of ``n`` spread over ``width`` (centred on 0), so that
    series that coincide stay visible side by side."""
    return 0.0 if n <= 1 else (i - (n - 1) / 2) * width / (n - 1)


def success_vs_table(results: pd.DataFrame, x: str, group: str, paper: pd.DataFrame | None
                     ) -> pd.DataFrame:
    """The data of :func:`plot_success_vs`: ``results``' rows (``success``, ``ci_low``,
    ``ci_high`` as fractions, ``episodes``) with ``paper``, the paper's number (%) at that
    (``x``, ``group``) where it has one (``paper`` is indexed by ``x``, one column per group)."""
    out = results.copy()
    out["paper"] = [float(paper.loc[v, g]) if paper is not None and g in paper
                    and v in paper.index else np.nan for v, g in zip(out[x], out[group])]
    return out


def plot_success_vs(ax, table: pd.DataFrame, x: str, group: str,
                    names: Mapping[str, str] | None = None, title: str = "",
                    spread: float = 0.36, xlabel: str = ""):
    """Our success (95% interval bars) against ``x`` from :func:`success_vs_table`, one line
    per ``group``: each group its colour, marker and line style, dodged by up to ``spread``
    along x so that lines that coincide (at 100%, say) stay visible; the paper's numbers as
    hollow markers of the same shape on thin dashed lines. Returns the legend's handles and
    labels (for one legend of the figure)."""
    names = names or {}
    groups = list(dict.fromkeys(table[group]))
    colours = qualitative_colours(len(groups))
    handles, labels = [], []
    for i, key in enumerate(groups):
        sub = table[table[group] == key].sort_values(x)
        dx = dodge(i, len(groups), spread)
        xs = sub[x].to_numpy(float) + dx
        err = interval_errorbars(sub["success"], sub["ci_low"], sub["ci_high"])
        style = {"color": colours[i], "marker": MARKERS[i]}
        labels.append(f"{names.get(key, key)} (ours)")
        handles.append(ax.errorbar(xs, 100 * sub["success"].to_numpy(float), yerr=err,
                                   capsize=2.5, ms=5, ls=LINESTYLES[i % len(LINESTYLES)],
                                   lw=1.6, zorder=3 + i, label=labels[-1], **style))
        if "paper" in sub and sub["paper"].notna().any():
            # larger and hollow: a ring around our marker where the two agree
            labels.append(f"{names.get(key, key)} (paper)")
            handles.append(ax.plot(xs, sub["paper"], ls=(0, (2, 2)), lw=0.9, mfc="white",
                                   ms=8, mew=1.2, zorder=2, label=labels[-1], **style)[0])
    ax.set_xlabel(xlabel or x)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 105)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return handles, labels


def per_point(table: pd.DataFrame) -> str:
    """The episodes per point of ``table`` (its ``episodes`` column): ``"100"`` or a range."""
    n = sorted(set(table["episodes"].astype(int)))
    return f"{n[0]}" if len(n) == 1 else f"{n[0]}-{n[-1]}"


def plot_success_panels(table: pd.DataFrame, x: str, group: str, panels: str = "split",
                        names: Mapping[str, str] | None = None,
                        titles: Mapping[str, str] | None = None, xlabel: str = ""):
    """One :func:`plot_success_vs` panel per value of ``panels`` (``table`` from
    :func:`success_vs_table` with a ``panels`` column), y shared, one legend for the figure
    below the panels (never over the data). Appendix Figure 2 with ``panels="split"``."""
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys(table[panels]))
    titles = titles or {}
    fig, axes = plt.subplots(1, len(keys), figsize=(6 * len(keys), 4.6), sharey=True,
                             squeeze=False)
    for ax, key in zip(axes[0], keys):
        sub = table[table[panels] == key]
        title = f"{titles.get(key, str(key))}\n(ours: {per_point(sub)} episodes per point, " \
                "95% intervals)"
        handles, labels = plot_success_vs(ax, sub, x, group, names, title, xlabel=xlabel)
    for ax in axes[0][1:]:
        ax.set_ylabel("")
    ours = sum(label.endswith("(ours)") for label in labels)
    # one column per group (the legend fills columns first): ours above the paper's
    fig.legend(handles, labels, loc="lower center", ncol=max(1, ours), fontsize=9,
               frameon=False)
    fig.tight_layout(rect=(0, 0.13 if len(labels) > ours else 0.08, 1, 1))
    return fig


def learning_curves_table(histories: Mapping, window: int, episodes: int,
                          names: Mapping[str, str] | None = None) -> pd.DataFrame:
    """The data of :func:`plot_learning_curves`: one row per (architecture, landmarks, split,
    curve point) of ``histories`` (``{(architecture, N): history}``, histories with
    ``train_success`` and ``test_success`` at their curve points) with ``success`` (fraction,
    ``episodes`` episodes a point) and ``smoothed``, its moving average over ``window`` points
    (the line drawn)."""
    names = names or {}
    rows = []
    for (arch, n), hist in histories.items():
        h = hist.dropna(subset=["test_success"])
        for split in ("train", "test"):
            smooth = moving_average(h[f"{split}_success"], window)
            rows.append(pd.DataFrame({
                "architecture": arch, "name": names.get(arch, arch), "landmarks": n,
                "split": split, "epoch": h["epoch"].to_numpy(),
                "iteration": h["iteration"].to_numpy() if "iteration" in h else np.nan,
                "success": h[f"{split}_success"].to_numpy(), "smoothed": smooth.to_numpy(),
                "episodes": episodes, "window": window}))
    return pd.concat(rows, ignore_index=True)


def plot_learning_curves(table: pd.DataFrame, cols: int = 3, xlabel: str = "epoch",
                         unit: str = "epochs"):
    """Appendix Figure 3 from :func:`learning_curves_table`: one panel per N, per
    architecture a colour (training: dotted, test: solid; the smoothed success), one legend
    for the figure below the panels, each architecture's budget in ``unit``."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    ns = sorted(table["landmarks"].unique())
    archs = list(dict.fromkeys(table["architecture"]))
    name = dict(zip(table["architecture"], table["name"]))
    colours = dict(zip(archs, qualitative_colours(len(archs))))
    cols = min(cols, len(ns))
    rows = -(-len(ns) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows + 0.6), squeeze=False,
                             sharex=True, sharey=True)
    widths = {a: 1.2 + 0.7 * (len(archs) - 1 - i) for i, a in enumerate(archs)}  # first: widest
    for ax, n in zip(axes.flat, ns):
        for arch in archs:
            for split, ls in (("train", ":"), ("test", "-")):
                g = table[(table["landmarks"] == n) & (table["architecture"] == arch)
                          & (table["split"] == split)].sort_values("epoch")
                ax.plot(g["epoch"], 100 * g["smoothed"], color=colours[arch], ls=ls,
                        lw=widths[arch], alpha=0.9)
                if len(g):  # where its training ended (the architectures train for different
                    # budgets), so that a line under another still shows its end
                    ax.plot(g["epoch"].iloc[-1:], 100 * g["smoothed"].iloc[-1:],
                            marker="o" if split == "test" else "s", ms=2 + 2.5 * widths[arch],
                            mfc="white", color=colours[arch], ls="none", zorder=4)
        ax.set_title(f"N = {n}")
        ax.set_ylim(-3, 105)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("success (%)")
    for ax in axes[-1]:
        ax.set_xlabel(xlabel)
    for ax in list(axes.flat)[len(ns):]:
        ax.axis("off")
    handles = [Line2D([], [], color=colours[a], lw=widths[a], marker="o", mfc="white")
               for a in archs]
    last = table.groupby("architecture")["epoch"].max()
    labels = [f"{name[a]} (trained {int(last[a])} {unit}; marker: its end)" for a in archs]
    handles += [Line2D([], [], color="0.3", ls=":", lw=1.6),
                Line2D([], [], color="0.3", ls="-", lw=1.6)]
    labels += ["training (seen demonstrations and starts)", "test (unseen)"]
    # three columns: one row of five entries is wider than the panels
    fig.legend(handles, labels, loc="lower center", ncol=min(3, len(labels)),
               fontsize=9, frameon=False, bbox_to_anchor=(0.5, 0.0))
    window = int(table["window"].iloc[0])
    fig.suptitle(f"Success on {per_point(table)} episodes per point"
                 + (f", moving average over {window} points" if window > 1 else ""))
    fig.tight_layout(rect=(0, 0.05 if rows > 1 else 0.12, 1, 1))
    return fig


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
