"""Figures drawn from their saved tables: each table survives a CSV round trip and the figure
drawn from it shows the table's numbers (rates, intervals, episode counts, the paper's marks)."""

import io

import matplotlib

matplotlib.use("Agg")

import matplotlib.collections  # noqa: E402
import matplotlib.colors as mcolors  # noqa: E402
import matplotlib.markers  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from osil import plotting as PL  # noqa: E402
from osil.stacking.reports import plots, tables
from osil.stats import wilson_interval  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _csv_round_trip(df: pd.DataFrame) -> pd.DataFrame:
    """What a reader gets back from ``figures/<name>.csv`` (``Outputs.save_table`` writes
    ``df.to_csv()``)."""
    return pd.read_csv(io.StringIO(df.to_csv()), index_col=0)


def _evals(rng) -> pd.DataFrame:
    """Evaluation episodes of three methods on two stage counts per split."""
    rows = []
    for split, stages in (("train", (1, 2)), ("test", (2, 4))):
        for m, p in (("demo", 0.95), ("bc", 0.4), ("dagger", 0.7)):
            for s in stages:
                n = 40 if split == "train" else 30
                rows += [{"split": split, "stages": s, "method": m,
                          "success": bool(rng.random() < p / s)} for _ in range(n)]
    return pd.DataFrame(rows)


def _distinct(colours) -> bool:
    rgb = [mcolors.to_rgb(c) for c in colours]
    return len(set(rgb)) == len(rgb)


# ---------------------------------------------------------------------------- palettes

def test_palettes_have_distinct_colours_and_keep_black_for_the_paper():
    assert _distinct(PL.qualitative_colours(len(PL.QUALITATIVE)))
    assert mcolors.to_rgb("black") not in {mcolors.to_rgb(c) for c in PL.QUALITATIVE}
    with pytest.raises(ValueError):
        PL.qualitative_colours(len(PL.QUALITATIVE) + 1)
    # the methods of one run: Demo, the paper's four, the BC pre-trainings, one head's variants
    for head in ("continuous", "discrete"):
        methods = ["demo", "bc", "dagger", "snapshot", "final_state", "snapshot_bc",
                   "final_state_bc", f"bc_{head}", f"dagger_{head}"]
        colours = plots.method_colours(methods)
        assert _distinct(colours.values()), colours
        assert mcolors.to_rgb("black") not in {mcolors.to_rgb(c) for c in colours.values()}


# ---------------------------------------------------------------------------- Figure 3

def test_figure_3_is_drawn_from_its_table(rng):
    table = tables.success_by_stages_table(_evals(rng))
    back = _csv_round_trip(table)
    pd.testing.assert_frame_equal(back, table, check_dtype=False)
    row = table[(table["split"] == "train") & (table["stages"] == 1)
                & (table["method"] == "dagger")].iloc[0]
    assert (row["ci_low"], row["ci_high"]) == pytest.approx(
        wilson_interval(int(row["successes"]), int(row["episodes"])))
    assert row["paper"] == pytest.approx(99.1)  # Table 3, DAGGER, 1 stage

    ax = plots.plot_success_by_stages(back, "train")
    heights = sorted(round(p.get_height(), 6) for p in ax.patches)
    want = sorted(round(100 * v, 6) for v in table.loc[table["split"] == "train", "success"])
    assert heights == want
    # the paper's marks: hollow diamonds at the paper's values, not caps of the error bars
    marks = [c for c in ax.collections if isinstance(c, matplotlib.collections.PathCollection)]
    assert marks and all(not len(c.get_facecolors()) or np.allclose(c.get_facecolors()[:, 3], 0)
                         for c in marks)  # hollow
    assert all(np.allclose(c.get_edgecolors()[:, :3], 0) for c in marks)  # black
    style = matplotlib.markers.MarkerStyle("D")
    diamond = style.get_path().transformed(style.get_transform())
    assert all(np.allclose(c.get_paths()[0].vertices, diamond.vertices) for c in marks)
    paper = sorted(table.loc[(table["split"] == "train"), "paper"].dropna())
    drawn = sorted(y for c in marks for y in c.get_offsets()[:, 1] if np.isfinite(y))
    assert drawn == pytest.approx(paper)
    # the intervals: one vertical segment per bar from ci_low to ci_high, no caps
    segs = [s for c in ax.collections if isinstance(c, matplotlib.collections.LineCollection)
            for s in c.get_segments()]
    spans = sorted((round(s[0][1], 6), round(s[1][1], 6)) for s in segs)
    sub = table[table["split"] == "train"]
    assert spans == sorted((round(100 * lo, 6), round(100 * hi, 6))
                           for lo, hi in zip(sub["ci_low"], sub["ci_high"]))
    assert not [line for line in ax.lines if line.get_marker() in ("_", 0, 1)]  # no caps
    labels = ax.get_legend_handles_labels()[1] + [t.get_text() for t in ax.get_legend().texts]
    assert "paper (Tables 3-4)" in labels and "ours: 95% interval" in labels
    assert "40 episodes per bar" in ax.get_title()


