"""The levers that make long stacking tasks affordable: length-grouped batches, temporal dropout
bounded per stage, evaluation cells of at least n episodes, stage-wise points per stage index;
and the particle budget curve's reading of a learning curve."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from osil.config import load_config
from osil.data.hdf5 import StoredDemo
from osil.data.sampler import PairedSampler
from osil.particle import budget as PB
from osil.stacking.data.dataset import layout_of, task_name, task_set
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import lockstep
from osil.stacking.learning.network import (
    DemoBatch,
    StackingNetConfig,
    StackingPolicyNet,
    stage_dropout_frames,
    temporal_dropout_frames,
)
from osil.stacking.learning.policy import PairSampler, collate_demos, embed_each


def _stored(rng, n_blocks: int, stages: int, steps_per_stage: int = 6) -> StoredDemo:
    T = stages * steps_per_stage + 1
    return StoredDemo(
        {"block_rel": rng.normal(size=(T, n_blocks, 3)).astype(np.float32),
         "gripper_state": rng.normal(size=(T, 2)).astype(np.float32)},
        rng.uniform(-1, 1, (T - 1, 4)).astype(np.float32),
        {"actions_clean": rng.uniform(-1, 1, (T - 1, 4)).astype(np.float32),
         "stage_ends": np.arange(1, stages + 1, dtype=np.int32) * steps_per_stage},
        {})


def _layout_tasks(per_stage: int = 2, demos: int = 3, seed: int = 0) -> dict:
    """Real layout names of 1-7 stages (the first ``per_stage`` training layouts of each) with
    synthetic demonstrations whose length grows with the stages."""
    rng = np.random.default_rng(seed)
    out = {}
    for s in range(1, 8):
        for lay in [lay for lay in task_set()["train"] if lay.num_stages == s][:per_stage]:
            out[task_name(lay)] = [_stored(rng, lay.num_blocks, s) for _ in range(demos)]
    return out


# ------------------------------------------------------------------------------ grouped batches

def test_grouped_batches_share_a_stage_count_and_keep_every_task_equally_likely():
    demos = _layout_tasks(per_stage=3)
    # uneven groups (3 / 1 tasks) so that drawing a group uniformly would show
    demos = {t: d for t, d in demos.items() if layout_of(t).num_stages in (2, 5)}
    drop = [t for t in demos if layout_of(t).num_stages == 5][1:]
    demos = {t: d for t, d in demos.items() if t not in drop}
    sampler = PairSampler(demos, batch_tasks=4, pairs_per_demo=2, grouping="stages")
    rng = np.random.default_rng(0)
    counts: Counter = Counter()
    draws = 3000
    for _ in range(draws):
        b = sampler.sample(rng)
        assert len({layout_of(t).num_stages for t in b.tasks}) == 1  # one stage count a batch
        counts.update(b.tasks)
    assert set(counts) == set(demos)  # every task is reachable
    freq = np.array([counts[t] for t in sorted(demos)]) / (draws * 4)
    # each slot draws task t with probability 1 / #tasks (documented); binomial sd ~0.004
    assert np.abs(freq - 1 / len(demos)).max() < 0.02, freq


def test_without_groups_the_draws_are_the_plain_samplers():
    demos = _layout_tasks(per_stage=1)
    plain = PairedSampler(demos, 4, 2, pad=True)
    grouped_off = PairSampler(demos, 4, 2, grouping="none")
    for seed in range(5):
        a = plain.sample(np.random.default_rng(seed))
        b = grouped_off.sample(np.random.default_rng(seed))
        assert a.tasks == b.tasks
        assert all(x is y for x, y in zip(a.cond, b.cond))


def test_grouping_refuses_an_unknown_mode_and_a_task_without_a_group():
    demos = _layout_tasks(per_stage=1)
    with pytest.raises(ValueError, match="unknown batch grouping"):
        PairSampler(demos, 4, 2, grouping="length")
    with pytest.raises(ValueError, match="no group for tasks"):
        PairedSampler(demos, 4, 2, groups={})


def test_grouped_batches_pad_less():
    demos = _layout_tasks(per_stage=2)
    pads = {}
    for grouping in ("none", "stages"):
        sampler = PairSampler(demos, 8, 2, grouping=grouping)
        rng = np.random.default_rng(1)
        waste = []
        for _ in range(200):
            demo, _ = collate_demos(sampler.sample(rng).cond)
            waste.append(1 - float(demo.mask.float().mean()))  # padded share of the frames
        pads[grouping] = np.mean(waste)
    assert pads["stages"] < 0.5 * pads["none"], pads


# ------------------------------------------------------------------------------ bounded dropout

def _ragged(seed: int = 0, B: int = 6, T: int = 60):
    """Masks and stage ends of ``B`` demonstrations of random lengths and stage splits."""
    rng = np.random.default_rng(seed)
    mask = torch.zeros(B, T, dtype=torch.bool)
    ends = torch.full((B, 5), -1, dtype=torch.long)
    for b in range(B):
        L = int(rng.integers(3, T + 1))
        mask[b, :L] = True
        S = int(rng.integers(1, 6))
        cuts = np.sort(rng.choice(np.arange(L - 1), size=S - 1, replace=False)) \
            if S > 1 else np.array([], int)
        e = list(cuts) + [L - 1 - int(rng.integers(0, 2))]  # sometimes steps after the last end
        ends[b, :S] = torch.as_tensor(sorted(set(e)))
    return mask, ends


@pytest.mark.parametrize("p,cap", [(0.8, 3), (0.5, 4), (0.0, 2), (0.95, 10)])
def test_stage_bounded_dropout_keeps_the_frames_it_promises(p, cap):
    mask, ends = _ragged()
    copies = 3
    frames, fmask = stage_dropout_frames(mask, ends, p, cap, torch.Generator().manual_seed(0),
                                         copies)
    B = mask.shape[0]
    assert frames.shape[0] == copies * B
    for row in range(copies * B):
        b = row % B
        L = int(mask[b].sum())
        e = [int(x) for x in ends[b] if x >= 0]
        bounds = [-1] + e[:-1] + [L - 1]  # the last stage takes the steps after its end
        kept = frames[row][fmask[row]].tolist()
        assert kept == sorted(set(kept)) and all(0 <= f < L for f in kept)
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            Ls = hi - lo
            n = sum(lo < f <= hi for f in kept)
            want = min(max(1, math.ceil(Ls * (1 - p) - 1e-9)), cap, Ls)
            assert n == want, (row, lo, hi, n, want)


def test_stage_bounded_dropout_draws_copies_independently_and_reproducibly():
    mask, ends = _ragged(seed=3)
    a = stage_dropout_frames(mask, ends, 0.5, 4, torch.Generator().manual_seed(7), copies=2)
    b = stage_dropout_frames(mask, ends, 0.5, 4, torch.Generator().manual_seed(7), copies=2)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    B = mask.shape[0]
    assert not torch.equal(a[0][:B], a[0][B:])  # two copies, two draws


def test_a_cap_no_smaller_than_any_stage_keeps_the_rule_per_stage_and_the_network_uses_it():
    # the network's full conditioning reads the cap and the stage ends; without a cap it keeps
    # the paper's count over the whole demonstration
    B, T, N = 2, 40, 3
    demo = DemoBatch(torch.randn(B, T, N, 3), torch.randn(B, T, 2))
    ends = torch.tensor([[9, 19, 39], [29, 39, -1]])
    capped = StackingPolicyNet(StackingNetConfig(D=8, hidden=(16,), dropout_p=0.5,
                                                 max_frames_per_stage=3))
    kept = capped.prepare_demo(demo, torch.Generator().manual_seed(0), stage_ends=ends)
    assert kept.mask.sum(1).tolist() == [9, 6]  # 3 + 3 + 3; 3 + 3
    plain = StackingPolicyNet(StackingNetConfig(D=8, hidden=(16,), dropout_p=0.5))
    kept = plain.prepare_demo(demo, torch.Generator().manual_seed(0), stage_ends=ends)
    assert kept.mask.sum(1).tolist() == [20, 20]
    f, _ = temporal_dropout_frames(demo.mask, 0.5, torch.Generator().manual_seed(0))
    assert f.shape[1] == 20
    with pytest.raises(ValueError, match="needs stage_ends"):
        capped.prepare_demo(demo, torch.Generator().manual_seed(0))


def test_acting_with_a_cap_embeds_each_demonstration_by_its_own_stages():
    rng = np.random.default_rng(0)
    d = _stored(rng, 4, stages=3, steps_per_stage=20)
    net = StackingPolicyNet(StackingNetConfig(D=8, hidden=(16,), dropout_p=0.5,
                                              max_frames_per_stage=2)).eval()
    emb = embed_each(net, [d], copies=4, seeds=[0])
    assert emb.time_mask.sum(1).tolist() == [6] * 4  # 2 frames x 3 stages, every copy


def test_small_trains_on_every_stage_count_with_length_grouped_batches():
    cfg = load_config("stacking", "small")
    data = load_config("stacking_data", "small")
    assert cfg.max_stages is None and data.train_max_stages == 7 and data.test_max_stages == 8
    assert cfg.batch_grouping == "stages"  # the per-stage frame cap reads stage ends: off
    # the paper's choices stay available: paper scale uses neither lever
    paper = load_config("stacking", "paper")
    assert paper.batch_grouping == "none" and paper.max_frames_per_stage == 0
    assert set(cfg.methods) == {"bc", "dagger", "snapshot", "final_state"}


# ------------------------------------------------------------------------------ evaluation cells

def _zero_episodes(layout: str, n: int, **kw) -> list[dict]:
    """``n`` episode specs of ``layout`` for a policy that reads no demonstration."""
    from osil.stacking.world.layouts import Layout

    return EV.make_episodes({task_name(Layout.parse(layout)): [None]}, n, seed=0, **kw)


def test_the_time_limit_travels_with_each_episode_through_a_pooled_environment():
    """A do-nothing policy times out at exactly its episode's limit, whatever limit the
    environment (reused: one slot, one block count) had in the episode before, and a limit above
    the environment's own default is not cut short by the environment's termination."""
    from osil.stacking.world.outcomes import Outcome
    from osil.stacking.world.task import STEPS_PER_STAGE

    limits = [7, 13, STEPS_PER_STAGE + 5, 7]
    eps = [_zero_episodes("ab", 1, steps_per_stage=k)[0] for k in limits]
    rows, _ = lockstep.run_lockstep(EV.ZeroSpec().actor(eps), eps, batch_envs=1)
    assert [r["steps"] for r in rows] == limits
    assert [r["steps_per_stage"] for r in rows] == limits
    assert {r["outcome"] for r in rows} == {Outcome.RECOVERABLE.value}
    # a full episode gets the limit per stage left; a one-stage episode one stage's
    full = _zero_episodes("abc", 1, steps_per_stage=9)  # 2 stages from stage 0
    one = _zero_episodes("abc", 1, steps_per_stage=9, start_stages=1, one_stage=True)
    rows, _ = lockstep.run_lockstep(EV.ZeroSpec().actor(full + one), full + one, batch_envs=1)
    assert [r["steps"] for r in rows] == [18, 9]
    # no limit given: the environment's
    assert _zero_episodes("ab", 1)[0]["steps_per_stage"] == STEPS_PER_STAGE
    with pytest.raises(ValueError, match="steps_per_stage must be >= 1"):
        _zero_episodes("ab", 1, steps_per_stage=0)


def test_the_policies_time_limit_is_in_the_key_and_the_price():
    """``eval_steps_per_stage`` keys the run (it changes rollouts, stage-wise points and
    evaluations) and bounds the priced steps of every episode phase."""
    import dataclasses

    from osil.stacking.learning import runs
    from osil.stacking.reports import workload

    cfg = load_config("stacking", "small")
    assert cfg.eval_steps_per_stage == 90
    longer = dataclasses.replace(cfg, eval_steps_per_stage=120)
    assert runs.run_key(cfg) != runs.run_key(longer)
    w = {c.eval_steps_per_stage: workload.workload(c).dropna(subset=["max_steps"])
         for c in (cfg, longer)}
    assert (w[90]["count"].values == w[120]["count"].values).all()
    np.testing.assert_array_equal(w[90]["max_steps"].to_numpy() * 120,
                                  w[120]["max_steps"].to_numpy() * 90)


def test_every_cell_gets_at_least_its_episodes():
    ts = task_set()
    split_of = {task_name(lay): "train" for lay in ts["train"]}
    split_of.update({task_name(lay): "test" for lay in ts["test"]})
    counts = EV.episodes_per_cell(sorted(split_of), 1, 100, split_of)
    cells: Counter = Counter()
    for t, n in counts.items():
        cells[(split_of[t], layout_of(t).num_stages)] += n
    assert len(cells) == 13  # 1-7 train, 2 and 4-8 test
    assert min(cells.values()) >= 100
    # and no more than one episode per task above it
    size = Counter((split_of[t], layout_of(t).num_stages) for t in counts)
    assert all(cells[c] < 100 + size[c] for c in cells)
    assert EV.episodes_per_cell(sorted(split_of), 7, 0, split_of) == {t: 7 for t in split_of}


def test_per_task_counts_give_the_int_counts_episodes():
    rng = np.random.default_rng(0)
    demos = {"ab_c": [_stored(rng, 3, 1) for _ in range(2)],
             "ab_cd": [_stored(rng, 4, 2) for _ in range(2)]}
    by_task = EV.make_episodes(demos, {"ab_c": 3, "ab_cd": 1}, seed=5)
    by_int = EV.make_episodes(demos, 3, seed=5)
    assert [(e["task"], e["episode"]) for e in by_task] == [
        ("ab_c", 0), ("ab_c", 1), ("ab_c", 2), ("ab_cd", 0)]
    same = {(e["task"], e["episode"]): e["seed"] for e in by_int}
    assert all(same[(e["task"], e["episode"])] == e["seed"] for e in by_task)


def test_stagewise_per_stage_spreads_its_episodes_over_the_tasks_with_that_stage():
    demos = _layout_tasks(per_stage=2, demos=2)
    eps = EV.stagewise_episodes(demos, per_stage=5, seed=3)
    per_stage = Counter(e["stage"] for e in eps)
    assert per_stage == {s: 5 for s in range(1, 8)}
    for s in range(1, 8):
        tasks = Counter(e["task"] for e in eps if e["stage"] == s)
        have = sorted(t for t in demos if layout_of(t).num_stages >= s)
        assert set(tasks) == set(have[:5]) or set(tasks) == set(have)  # round-robin
        assert max(tasks.values()) - min(tasks.values()) <= 1
    # each one is the episode make_episodes gives for that (task, stage, index)
    every = {(e["task"], e["start_stage"], e["episode"]): e["seed"]
             for e in EV.make_episodes(demos, 5, 3, start_stages="all", one_stage=True)}
    assert all(every[(e["task"], e["start_stage"], e["episode"])] == e["seed"] for e in eps)


# ------------------------------------------------------------------------------ particle budget

def test_the_budget_table_finds_the_first_point_whose_interval_reaches_the_paper():
    h = pd.DataFrame({"epoch": [1, 2, 3, 4], "iteration": [100, 200, 300, 400],
                      "train_seconds": [60.0, 120.0, 180.0, 240.0],
                      "train_success": [0.10, 0.50, 0.93, 1.00],
                      "test_success": [0.10, 0.20, 0.30, 0.40]})
    curve = PB.curves({("plain_lstm", 4): h}, episodes=100)
    assert len(curve) == 8 and (curve["episodes"] == 100).all()
    paper = {"train": pd.DataFrame({"plain_lstm": [95.0]}, index=[4]),
             "test": pd.DataFrame({"plain_lstm": [99.0]}, index=[4])}
    table = PB.budget_table(curve, paper)
    # 93/100 is below 95%, but its interval [86.3, 96.6] reaches it
    assert table.loc[(4, "train"), "reaches_paper_at"] == 300
    assert table.loc[(4, "train"), "minutes_to_paper"] == 3.0
    assert pd.isna(table.loc[(4, "test"), "reaches_paper_at"])
    assert table.loc[(4, "test"), "curve_%"] == 40.0


# ------------------------------------------------------------------------------ comparisons

def test_difference_interval_matches_newcombes_worked_example():
    from osil.stats import Rate, difference_interval

    lo, hi = difference_interval(Rate(56, 70), Rate(48, 80))  # Newcombe (1998), method 10
    assert (round(lo, 4), round(hi, 4)) == (0.0524, 0.3339)
    assert all(math.isnan(v) for v in difference_interval(Rate(0, 0), Rate(1, 2)))


def test_the_paper_comparisons_pool_the_stage_counts_they_name():
    from osil.stacking.reports.tables import compare_methods

    rows = []
    for method, wins in [("dagger", {4: 0, 5: 9, 6: 8}), ("final_state", {4: 10, 5: 1, 6: 0}),
                         ("snapshot", {4: 5, 5: 5, 6: 5}), ("bc", {4: 5, 5: 5, 6: 5})]:
        for stages, k in wins.items():
            for e in range(10):
                rows.append({"method": method, "split": "train", "stages": stages,
                             "success": e < k})
    t = compare_methods(pd.DataFrame(rows))
    full = t.loc[("full demonstration vs final state, 5+ stages", "train")]
    assert (full["a_n"], full["b_n"]) == (20, 20)  # the 4-stage episodes are left out
    assert full["a_%"] == 85.0 and full["b_%"] == 5.0 and full["ours"] == "a better"
    snap = t.loc[("full demonstration vs snapshot", "train")]
    assert snap["a_n"] == 30 and snap["ours"] == "cannot tell"  # 17/30 against 15/30
    assert ("BC vs DAGGER", "test") not in t.index  # no test episodes: no row


# ------------------------------------------------------------------------------ collection

def test_collection_labels_each_state_once_with_the_labels_of_deciding_it_afresh():
    from osil.stacking.data.dataset import Labelling, _clean_actions, collect_shard
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    shard = {"layout": "ab cd", "seed": 3, "noise_std": 0.1, "count": 2, "max_attempts": 8}
    demos = collect_shard(shard)["ab_cd"]
    env = load("ab cd", seed=0)
    policy = ScriptedPolicy.for_env(env)  # noise-free: act() is what labels a state
    for d in demos:
        obs = {k: np.asarray(v) for k, v in d.obs.items()}
        np.testing.assert_array_equal(d.extras["actions_clean"], _clean_actions(policy, obs))
    # and wrapping the policy changes no action, observation or draw of the noise
    runs = []
    for wrap in (False, True):
        rng = np.random.default_rng(11)
        env = load("ab cd", seed=rng)
        noisy = ScriptedPolicy.for_env(env, noise_std=0.1, rng=rng)
        runs.append(run_episode(env, Labelling(noisy) if wrap else noisy, rng))
    np.testing.assert_array_equal(runs[0]["actions"], runs[1]["actions"])
    np.testing.assert_array_equal(runs[0]["observations"]["block_pos"],
                                  runs[1]["observations"]["block_pos"])


def test_a_source_edited_after_import_is_refused_not_keyed(tmp_path):
    import subprocess
    import sys
    import textwrap

    # a copy of the package, imported, then one of its keyed modules edited
    import osil

    src = Path(osil.__file__).parent
    pkg = tmp_path / "osil"
    import shutil

    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    script = textwrap.dedent(f"""
        import sys, time, os
        sys.path.insert(0, {str(tmp_path)!r})
        import osil.provenance as P
        assert P.__file__.startswith({str(tmp_path)!r})
        time.sleep(0.05)
        path = os.path.join({str(pkg)!r}, "stacking", "world", "layouts.py")
        os.utime(path)  # touched after import, as an editor's save
        try:
            P.code_version("stacking_data")
        except P.SourceChangedError as e:
            print("refused:", "restart" in str(e))
        else:
            print("keyed")
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=tmp_path)
    assert out.stdout.strip() == "refused: True", out.stderr


