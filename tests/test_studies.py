"""Studies of trained stacking policies (osil.stacking.reports and the held-out and relabelled
data) and the tests behind them
(osil.significance): ensembles on paired episodes, relabellings, one episode watched."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from osil import significance as SG
from osil.stacking.data import heldout, relabelled
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import experiment, training
from osil.stacking.learning.network import StackingNetConfig
from osil.stacking.learning.policy import build_net, collate_demos
from osil.stacking.learning.runs import Run
from osil.stacking.reports import ensembles, relabelling, studies, watching, workload

TINY = dict(D=16, heads=2, nbr_heads=2, hidden=(32, 32), action_head="discrete",
            max_frames_per_stage=3, dropout_p=0.8)


# ------------------------------------------------------------------------------ significance

def test_paired_difference_counts_the_four_kinds_of_pair():
    d = SG.paired_difference([1, 1, 0, 0, 1, 1], [1, 0, 0, 1, 0, 1])
    assert (d.both, d.a_only, d.b_only, d.neither) == (2, 2, 1, 1)
    assert d.difference == pytest.approx(1 / 6)
    lo, hi = d.interval
    assert lo < d.difference < hi
    from scipy.stats import binomtest

    assert d.p_value == pytest.approx(binomtest(2, 3, 0.5).pvalue)
    same = SG.paired_difference([1, 0, 1], [1, 0, 1])
    assert same.difference == 0 and same.p_value == 1.0
    assert same.interval[0] < 0 < same.interval[1]
    with pytest.raises(ValueError, match="equal-length"):
        SG.paired_difference([1, 0], [1])


def test_the_paired_interval_covers_the_true_difference_at_about_95_percent():
    """Correlated pairs (as two ensemble sizes on the same episodes are): the interval holds
    the true difference in ~95% of simulated experiments, and is narrower than the interval
    that ignores the pairing."""
    from osil.stats import Rate, difference_interval

    rng = np.random.default_rng(0)
    n, trials, hits, narrower = 80, 2000, 0, 0
    # latent episode difficulty shared by both policies: strong positive correlation
    for _ in range(trials):
        u = rng.random(n)
        a, b = u < 0.8, u < 0.7  # p_A = 0.8, p_B = 0.7, A solves whatever B solves
        flip = rng.random(n) < 0.1  # some independent noise on A
        a = np.where(flip, rng.random(n) < 0.8, a)
        true = 0.8 - 0.7
        d = SG.paired_difference(a, b)
        lo, hi = d.interval
        hits += lo <= true <= hi
        ilo, ihi = difference_interval(Rate(int(a.sum()), n), Rate(int(b.sum()), n))
        narrower += (hi - lo) < (ihi - ilo)
    assert 0.93 <= hits / trials <= 0.985
    assert narrower / trials > 0.9


def test_homogeneity_statistic_is_pearsons_and_its_p_values_agree():
    from scipy.stats import chi2_contingency

    s, n = [40, 45, 38, 50], [50, 55, 48, 60]
    h = SG.homogeneity_test(s, n, simulations=4000, seed=1)
    table = np.array([s, np.subtract(n, s)]).T
    stat, p, dof, _ = chi2_contingency(table, correction=False)
    assert h.statistic == pytest.approx(stat) and h.dof == dof == 3
    assert h.p_value == pytest.approx(p)
    assert abs(h.p_monte_carlo - p) < 0.05  # large expected counts: the two agree
    assert SG.homogeneity_test(s, n, simulations=4000, seed=1) == h  # seeded


def test_homogeneity_detects_unequal_rates_and_keeps_its_size_under_equal_ones():
    rng = np.random.default_rng(3)
    unequal = SG.homogeneity_test([95, 60, 90], [100, 100, 100], simulations=2000)
    assert unequal.p_value < 1e-6 and unequal.p_monte_carlo < 1e-3
    # equal true rates near 100% (few expected failures): the Monte Carlo test rejects at 5%
    # in about 5% of experiments
    rejections = 0
    for i in range(200):
        s = rng.binomial(30, 0.95, size=24)
        rejections += SG.homogeneity_test(s, [30] * 24, simulations=500, seed=i).p_monte_carlo \
            < 0.05
    assert rejections / 200 < 0.1


def test_homogeneity_refuses_bad_counts():
    with pytest.raises(ValueError, match="at least two groups"):
        SG.homogeneity_test([3], [4])
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        SG.homogeneity_test([5, 1], [4, 4])


# ------------------------------------------------------------------------------ one episode

def layout_demo(layout: str, seed: int):
    from osil.stacking.data.dataset import episode_to_demo
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    env = load(layout, seed=seed)
    ep = run_episode(env, ScriptedPolicy.for_env(env))
    return episode_to_demo(ep, {}, clean=ep["actions"])


@pytest.fixture(scope="module")
def real_demos():
    return {"ab_c": [layout_demo("ab c", 0), layout_demo("ab c", 1)]}


def test_embedded_frames_are_the_frames_the_network_embeds(real_demos):
    demo = real_demos["ab_c"][0]
    net = build_net(StackingNetConfig(**TINY), real_demos, 0, 2, 4)
    frames = watching.embedded_frames(net, demo, copies=3, seed=7)
    d, ends = collate_demos([demo])
    sel = net.prepare_demo(d, torch.Generator().manual_seed(7), 3, ends)
    assert frames.shape == tuple(sel.mask.shape)
    for k in range(3):
        real = frames[k][frames[k] >= 0]
        assert np.all(np.diff(real) > 0) and real.max() < d.blocks.shape[1]
        torch.testing.assert_close(sel.blocks[k][sel.mask[k]], d.blocks[0, real],
                                   rtol=0, atol=0)
    # bounded per stage: at most 3 frames within each stage
    se = demo.extras["stage_ends"]
    assert np.sum(frames[0][frames[0] >= 0] <= se[0]) <= 3


def test_watching_an_episode_runs_the_evaluations_episode(real_demos):
    net = build_net(StackingNetConfig(**TINY), real_demos, 0, 2, 4)
    spec = EV.NetSpec.from_net(net, copies=2, seed=5)
    eps = EV.make_episodes(real_demos, 3, seed=0)
    rows, _ = EV.run_episodes(spec, eps, batch_envs=1, record=True)  # environments reused
    for ep, row in zip(eps, rows):
        w = watching.watch_episode(spec, ep)
        for k in ("outcome", "success", "steps", "stages_completed", "stage_ends"):
            assert w.row[k] == row[k], k
        traj = row["trajectory"]  # the same states and actions, step by step
        np.testing.assert_array_equal(w.actions, traj["actions"])
        for k, v in traj["observations"].items():
            np.testing.assert_array_equal(w.observations[k], v, err_msg=k)
        steps, K, H = row["steps"], 2, TINY["heads"]
        t = w.demo_frames.shape[1]
        assert w.attention["temporal/0"].shape == (steps, K, H, t)
        assert w.attention["final"].shape == (steps, K, 2, H, 3)
        rows_sum = w.attention["temporal/0"].sum(-1)
        np.testing.assert_allclose(rows_sum, 1.0, rtol=1e-4)  # weights over frames sum to 1
        assert w.demo_stage_ends == [int(x) for x in ep["demo"].extras["stage_ends"]]


def test_the_attention_figures_cut_a_final_stall_and_say_the_outcome(real_demos):
    import matplotlib

    matplotlib.use("Agg")
    net = build_net(StackingNetConfig(**TINY), real_demos, 0, 2, 4)
    spec = EV.NetSpec.from_net(net, copies=1, seed=5)
    (ep,) = EV.make_episodes(real_demos, 1, seed=0, steps_per_stage=60)
    w = watching.watch_episode(spec, ep)
    steps = w.row["steps"]
    shown = watching.shown_steps(w)
    pos = np.concatenate([w.observations["block_pos"].reshape(steps + 1, -1),
                          w.observations["gripper_pos"]], 1)
    moves = [t for t in range(1, steps + 1)
             if np.abs(pos[t] - pos[t - 1]).max() > watching.STALL_TOL]
    assert shown >= min(steps, (moves[-1] if moves else 0) + watching.STALL_MARGIN) or \
        shown == steps
    stalled = dataclasses.replace(w, observations={  # nothing moves after step 5
        k: np.concatenate([v[:6], np.repeat(v[5:6], len(v) - 6, 0)]) for k, v in
        w.observations.items()})
    assert watching.shown_steps(stalled) == min(steps, 5 + watching.STALL_MARGIN)
    for plot in (watching.plot_block_attention, watching.plot_demo_attention):
        axes = plot(stalled)
        title = axes[0].get_title()
        assert w.row["outcome"].replace("_", " ") in title and f"after {steps} steps" in title
        assert axes[0].images[0].get_array().shape[1] == watching.shown_steps(stalled)
        assert ("not shown" in title) == (watching.shown_steps(stalled) < steps)
        assert any(a.get_label() == "<colorbar>" for a in axes[0].figure.axes)


def test_watching_a_one_stage_episode_stops_after_its_stage(real_demos):
    net = build_net(StackingNetConfig(**TINY), real_demos, 0, 2, 4)
    spec = EV.NetSpec.from_net(net, copies=1, seed=5)
    eps = EV.stagewise_episodes(real_demos, 1, seed=0)
    rows, _ = EV.run_episodes(spec, eps, batch_envs=1)
    w = watching.watch_episode(spec, eps[0])
    assert (w.row["outcome"], w.row["steps"]) == (rows[0]["outcome"], rows[0]["steps"])


@pytest.mark.slow
def test_rendered_frames_and_key_frames_of_a_watched_episode(real_demos):
    from osil.stacking.world.render import gl_available, gl_unavailable_reason

    if not gl_available():
        pytest.skip(gl_unavailable_reason())
    net = build_net(StackingNetConfig(**TINY), real_demos, 0, 2, 4)
    spec = EV.NetSpec.from_net(net, copies=1, seed=5)
    ep = EV.make_episodes(real_demos, 1, seed=0)[0]
    w = watching.watch_episode(spec, ep, render=True, height=60, width=80)
    assert len(w.frames) == w.row["steps"] + 1 and w.frames[0].shape == (60, 80, 3)
    keys = watching.key_frames(w)
    assert keys[0][0] == "start" and len(keys) == 1 + len(w.row["stage_ends"]) + (
        0 if w.row["success"] else 1)
    plain = watching.watch_episode(spec, ep, render=True, height=60, width=80, label_blocks=False)
    assert not np.array_equal(plain.frames[0], w.frames[0])  # the letters are drawn
    with pytest.raises(ValueError, match="render=True"):
        watching.key_frames(watching.watch_episode(spec, ep))


# ------------------------------------------------------------------------------ with ci data

@pytest.fixture(scope="module")
def ci_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("ci_cache")


def _ci(monkeypatch, ci_cache):
    from osil.config import load_config


    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    cfg = dataclasses.replace(load_config("stacking", "ci"), eval_workers=1)
    data = experiment.load_data(cfg, progress=False)
    net = build_net(Run.of(cfg).net_config("dagger"), data.train, 0, 2, 4)
    return cfg, data, net


@pytest.mark.slow
def test_the_ensemble_sweep_runs_every_size_on_the_same_episodes(monkeypatch, ci_cache):


    cfg, data, net = _ci(monkeypatch, ci_cache)
    per = ensembles.ensemble_episodes(cfg, data, min_per_cell=3)
    full = experiment.eval_episodes(cfg, data)
    assert all(per[t] <= full[t] for t in per)
    main = experiment.evaluate_method(cfg, "dagger", net, data, progress=False)  # cfg.ensemble = 2
    real_evaluate = EV.evaluate

    def no_main_size(spec, *a, **kw):
        assert spec.copies != cfg.ensemble, "the main evaluation's size was run again"
        return real_evaluate(spec, *a, **kw)

    monkeypatch.setattr(EV, "evaluate", no_main_size)
    sweep = ensembles.ensemble_sweep(cfg, data, "dagger", sizes=(1, 2), min_per_cell=3, net=net,
                             progress=False)
    key = list(EV.EPISODE_KEY)
    one = sweep[sweep["copies"] == 1].set_index(key).sort_index()
    two = sweep[sweep["copies"] == 2].set_index(key).sort_index()
    assert one.index.equals(two.index) and len(one) == sum(per.values())
    cols = ["outcome", "success", "steps", "seed"]
    ref = main.set_index(key).loc[two.index, cols]
    pd.testing.assert_frame_equal(two[cols], ref)  # the main rows, taken not rerun
    # a fresh clone with the shipped main evaluation: its rows, not a rerun
    Run.of(cfg).evaluation_path("dagger", experiment.policy_spec(cfg, "dagger", net),
                      experiment.eval_episodes(cfg, data)).unlink()
    again = ensembles.ensemble_sweep(cfg, data, "dagger", sizes=(1, 2), min_per_cell=3, net=net,
                             progress=False, main=main)
    pd.testing.assert_frame_equal(again[cols], sweep[cols])
    with pytest.raises(ValueError, match="lacks some"):
        ensembles.ensemble_sweep(cfg, data, "dagger", sizes=(2,), min_per_cell=3, net=net,
                         progress=False, main=main.iloc[:1])
    table = ensembles.ensemble_table(sweep)
    assert set(table.columns.get_level_values("copies")) == {1, 2}
    from osil.config import load_config

    sc = load_config("stacking_studies", "ci", ensemble_sizes=(1, 2),
                     ensemble_min_episodes_per_cell=3)
    # counts what the sweep ran: one new size (2 is the main's)
    w = workload.studies_workload(cfg, sc, data)
    assert w.loc[("ensemble sweep", "sizes [1]", "episodes"), "count"] == len(one)
    assert w.loc[("ensemble sweep", "sizes [1]", "episodes"), "max_steps"] >= one["steps"].sum()
    pairs = ensembles.ensemble_pairs(sweep, reference=1)
    assert pairs["pairs"].sum() == len(one)
    with pytest.raises(ValueError, match="include it"):
        ensembles.ensemble_pairs(sweep, reference=5)


def _same_demo(a, b, exact=True):
    check = np.testing.assert_array_equal if exact else (
        lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7))
    assert a.obs and set(a.obs) <= set(b.obs) and set(a.extras) <= set(b.extras)
    check(a.actions, b.actions)
    for k in a.obs:
        check(a.obs[k], b.obs[k])
    for k in a.extras:
        check(a.extras[k], b.extras[k])


@pytest.mark.slow
def test_the_first_heldout_slots_are_the_heldout_files_and_only_they_are_collected(
        monkeypatch, ci_cache):
    from osil.config import load_config

    cfg, _, _ = _ci(monkeypatch, ci_cache)  # the whole held-out file, collected
    whole = heldout.load_heldout(cfg, progress=False)
    assert not any(isinstance(d, heldout.HeldoutDemos) for d in whole.heldout.values())
    lazy = heldout.load_heldout(cfg, progress=False, first=True)
    assert sorted(lazy.heldout) == sorted(whole.heldout) and lazy.key == whole.key
    task = sorted(lazy.heldout)[-1]
    d = lazy.heldout[task]
    assert isinstance(d, heldout.HeldoutDemos) and len(d) == len(whole.heldout[task]) == 2
    assert d.collected() == 0
    heldout.prefetch_heldout(lazy, {task: 1}, progress=False)
    assert d.collected() == 1 and all(lazy.heldout[t].collected() == 0 for t in lazy.heldout
                                      if t != task)
    _same_demo(d[0], whole.heldout[task][0])
    _same_demo(d[-1], whole.heldout[task][1])  # read: collected with the slot before it
    assert d.collected() == 2
    # the watched episode: the same episode, and no other slot of its task read
    fresh = heldout.load_heldout(cfg, progress=False, first=True)
    ep, ref = studies.main_episode(cfg, fresh, task, 0), studies.main_episode(cfg, whole, task, 0)
    assert {k: ep[k] for k in ("seed", "demo_slot", "split")} == {
        k: ref[k] for k in ("seed", "demo_slot", "split")}
    _same_demo(ep["demo"], ref["demo"])
    assert fresh.heldout[task].collected() == ref["demo_slot"] + 1
    # what notebook 04 reads is collected by the prefetch: the sweep then collects nothing
    sc = load_config("stacking_studies", "ci", ensemble_min_episodes_per_cell=3)
    fresh = heldout.load_heldout(cfg, progress=False, first=True)
    need = studies.heldout_needed(cfg, sc, fresh)
    heldout.prefetch_heldout(fresh, need, progress=False)

    def must_not_collect(*a, **kw):
        raise AssertionError("a held-out slot was collected after the prefetch")

    monkeypatch.setattr(heldout, "collect_heldout_first", must_not_collect)
    episodes = ensembles.ensemble_episodes(cfg, fresh, sc.ensemble_min_episodes_per_cell)
    eps = EV.make_episodes(fresh.heldout, episodes, 0, fresh.split_of)
    assert len(eps) == sum(episodes.values())
    studies.main_episode(cfg, fresh, studies.watched_task(fresh, sc), sc.attention_episode)


@pytest.mark.slow
def test_first_slots_of_a_task_of_several_shards_are_its_shards_demonstrations(
        monkeypatch, tmp_path):
    """Slots beyond the first shard: the shard of each slot is cut, not the first one
    repeated."""
    from osil.config import load_config
    from osil.stacking.data.dataset import collect_shard, collection_shards, task_name

    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path))
    dcfg = dataclasses.replace(load_config("stacking_data", "ci"), demos_per_shard=1,
                               test_demos_per_task=3, workers=1)
    task = task_name(collection_shards(dcfg, "heldout")[0]["layout"])
    got = heldout.collect_heldout_first(dcfg, {task: 2}, progress=False)[task]
    mine = [sh for sh in collection_shards(dcfg, "heldout") if task_name(sh["layout"]) == task][:2]
    want = [collect_shard(sh)[task][0] for sh in mine]
    assert len(got) == 2
    for a, b in zip(got, want):
        _same_demo(a, b, exact=False)
    assert not np.array_equal(got[0].actions[:5], got[1].actions[:5])  # two different shards
    with pytest.raises(ValueError, match="has not"):
        heldout.collect_heldout_first(dcfg, {task: 4}, progress=False)


@pytest.mark.slow
def test_relabelled_demonstrations_show_their_own_layout_and_are_evaluated(monkeypatch,
                                                                          ci_cache):
    from osil.stacking.world.layouts import Layout

    cfg, data, net = _ci(monkeypatch, ci_cache)
    where = relabelled.relabelling_split(cfg, "ab c")
    assert len(where) == 6 and set(where.values()) <= {"train", "test", "unseen"}
    for task, split in data.split_of.items():  # every task of the data is placed
        lay = task.replace("_", " ")
        if lay in where:
            assert where[lay] == split
    demos = relabelled.relabelled_demos(cfg, "ab c", demos_per_task=1, progress=False)
    assert sorted(demos) == sorted(str(x).replace(" ", "_") for x in
                                   Layout.parse("ab c").permutations())
    assert len(demos) == 6
    for task, ds in demos.items():
        lay = Layout.parse(task.replace("_", " "))
        (src, dst), = lay.stages
        last = ds[0].obs["block_rel"][-1]  # (N, 3) relative to the gripper
        dz = last[src, 2] - last[dst, 2]
        assert 0.03 < dz < 0.07 and np.abs(last[src, :2] - last[dst, :2]).max() < 0.02, task
    rows = relabelling.evaluate_relabellings(cfg, demos, "dagger", episodes_per_task=1, net=net,
                                   progress=False)
    assert sorted(rows["task"]) == sorted(demos) and len(rows) == 6

    def must_not_run(*a, **kw):
        raise AssertionError("a cached relabelling evaluation was run again")

    monkeypatch.setattr(EV, "evaluate", must_not_run)
    again = relabelling.evaluate_relabellings(cfg, demos, "dagger", episodes_per_task=1, net=net,
                                    progress=False)
    pd.testing.assert_frame_equal(again, rows)
    table = relabelling.relabelling_table(rows)
    assert table["episodes"].sum() == 6


@pytest.mark.slow
def test_a_replayed_demonstration_is_the_stored_one(monkeypatch, ci_cache):
    from osil.config import load_config
    from osil.stacking.data.dataset import load_dataset
    from osil.stacking.world.render import gl_available

    cfg, data, _ = _ci(monkeypatch, ci_cache)
    held = load_dataset(load_config("stacking_data", "ci"), "heldout", progress=False)
    task = sorted(held)[0]
    demo = held[task][1]
    render = gl_available()
    frames = watching.replay_demonstration(cfg, "heldout", task, 1, stored=demo, render=render,
                                    height=48, width=64)
    if render:
        assert len(frames) == demo.actions.shape[0] + 1
    with pytest.raises(RuntimeError, match="differs from the stored one"):
        watching.replay_demonstration(cfg, "heldout", task, 0, stored=demo, render=False)
    with pytest.raises(ValueError, match="no index"):
        watching.replay_demonstration(cfg, "heldout", task, 99, render=False)


# ------------------------------------------------------------------------------ claims

def _pairs_evals(a: str, b: str, succ_a, succ_b, stages=2):
    n = len(succ_a)
    base = {"task": "ab_c", "start_stage": 0, "stages": stages, "split": "train"}
    rows = [{**base, "method": a, "episode": i, "success": bool(s),
             "outcome": "success" if s else "manipulation failure"} for i, s in enumerate(succ_a)]
    rows += [{**base, "method": b, "episode": i, "success": bool(s),
              "outcome": "success" if s else "recoverable failure"} for i, s in enumerate(succ_b)]
    assert n == len(succ_b)
    return pd.DataFrame(rows)


def test_claim_verdicts_follow_the_intervals():
    from osil import claims as C

    rng = np.random.default_rng(0)
    same = rng.random(2000) < 0.8
    assert C.claim_bc_vs_dagger(_pairs_evals("bc", "dagger", same, same))[0] == C.HOLDS
    worse = same & (rng.random(2000) < 0.7)
    assert C.claim_bc_vs_dagger(_pairs_evals("bc", "dagger", worse, same))[0] == C.FAILS
    few = same[:12]
    assert C.claim_bc_vs_dagger(_pairs_evals("bc", "dagger", few, few))[0] == C.UNSURE
    long = _pairs_evals("dagger", "final_state", same, worse, stages=6)
    assert C.claim_full_vs_final(long)[0] == C.HOLDS
    assert C.claim_full_vs_final(_pairs_evals("dagger", "final_state", worse, same, 6))[0] \
        == C.FAILS
    short = _pairs_evals("dagger", "final_state", same, worse, stages=2)  # not 5+ stages
    assert C.claim_full_vs_final(short)[0] == C.UNSURE
    assert C.claim_full_vs_snapshot(_pairs_evals("dagger", "snapshot", same, same))[0] \
        == C.HOLDS
    assert C.claim_full_vs_snapshot(_pairs_evals("dagger", "snapshot", worse, same))[0] \
        == C.FAILS


def test_a_comparison_of_two_policies_at_the_floor_cannot_tell():
    from osil import claims as C

    rng = np.random.default_rng(1)
    zero = np.zeros(400, bool)
    rare = rng.random(400) < 0.012  # ~1%: its interval's top stays below the floor
    assert C.claim_full_vs_final(_pairs_evals("dagger", "final_state", zero, rare, 6))[0] \
        == C.UNSURE  # paired, the 1-point gap alone would say "does not hold"
    verdict, text = C.claim_bc_vs_dagger(_pairs_evals("bc", "dagger", zero, zero))
    assert verdict == C.UNSURE and "floor" in text  # equal at 0% is no evidence of equality
    lifted = rng.random(400) < 0.3  # one side off the floor: the verdict is the interval's
    assert C.claim_full_vs_final(_pairs_evals("dagger", "final_state", lifted, zero, 6))[0] \
        == C.HOLDS


def test_the_failure_claim_counts_manipulation_failures_among_failures():
    from osil import claims as C

    ev = _pairs_evals("dagger", "bc", [0] * 30 + [1] * 10, [1] * 40)
    verdict, text = C.claim_failures(ev)
    assert verdict == C.HOLDS and "n=30" in text  # 30 manipulation failures of 30 failures
    ev = _pairs_evals("bc", "dagger", [1] * 40, [0] * 30 + [1] * 10)  # recoverable ones
    assert C.claim_failures(ev)[0] == C.FAILS


def test_the_particle_and_relabelling_claims():
    from osil import claims as C

    def particle(att_big, plain_big):
        rows = []
        for split in ("train", "test"):
            for n, att, plain in ((2, 1.0, 1.0), (10, att_big, plain_big)):
                rows += [{"architecture": "lstm_attention", "landmarks": n, "split": split,
                          "success": att, "episodes": 100},
                         {"architecture": "plain_lstm", "landmarks": n, "split": split,
                          "success": plain, "episodes": 100},
                         {"architecture": "final_state_attention", "landmarks": n,
                          "split": split, "success": 0.99, "episodes": 400}]
        return pd.DataFrame(rows)

    assert C.claim_attention(particle(0.95, 0.05))[0] == C.HOLDS
    assert C.claim_attention(particle(0.05, 0.95))[0] == C.FAILS
    assert C.claim_attention(particle(0.50, 0.45))[0] == C.UNSURE
    assert C.claim_final_state_particle(particle(1, 1))[0] == C.HOLDS
    from osil.stats import wilson_interval

    def relabelled(rates, n):
        lo, hi = zip(*(wilson_interval(round(r * n), n) for r in rates))
        return pd.DataFrame({"success": rates, "episodes": [n] * len(rates), "ci_low": lo,
                             "ci_high": hi})

    assert C.claim_relabellings(relabelled([0.9] * 24, 100), simulations=2000)[0] == C.HOLDS
    # no difference detected, but 30 episodes a task cannot show equality within 10 points
    assert C.claim_relabellings(relabelled([0.9] * 24, 30), simulations=2000)[0] == C.UNSURE
    unequal = relabelled([0.5] * 12 + [0.95] * 12, 100)
    assert C.claim_relabellings(unequal, simulations=2000)[0] == C.FAILS
    table = C.check_claims()  # nothing given: every claim cannot tell
    assert list(table.index) == [k for k, _, _ in C.CLAIMS]
    assert set(table["verdict"]) == {C.UNSURE}


def test_the_ensemble_claim_compares_the_gains_at_few_and_many_stages():
    from osil import claims as C

    def pairs(gain_few, gain_many, n=400):
        rows = []
        for s, g in ((1, gain_few), (2, gain_few), (5, gain_many), (6, gain_many)):
            a_only, b_only = int(n * max(g, 0)) + 2, int(n * max(-g, 0)) + 2
            d = SG.paired_difference([1] * a_only + [0] * b_only + [1] * (n - a_only - b_only),
                                     [0] * a_only + [1] * b_only + [1] * (n - a_only - b_only))
            rows.append({"copies": 10, "stages": s, **d.as_dict()})
        return pd.DataFrame(rows).set_index(["copies", "stages"])

    assert C.claim_ensembles(pairs(0.08, 0.0))[0] == C.HOLDS
    assert C.claim_ensembles(pairs(0.0, 0.08))[0] == C.FAILS
    assert C.claim_ensembles(pairs(0.01, 0.0, n=40))[0] == C.UNSURE
    assert C.claim_ensembles(None)[0] == C.UNSURE


# ------------------------------------------------------------------------------ pictures, config

def test_side_by_side_holds_the_shorter_sequence_and_refuses_unequal_heights():
    from osil.stacking.world.render import side_by_side

    a = [np.full((10, 8, 3), i, np.uint8) for i in range(3)]
    b = [np.full((10, 6, 3), 200, np.uint8)]
    out = side_by_side(a, b, gap=2)
    assert len(out) == 3 and out[0].shape == (10, 16, 3)
    assert (out[2][:, :8] == 2).all() and (out[2][:, 10:] == 200).all()
    titled = side_by_side(a, b, titles=("demo", "policy"))
    assert titled[0].shape[0] > 10
    with pytest.raises(ValueError, match="heights"):
        side_by_side(a, [np.zeros((12, 6, 3), np.uint8)])


def test_a_video_is_written_whole_and_recorded(tmp_path):
    import imageio.v2 as imageio

    from osil.figures import Outputs

    out = Outputs("04_ensembles_failures.ipynb", "ci", {"seed": 0}, directory=tmp_path)
    frames = [np.full((33, 45, 3), 10 * i, np.uint8) for i in range(7)]  # odd sizes: cropped
    path = out.save_video(frames, "clip", "a test clip", fps=5)
    back = imageio.mimread(path)
    assert len(back) == 7 and back[0].shape == (32, 44, 3)
    import json

    entry = json.loads((tmp_path / "manifest.json").read_text())["clip.mp4"]
    assert entry["kind"] == "video" and entry["files"] == ["clip.mp4"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".manifest.lock", "clip.mp4",
                                                          "manifest.json"]


def test_the_studies_config_refuses_bad_layouts_and_sizes():
    from osil.config import load_config

    sc = load_config("stacking_studies", "ci")
    assert sc.stacking_scale == "ci"
    with pytest.raises(ValueError, match="not a layout"):
        load_config("stacking_studies", "ci", relabel_layout="abq")
    with pytest.raises(ValueError, match="more than 6 blocks"):
        load_config("stacking_studies", "ci", relabel_layout="abcdefg")
    with pytest.raises((TypeError, ValueError), match="ensemble_sizes"):
        load_config("stacking_studies", "ci", ensemble_sizes=(1, 0))


# ------------------------------------------------------------------------------ shipped policies

@pytest.mark.slow
def test_shipped_policies_load_only_for_the_run_that_trained_them(monkeypatch, tmp_path,
                                                                  ci_cache):
    import shutil

    from osil.io import CorruptFileError
    from osil.stacking.learning import shipped

    cfg, data, _ = _ci(monkeypatch, ci_cache)
    cfg = dataclasses.replace(cfg, methods=("bc", "dagger"))
    res = experiment.run(cfg, progress=False)
    monkeypatch.setattr(shipped, "shipped_dir", lambda scale: tmp_path / "shipped" / scale)
    held = heldout.load_heldout(cfg, progress=False)
    from_cache = shipped.main_evaluations(cfg, held)  # nothing shipped yet: the cache's
    assert from_cache is not None and set(from_cache["method"]) == {"bc", "dagger", "demo"}
    folder = shipped.ship(cfg, res, "ci", commit="test")
    assert sorted(p.name for p in folder.iterdir()) == [
        "README.md", "bc.pt", "card.json", "dagger.pt", "evaluations.csv.gz"]
    assert shipped.card("ci")["run"] == shipped.policies_id(cfg) == Run.of(cfg).dir.name
    cached = training.load_policy(cfg, "dagger")
    shutil.rmtree(Run.of(cfg).folder())  # a fresh clone: nothing cached
    net = shipped.load_policy(cfg, "dagger")
    for k, v in cached.state_dict().items():
        torch.testing.assert_close(net.state_dict()[k], v, rtol=0, atol=0)
    ev = shipped.main_evaluations(cfg, held)
    cols = ["method", "task", "episode", "outcome", "success", "steps"]
    pd.testing.assert_frame_equal(
        ev[cols].sort_values(cols[:3]).reset_index(drop=True),
        from_cache[cols].sort_values(cols[:3]).reset_index(drop=True), check_dtype=False)
    other = dataclasses.replace(cfg, bc_iterations=cfg.bc_iterations + 1)
    assert shipped.load_policy(other, "dagger", scale="ci", verbose=False) is None
    assert "bc_iterations" in shipped.why_not_shipped(other, "ci")
    from osil.nn import scoring  # trained with one scoring implementation, refused by the other

    theirs = scoring.implementation()
    ours = "torch" if theirs == "kernel" else "kernel"
    monkeypatch.setitem(scoring._CHOSEN, "impl", ours)
    assert shipped.load_policy(cfg, "dagger", scale="ci", verbose=False) is None
    assert (f"differs in scoring (a config field, the data or the learning code changed since "
            f"they were shipped); the attention scoring here is {ours!r}, theirs {theirs!r}"
            in shipped.why_not_shipped(cfg, "ci"))
    monkeypatch.setitem(scoring._CHOSEN, "impl", theirs)
    assert shipped.main_evaluations(other, held, scale="ci") is None
    raw = bytearray((folder / "dagger.pt").read_bytes())
    raw[-10] ^= 0xFF
    (folder / "dagger.pt").write_bytes(bytes(raw))
    # a shipped file is restored from git, not rebuilt
    with pytest.raises(CorruptFileError, match=r"dagger\.pt .*git checkout -- policies/"):
        shipped.load_policy(cfg, "dagger")


def test_the_shipped_loaders_check_their_names_first():
    from osil.config import load_config
    from osil.stacking.learning import shipped

    cfg = load_config("stacking", "ci")
    with pytest.raises(ValueError, match=r"unknown method 'dagr' \(did you mean 'dagger'\?\): "
                                         r"choose one of bc, dagger, snapshot"):
        shipped.load_policy(cfg, "dagr")
    with pytest.raises(ValueError, match=r"unknown scale 'smal': choose one of ci, small, paper"):
        shipped.load_policy(cfg, "dagger", scale="smal")
    with pytest.raises(ValueError, match=r"unknown method 'dagr'"):
        training.load_policy(cfg, "dagr")
    with pytest.raises(ValueError, match=r"unknown scale"):
        shipped.card("tiny")


def test_tables_5_and_6_as_a_reader_sees_them():
    """One 'rate [lo, hi] (n=...)' cell per size and stage count (Table 5) or relabelling
    (Table 6) beside the paper's number; the paired table names its columns."""
    from osil.plotting import rate_cell
    from osil.significance import paired_difference

    rng = np.random.default_rng(3)
    rows = [{"task": f"t{s}", "episode": e, "start_stage": 0, "stages": s, "copies": k,
             "success": bool(rng.random() < 0.5)}
            for s in (1, 2) for e in range(8) for k in (1, 10)]
    sweep = pd.DataFrame(rows)
    t5 = ensembles.ensemble_paper_table(ensembles.ensemble_table(sweep))
    g = sweep[(sweep.stages == 2) & (sweep.copies == 10)]
    assert t5.loc[2, ("10 copies", "ours")] == rate_cell(int(g.success.sum()), len(g))
    assert t5.loc[2, ("10 copies", "paper")] == "94.6%"  # Table 5, 2 stages, 10 copies
    pairs = ensembles.ensemble_pairs_table(ensembles.ensemble_pairs(sweep, reference=1))
    d = paired_difference(g.success.to_numpy(),
                          sweep[(sweep.stages == 2) & (sweep.copies == 1)].success.to_numpy())
    cell = pairs.loc["10 copies, 2 stages", "difference to 1 copy (points)"]
    assert cell.startswith(f"{100 * d.difference:+.1f} [")
    assert pairs.loc["10 copies, 2 stages", "paired episodes"] == 8
    rel = pd.DataFrame([{"layout": lay, "success": bool(i % 3 == 0)}
                        for lay in ("abcd", "bacd") for i in range(6)])
    t6 = relabelling.relabelling_paper_table(relabelling.relabelling_table(rel))
    assert list(t6.index) == ["abcd", "bacd"]
    assert t6.loc["abcd", "ours"] == rate_cell(2, 6) and t6.loc["bacd", "paper"] == "92.0%"