# ---------------------------------------------------------------------------- Figure 7

def _history(rounds: int, points_per_round: int = 2) -> pd.DataFrame:
    rows, it = [], 0
    for r in range(rounds + 1):
        for j in range(points_per_round * 2):
            it += 100
            row = {"iteration": it, "epoch": it // 100, "round": r, "loss": 1.0}
            if j % 2:  # a stage-wise point every other row
                row.update({"stage1_success": 0.5, "stage1_episodes": 20,
                            "stage2_success": 0.25, "stage2_episodes": 20})
            rows.append(row)
    return pd.DataFrame(rows)


def test_figure_7_table_pools_stages_and_marks_rounds():
    table = tables.stagewise_table({"bc": _history(0), "dagger": _history(2)})
    back = _csv_round_trip(table)
    assert set(back["stage"].astype(str)) == {"all", "1", "2"}
    pooled = table[(table["stage"] == "all") & (table["method"] == "dagger")]
    assert (pooled["successes"] == 15).all() and (pooled["episodes"] == 40).all()
    lo, hi = wilson_interval(15, 40)
    assert pooled["ci_low"].iloc[0] == pytest.approx(lo)
    assert pooled["ci_high"].iloc[0] == pytest.approx(hi)
    dg = table[table["method"] == "dagger"]
    assert dict(zip(dg["round"], dg["round_start"])) == {0: 0, 1: 400, 2: 800}

    axes = plots.plot_stagewise_curves(back)
    assert axes.shape[0] * axes.shape[1] >= 3
    first = axes.flat[0]
    assert "all stages" in first.get_title() and "n = 40" in first.get_title()
    assert "n = 20" in axes.flat[1].get_title()
    vlines = sorted({line.get_xdata()[0] for line in first.lines
                     if len(set(line.get_xdata())) == 1 and line.get_linestyle() == ":"})
    assert vlines == pytest.approx([0.4, 0.8])  # thousands of iterations
    # each round named beside its line, upright (rounds a few thousand iterations apart)
    names = [t for t in first.texts if t.get_text().strip() in ("R1", "R2")]
    assert sorted(t.get_position()[0] for t in names) == pytest.approx([0.4, 0.8])
    assert all(t.get_rotation() == 90 and t.get_ha() == "right" for t in names)
    # the 95% intervals: one vertical segment per point, from ci_low to ci_high
    segs = [s for c in first.collections if isinstance(c, matplotlib.collections.LineCollection)
            for s in c.get_segments()]
    sub = table[table["stage"] == "all"]
    assert sorted((round(s[0][1], 6), round(s[1][1], 6)) for s in segs) == sorted(
        (round(100 * lo, 6), round(100 * hi, 6)) for lo, hi in zip(sub["ci_low"], sub["ci_high"]))
    # BC's points are dodged off DAGGER's (the same pre-training would hide one under the other)
    xs = {line.get_color(): tuple(line.get_xdata()[:2]) for line in first.lines
          if line.get_marker() not in ("None", None, "")}
    assert len(set(xs.values())) == 2
    shared = first.get_shared_x_axes()
    assert all(shared.joined(first, ax) for ax in axes.flat[1:3])
    fig = first.figure
    legends = fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    labels = [t.get_text() for legend in legends for t in legend.texts]
    assert "95% interval (Wilson)" in labels and any("round" in t for t in labels)
    # more panels than the grid's full rows: the legend takes the first empty cell
    four = plots.plot_stagewise_curves(tables.stagewise_table({"dagger": _history(1).assign(
        stage3_success=0.1, stage3_episodes=10)}))
    assert not four.flat[4].axison and four.flat[4].get_legend() is not None  # 4 panels


def test_figure_7_table_needs_episode_counts():
    h = _history(1).drop(columns=["stage2_episodes"])
    with pytest.raises(ValueError, match="stage2_episodes"):
        tables.stagewise_table({"dagger": h})


# ---------------------------------------------------------------------------- notebook 01

def test_task_set_and_demonstrator_figures_from_their_tables(rng):
    counts = pd.DataFrame({"test": [0, 6, 3], "train": [10, 20, 0]},
                          index=pd.Index([1, 2, 8], name="stages"))
    ax = plots.plot_task_set(_csv_round_trip(counts))
    assert all(t.get_rotation() == 0 for t in ax.get_xticklabels())
    assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "2", "8"]
    assert sorted(t.get_text() for t in ax.texts if t.get_text()) == ["10", "20", "3", "6"]

    episodes = {setting: pd.DataFrame({"stages": np.repeat([1, 2, 8], 40),
                                       "success": rng.random(120) < 0.9})
                for setting in ("no noise", "noise 0.1")}
    table = tables.demonstrator_success_table(episodes)
    assert list(table["paper"].iloc[:3]) == [99.1, 95.6, 29.0]  # Table 3; 8 stages: Table 4
    ax = plots.plot_demonstrator_success(_csv_round_trip(table))
    assert ax.get_title()
    labels = [t.get_text() for t in ax.get_legend().texts]
    assert "ours, no noise (n = 40 per point)" in labels


