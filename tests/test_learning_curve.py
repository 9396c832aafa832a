"""The full-demonstration policy's learning curve: a fixed probe of held-out episodes evaluated
during training (``evaluation.ProbeCallback``), its long table and the plateau rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from osil.config import load_config
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning.runs import Run
from osil.stats import wilson_interval


def _demos(tasks):
    # make_episodes reads only the list lengths; a demonstration is never run here
    return {t: [object()] * 3 for t in tasks}


SPLIT = {"ab": "train", "ab_c": "train", "abc": "train", "ab_cd": "test", "abcd": "test"}


def test_the_probe_holds_per_cell_episodes_in_every_cell_spread_over_its_tasks():
    eps = EV.probe_episodes(_demos(SPLIT), SPLIT, 5, seed=7)
    cells = pd.DataFrame(eps).groupby(["split", "stages"]).size().to_dict()
    assert cells == {("train", 1): 5, ("train", 2): 5, ("test", 2): 5, ("test", 3): 5}
    per_task = pd.DataFrame(eps).groupby("task").size().to_dict()
    assert per_task["ab"] == 3 and per_task["ab_c"] == 2  # round-robin over the sorted tasks


def test_the_probe_is_the_first_episodes_of_the_evaluation_with_that_seed():
    probe = EV.probe_episodes(_demos(SPLIT), SPLIT, 4, seed=7)
    full = EV.make_episodes(_demos(SPLIT), 10, 7, SPLIT)
    index = {(e["task"], e["episode"]): e["seed"] for e in full}
    assert all(index[(e["task"], e["episode"])] == e["seed"] for e in probe)
    assert all(e["start_stage"] == 0 and not e["one_stage"] for e in probe)


def _history(points):
    """A history with the probe columns of ``points``: (iteration, train k/n, test k/n)."""
    rows = []
    for it, (ks, ns), (kt, nt) in points:
        rows.append({"iteration": it, "epoch": it // 100, "round": 0,
                     "probe_train_success": ks / ns, "probe_train_episodes": ns,
                     "probe_train1_success": ks / ns, "probe_train1_episodes": ns,
                     "probe_test_success": kt / nt, "probe_test_episodes": nt})
    rows.insert(1, {"iteration": 150, "epoch": 1, "round": 0})  # an epoch without a point
    return pd.DataFrame(rows)


def test_the_learning_curve_reads_every_probe_point_with_its_interval():
    curve = EV.learning_curve(_history([(100, (10, 40), (3, 30)), (200, (30, 40), (9, 30))]))
    pooled = curve[(curve["split"] == "train") & (curve["stages"] == 0)]
    assert pooled["iteration"].tolist() == [100, 200]
    assert pooled["episodes"].tolist() == [40, 40]
    np.testing.assert_allclose(pooled[["lo", "hi"]].to_numpy()[1], wilson_interval(30, 40))
    assert set(curve[curve["split"] == "train"]["stages"]) == {0, 1}


@pytest.mark.parametrize("last, at_plateau", [((21, 40), True), ((35, 40), False)])
def test_a_split_is_at_a_plateau_when_its_last_two_points_agree(last, at_plateau):
    curve = EV.learning_curve(_history([(100, (2, 40), (0, 30)), (200, (20, 40), (5, 30)),
                                        (300, last, (6, 30))]))
    assert EV.plateau(curve) == {"train": at_plateau, "test": True}


def test_one_point_is_no_plateau():
    assert EV.plateau(EV.learning_curve(_history([(100, (20, 40), (5, 30))]))) == {
        "train": False, "test": False}


def _with_losses(history, losses):
    """``history`` with an epoch row every 100 iterations up to its last point, the loss of an
    epoch ``losses(iteration)``: rows between the probe points, as the trainer writes them."""
    last = int(history["iteration"].max())
    epochs = pd.DataFrame({"iteration": np.arange(100, last + 1, 100)})
    epochs["epoch"] = epochs["iteration"] // 100
    epochs["round"] = 0
    epochs["loss"] = [losses(int(i)) for i in epochs["iteration"]]
    points = history.dropna(subset=["probe_train_success"])
    merged = epochs.merge(points.drop(columns=["epoch", "round"]), on="iteration", how="left")
    return merged


def _noise(i):
    return 0.01 * ((i // 100) % 3 - 1)  # an epoch-to-epoch wobble of +-0.01


def test_the_curve_carries_the_mean_training_loss_of_the_window_before_each_point():
    hist = _with_losses(_history([(1000, (10, 40), (3, 30)), (2000, (12, 40), (4, 30))]),
                        lambda i: 3.0 - i / 1000 + _noise(i))
    curve = EV.learning_curve(hist)
    pooled = curve[(curve["split"] == "train") & (curve["stages"] == 0)]
    it = hist["iteration"]
    for point, got, se in zip(pooled["iteration"], pooled["loss"], pooled["loss_se"]):
        window = hist.loc[(it > point - EV.LOSS_WINDOW) & (it <= point), "loss"]
        assert len(window) == EV.LOSS_WINDOW // 100
        assert got == pytest.approx(window.mean())
        assert se == pytest.approx(window.std(ddof=1) / np.sqrt(len(window)))


@pytest.mark.parametrize("slope, verdict", [(0.0, "plateau"), (0.05, "loss falls")])
def test_agreeing_points_are_a_plateau_only_while_the_training_loss_stays_flat(slope, verdict):
    # the probe points agree on both splits; the loss falls by slope per 1 000 iterations
    points = [(1000, (20, 40), (5, 30)), (2000, (21, 40), (5, 30))]
    hist = _with_losses(_history(points), lambda i: 2.0 - slope * i / 1000 + _noise(i))
    curve = EV.learning_curve(hist)
    assert EV.plateau(curve) == {"train": True, "test": True}  # the points alone agree
    assert EV.plateau_verdicts(curve) == {"train": verdict, "test": verdict}


def test_disagreeing_points_are_changing_and_one_point_gives_no_verdict():
    hist = _with_losses(_history([(1000, (2, 40), (5, 30)), (2000, (35, 40), (5, 30))]),
                        lambda i: 2.0 + _noise(i))
    assert EV.plateau_verdicts(EV.learning_curve(hist)) == {"train": "changing",
                                                            "test": "plateau"}
    one = EV.learning_curve(_history([(100, (20, 40), (5, 30))]))
    assert EV.plateau_verdicts(one) == {"train": "one point", "test": "one point"}
    assert one["loss"].isna().all()  # a history without losses: no loss, no loss verdict


def test_the_round_fields_rename_the_dagger_rounds_but_keep_the_bc_pretraining(
        monkeypatch, tmp_path):
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path))
    cfg = load_config("stacking", "ci")
    before = [Run.of(cfg).checkpoint_path("dagger", r) for r in (0, 1)]
    for change in ({"dagger_episodes_per_task": 5}, {"dagger_iterations": 7},
                   {"dagger_beta": 0.25}):
        other = Run.of(dataclasses.replace(cfg, **change))
        after = [other.checkpoint_path("dagger", r) for r in (0, 1)]
        assert after[0] == before[0] and after[1] != before[1], change
        with pytest.raises(ValueError, match="change the run's key"):
            Run.of(cfg).with_config(**change)


def test_the_probe_settings_are_part_of_the_runs_key(monkeypatch, tmp_path):
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path))
    cfg = load_config("stacking", "ci")
    for change in ({"probe_every_epochs": 3}, {"probe_episodes_per_cell": 2}):
        assert Run.of(dataclasses.replace(cfg, **change)).dir != Run.of(cfg).dir, change


def test_the_probe_callback_writes_one_point_per_cell_and_repeats_on_the_same_weights():
    from test_stacking_policy import _trainer, layout_demo, net_for

    demos = {"ab_c": [layout_demo("ab c", s) for s in (0, 1)],
             "abc": [layout_demo("abc", s) for s in (2, 3)]}
    split = {"ab_c": "train", "abc": "test"}
    net = net_for(demos)
    trainer = _trainer(net, demos)
    cb = EV.ProbeCallback(demos, split, every=2, per_cell=2, seed=3, ensemble_seed=4, copies=2,
                          batch_envs=2, steps_per_stage=5)
    row = {"epoch": 1, "iteration": 5}
    cb.on_epoch_end(trainer, row)
    assert row == {"epoch": 1, "iteration": 5}  # not a probe epoch
    rows = []
    for _ in range(2):
        row = {"epoch": 2, "iteration": 10}
        cb.on_epoch_end(trainer, row)
        rows.append(row)
    assert rows[0] == rows[1]  # the same episodes, the same ensemble: the same outcomes
    assert rows[0]["probe_train1_episodes"] == rows[0]["probe_test2_episodes"] == 2
    assert rows[0]["probe_train_episodes"] == 2 and 0 <= rows[0]["probe_test_success"] <= 1
    assert trainer.model.training  # handed back in training mode


def test_the_learning_curve_figure_says_per_split_whether_it_is_at_a_plateau():
    import matplotlib

    matplotlib.use("Agg")
    from osil.stacking.reports import plots

    curve = EV.learning_curve(_history([(100, (2, 40), (0, 30)), (200, (20, 40), (5, 30)),
                                        (300, (35, 40), (6, 30))]))
    train, test = plots.plot_learning_curve(curve, bc_iterations=200)
    assert "still changing" in train.get_title() and "agree" in test.get_title()
    labels = test.get_legend().get_texts()
    assert [t.get_text().split(" (")[0] for t in labels] == [
        "1 stage", "all stage counts", "paper, after its training"]