def test_figure_a5_redraws_from_its_saved_table(tmp_path):
    """The figure drawn from the sweep's rows and from its table read back from csv is the
    same figure (points and interval ends)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(5)
    sweep = pd.DataFrame([{"task": f"t{s}", "episode": e, "start_stage": 0, "stages": s,
                           "copies": k, "success": bool(rng.random() < 0.4)}
                          for s in (1, 2, 3) for e in range(9) for k in (1, 5)])
    table = ensembles.ensemble_figure_table(sweep)
    table.to_csv(tmp_path / "a5.csv")
    back = pd.read_csv(tmp_path / "a5.csv", index_col=["copies", "stages"])

    def drawn(data):
        ax = ensembles.plot_ensembles(data)
        out = [np.asarray(line.get_xydata()) for line in ax.lines]
        plt.close(ax.figure)
        return out

    a, b = drawn(sweep), drawn(back)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y)
    g = sweep[(sweep.copies == 5) & (sweep.stages == 2)]
    assert back.loc[(5, 2), "episodes"] == len(g)
    assert back.loc[(5, 2), "success"] == pytest.approx(g.success.mean())


def test_figure_a5_draws_a_size_that_succeeds_everywhere():
    """A size at 100% in every cell (the Wilson upper end one float step below 1) draws, with
    zero-length upper bars, instead of matplotlib rejecting a negative error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sweep = pd.DataFrame([{"task": f"t{s}", "episode": e, "start_stage": 0, "stages": s,
                           "copies": k, "success": True}
                          for s in (1, 2, 3) for e in range(102) for k in (1, 10)])
    table = ensembles.ensemble_figure_table(sweep)
    assert (table["ci_high"] < table["success"]).all()  # 102 episodes: 1 - 1e-16 (precondition)
    ax = ensembles.plot_ensembles(table)
    ours = [c.lines[0] for c in ax.containers if "ours" in str(c.get_label())]
    assert len(ours) == 2 and all(np.allclose(line.get_xydata()[:, 1], 100) for line in ours)
    plt.close(ax.figure)


def test_figure_a4_draws_relabellings_that_all_succeed():
    """Relabellings at 100% (upper end one float step below 1) draw with zero-length bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rel = pd.DataFrame([{"layout": lay, "success": True}
                        for lay in ("abcd", "bacd") for _ in range(102)])
    table = relabelling.relabelling_table(rel)
    assert (table["ci_high"] < table["success"]).all()  # the round-off (precondition)
    ax = relabelling.plot_relabellings(table)
    assert np.allclose([p.get_height() for p in ax.patches[:2]], 100)
    plt.close(ax.figure)