def test_key_frames_are_lettered_from_their_table():
    from osil.stacking.world import render

    img = np.zeros((60, 80, 3), np.uint8)
    frames = [{"label": "start", "step": 0, "image": img,
               "pixels": np.array([[10.0, 20.0], [30.0, 40.0], [200.0, 5.0]])}]
    table = render.key_frames_table(frames)
    assert list(table["letter"]) == ["a", "b", "c"]
    fig = render.plot_key_frames(frames, "t", letters=_csv_round_trip(table))
    texts = {t.get_text(): t.get_position() for t in fig.axes[0].texts}
    assert texts == {"a": (10.0, 20.0), "b": (30.0, 40.0)}  # c projects outside the frame


@pytest.mark.skipif("not __import__('osil.stacking.world.render', fromlist=['x']).gl_available()")
def test_block_letters_land_on_their_blocks():
    """In a rendered demonstration of ``ab``, each block's projected centre has its colour."""
    from osil.stacking.world import render
    from osil.stacking.world.entities import BLOCK_COLOURS

    frames = render.lettered_key_frames("ab", seed=0, height=120, width=160)
    assert [f["label"].split(":")[0] for f in frames] == ["start", "stage 1"]
    f = frames[0]
    for b, (x, y) in enumerate(f["pixels"]):
        pixel = f["image"][int(round(y)), int(round(x))] / 255.0
        others = [np.abs(pixel - np.array(c)).sum() for c in BLOCK_COLOURS[:2]]
        assert int(np.argmin(others)) == b, (b, pixel)


# ---------------------------------------------------------------------------- particle

def _particle_results():
    rows = []
    for arch in ("plain_lstm", "lstm_attention", "final_state_attention"):
        for n in (2, 3, 4):
            for split in ("train", "test"):
                k = 100 if arch != "plain_lstm" else 50
                lo, hi = wilson_interval(k, 100)
                rows.append({"architecture": arch, "landmarks": n, "split": split,
                             "success": k / 100, "ci_low": lo, "ci_high": hi, "episodes": 100})
    return pd.DataFrame(rows)


def test_appendix_figure_2_keeps_coinciding_lines_visible():
    from osil import reference

    res = _particle_results()
    table = pd.concat([PL.success_vs_table(res[res.split == s], "landmarks", "architecture",
                                           reference.table(k))
                       for s, k in (("train", 1), ("test", 2))], ignore_index=True)
    assert table["paper"].notna().all()
    fig = PL.plot_success_panels(_csv_round_trip(table), "landmarks", "architecture")
    ax = fig.axes[0]
    assert ax.get_legend() is None and len(fig.legends) == 1  # one legend, off the data
    assert "100 episodes per point" in ax.get_title()
    ours = [c.lines[0] for c in ax.containers if c.get_label().endswith("(ours)")]
    assert len(ours) == 3
    xs = [tuple(line.get_xdata()) for line in ours]
    assert len(set(xs)) == 3  # dodged: the two lines at 100% do not sit on each other
    assert len({line.get_marker() for line in ours}) == 3
    assert len({line.get_linestyle() for line in ours}) == 3
    assert fig.legends[0].texts[0].get_fontsize() >= 9


def test_appendix_figure_3_from_its_table_has_one_readable_legend():
    hist = pd.DataFrame({"epoch": [2, 4, 6, 8], "iteration": [20, 40, 60, 80],
                         "train_success": [0.0, 0.5, 1.0, 1.0],
                         "test_success": [0.0, 0.25, 0.75, 1.0]})
    histories = {(a, n): hist for n in (2, 3) for a in ("plain_lstm", "lstm_attention")}
    table = PL.learning_curves_table(histories, window=2, episodes=100)
    sub = table[(table["split"] == "test") & (table["landmarks"] == 2)
                & (table["architecture"] == "plain_lstm")]
    assert list(sub["smoothed"]) == pytest.approx([0.0, 0.125, 0.5, 0.875])
    fig = PL.plot_learning_curves(_csv_round_trip(table))
    assert all(ax.get_legend() is None for ax in fig.axes)
    (legend,) = fig.legends
    assert legend.texts[0].get_fontsize() >= 9
    assert len(legend.texts) == 4  # two architectures, training and test
    assert legend.texts[0].get_text().endswith("(trained 8 epochs; marker: its end)")
    assert "100 episodes per point" in fig._suptitle.get_text()
    fig = PL.plot_learning_curves(table, xlabel="epoch (50 iterations)")
    assert "(trained 8 epochs;" in fig.legends[0].texts[0].get_text()  # the unit, not the label