@pytest.mark.slow
def test_the_budget_curves_are_the_same_trained_in_worker_processes(monkeypatch, tmp_path):
    """train_all with 2 workers trains on the executor's pool (not this process) and gives the
    curves and results of training here."""
    from osil import executor as EX
    from osil.config import load_config

    cfg = load_config("particle_budget", "ci")
    runs, real = {}, EX.run_jobs
    for workers in (1, 2):
        monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / f"w{workers}"))
        calls = []
        monkeypatch.setattr(EX, "run_jobs",
                            lambda *a, calls=calls, **kw: calls.append(a[2]) or real(*a, **kw))
        runs[workers] = PB.train_all(cfg, workers=workers, progress=False)
        assert calls == ([] if workers == 1 else [2])
    (r1, h1), (r2, h2) = runs[1], runs[2]
    timing = [c for c in r1.columns if "seconds" in c]
    pd.testing.assert_frame_equal(r1.drop(columns=timing), r2.drop(columns=timing))
    assert sorted(h1) == sorted(h2)
    for k in h1:
        h = [c for c in h1[k].columns if "seconds" in c or c == "time"]
        pd.testing.assert_frame_equal(h1[k].drop(columns=h), h2[k].drop(columns=h))
    EX.close_worker_pools()


@pytest.mark.parametrize("scale", ["ci", "small", "paper"])
def test_the_presets_full_demonstration_policies_never_read_stage_ends(scale):
    # the paper gives the segmentation to Snapshot alone: BC and DAGGER (the tables'
    # full-demonstration rows) must draw the same frames whatever the stored stage ends say
    from osil.stacking.learning.runs import Run

    cfg = load_config("stacking", scale)
    blocks = torch.randn(2, 60, 4, 3, generator=torch.Generator().manual_seed(0))
    demo = DemoBatch(blocks, torch.zeros(2, 60, 2))
    for method in ("bc", "dagger"):
        net = StackingPolicyNet(Run.of(cfg).net_config(method))
        seen = [net.prepare_demo(demo, torch.Generator().manual_seed(1), copies=2,
                                 stage_ends=ends).blocks
                for ends in ([[9, 59], [30, 59]], [[50, 59], [2, 59]], None)]
        assert all(torch.equal(seen[0], s) for s in seen[1:]), (scale, method)
