"""Block-stacking policy side: collation, BC, DAgger, checkpoints, batched evaluation."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
import torch

from osil import config
from osil.data.hdf5 import StoredDemo
from osil.stacking.data import splits
from osil.stacking.learning import dagger as DG
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import experiment, lockstep, training
from osil.stacking.learning.network import StackingNetConfig
from osil.stacking.learning.policy import (
    DEMO_EXTRAS,
    DEMO_OBS_KEYS,
    LearnedPolicy,
    PairSampler,
    build_net,
    collate_demos,
    collate_obs,
    loss_fn,
    make_batch_fn,
    policy_view,
)
from osil.stacking.learning.runs import Run
from osil.stacking.reports import tables, workload
from osil.train import CheckpointError, Trainer, load_checkpoint

SMALL = dict(D=16, heads=2, nbr_heads=2, hidden=(32, 32), action_head="continuous")


def fake_demo(rng, n_blocks=3, T=20, target=0) -> StoredDemo:
    """Random trajectory whose clean action points at block ``target`` (a learnable rule)."""
    rel = rng.normal(0, 0.2, (T + 1, n_blocks, 3)).astype(np.float32)
    grip = rng.normal(0, 1, (T + 1, 2)).astype(np.float32)
    clean = np.concatenate([np.clip(5 * rel[:-1, target], -1, 1), np.ones((T, 1))], 1)
    return StoredDemo(
        obs={"block_rel": rel, "gripper_state": grip},
        actions=clean.astype(np.float32),
        extras={"actions_clean": clean.astype(np.float32),
                "stage_ends": np.array([T // 2, T], np.int32)},
    )


def fake_tasks(seed=0):
    rng = np.random.default_rng(seed)
    return {"ab_c": [fake_demo(rng, 3, 20 + i) for i in range(3)],
            "a_b_cd": [fake_demo(rng, 4, 15 + i, target=1) for i in range(3)]}


def net_for(demos, seed=0, **kw):
    return build_net(StackingNetConfig(**{**SMALL, **kw}), demos, seed, 2, 4)


def test_collation_pads_steps_and_blocks():
    demos = fake_tasks()
    d, ends = collate_demos([demos["ab_c"][0], demos["a_b_cd"][2]])
    assert d.blocks.shape == (2, 21, 4, 3)
    assert d.mask.sum(1).tolist() == [21, 18] and d.block_mask.sum(1).tolist() == [3, 4]
    assert torch.equal(d.blocks[0, :, :3], torch.from_numpy(demos["ab_c"][0].obs["block_rel"]))
    assert ends.tolist() == [[10, 20], [8, 17]]


def test_sampler_mixes_block_counts_and_batch_is_reproducible():
    demos = fake_tasks()
    fn = make_batch_fn(PairSampler(demos, 4, 3))
    a, b = fn(np.random.default_rng(1)), fn(np.random.default_rng(1))
    assert a.obs.blocks.shape == (12, 4, 3) and a.target.shape == (12, 4)
    assert torch.equal(a.obs.blocks, b.obs.blocks) and a.seed == b.seed
    # both tasks are in the batch: 3-block pairs padded with a zero 4th block, 4-block pairs not
    padded = (a.obs.blocks[:, 3] == 0).all(1)  # (12,)
    assert 0 < int(padded.sum()) < 12
    # each pair's conditioning demonstration is of its own task: as many blocks as it has
    real_blocks = a.demo.block_mask.sum(1)[a.demo_index]  # (12,)
    assert torch.equal(real_blocks == 3, padded)
    # every pair is a real step of a demonstration of that task (and its target that step's)
    for i in range(12):
        task = "ab_c" if bool(padded[i]) else "a_b_cd"
        n = 3 if task == "ab_c" else 4
        hits = [(d, t) for d in demos[task] for t in range(d.num_steps)
                if np.array_equal(d.obs["block_rel"][t], a.obs.blocks[i, :n].numpy())]
        assert hits, i
        d, t = hits[0]
        np.testing.assert_array_equal(d.extras["actions_clean"][t], a.target[i].numpy())


def test_permuting_block_labels_keeps_the_learned_action():
    """Block axis stays aligned: relabelling blocks in demo and state leaves the action."""
    demos = fake_tasks()
    net = net_for(demos)
    demo = demos["a_b_cd"][0]
    perm = np.array([2, 0, 3, 1])
    pdemo = StoredDemo({k: v[:, perm] if k == "block_rel" else v for k, v in demo.obs.items()},
                       demo.actions, demo.extras)
    obs = {"block_rel": demo.obs["block_rel"][5], "gripper_state": demo.obs["gripper_state"][5]}
    pobs = {"block_rel": obs["block_rel"][perm], "gripper_state": obs["gripper_state"]}
    a = LearnedPolicy(net, [demo], copies=3, seed=4).act([obs])
    b = LearnedPolicy(net, [pdemo], copies=3, seed=4).act([pobs])
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("head", ["continuous", "discrete"])
def test_batched_act_equals_one_at_a_time(head):
    demos = fake_tasks()
    net = net_for(demos, action_head=head)
    conds = [demos["ab_c"][0], demos["a_b_cd"][1], demos["ab_c"][2]]
    pol = LearnedPolicy(net, conds, copies=4, seed=0)
    obs = [{"block_rel": d.obs["block_rel"][3], "gripper_state": d.obs["gripper_state"][3]}
           for d in conds]
    together = pol.act(obs)
    alone = np.concatenate([pol.act([o], [i]) for i, o in enumerate(obs)])
    np.testing.assert_allclose(together, alone, atol=1e-5)
    assert together.shape == (3, 4) and np.all(np.abs(together) <= 1)


@pytest.mark.parametrize("head", ["continuous", "discrete"])
def test_act_reads_only_the_frames_and_blocks_of_its_slots(head):
    """LearnedPolicy trims the padded embedding to what the acting slots use: the same actions
    as the pass over the embedding padded to every slot's length and block count."""
    rng = np.random.default_rng(5)
    conds = [fake_demo(rng, 2, 12), fake_demo(rng, 5, 40, target=3), fake_demo(rng, 3, 25)]
    net = net_for({f"t{i}": [d, d] for i, d in enumerate(conds)}, action_head=head)
    pol = LearnedPolicy(net, conds, copies=4, seed=1, act_dtype=torch.float32)  # as the net
    assert pol.num_blocks == 5 and pol._blocks.tolist() == [2, 5, 3] * 4
    obs = [{"block_rel": d.obs["block_rel"][4], "gripper_state": d.obs["gripper_state"][4]}
           for d in conds]
    for idx in ([0], [2, 0], [0, 1, 2]):
        sub = [obs[i] for i in idx]
        padded = collate_obs([o["block_rel"] for o in sub], [o["gripper_state"] for o in sub],
                             pol.num_blocks)
        full = net.act(pol.embedding, padded, torch.tensor(idx)).numpy()
        np.testing.assert_allclose(pol.act(sub, idx), np.clip(full, -1, 1), atol=1e-5)
    with pytest.raises(ValueError, match="observation 0 has 5 blocks but the demonstrations of"):
        pol.act([obs[1]], [0])


def _trainer(net, demos, path=None, seed=0):
    return Trainer(net, make_batch_fn(PairSampler(demos, 4, 8)), loss_fn, seed=seed,
                   meta={"architecture": "StackingPolicyNet"}, checkpoint_path=path,
                   iterations_per_epoch=5, checkpoint_every=1, device="cpu")


def test_tiny_bc_run_lowers_the_loss():
    demos = fake_tasks()
    torch.manual_seed(0)
    tr = _trainer(net_for(demos), demos)
    tr.fit(60, progress=False)
    h = tr.history["loss"].to_numpy()
    assert h[-3:].mean() < 0.6 * h[:2].mean(), h


def test_checkpoint_resume_continues_exactly(tmp_path):
    """Weights, optimiser state and batch generator all come back: the steps after a resume
    give the same losses and the same weights and optimiser state, bit for bit (the loss of the
    first step alone would not see the optimiser state, which only acts in the update)."""
    demos = fake_tasks()
    path = tmp_path / "ckpt.pt"
    a = _trainer(net_for(demos), demos, path)
    a.fit(10, progress=False)
    cont = [a.step() for _ in range(3)]
    b = _trainer(net_for(demos, seed=9), demos, path)  # other init: restored from checkpoint
    assert b.iteration == 10
    assert [b.step() for _ in range(3)] == cont
    for (ka, va), (kb, vb) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka
    sa, sb = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        for name in ("exp_avg", "exp_inf", "step"):
            assert torch.equal(torch.as_tensor(sa[k][name]), torch.as_tensor(sb[k][name])), name


def test_checkpoint_of_another_variant_is_refused(tmp_path, monkeypatch):
    from osil.config import load_config

    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path))
    cfg = load_config("stacking", "ci")
    demos = fake_tasks()
    tr = Trainer(net_for(demos), make_batch_fn(PairSampler(demos, 2, 2)), loss_fn, seed=0,
                 meta=Run.of(cfg).model_meta("bc", 0), checkpoint_path=tmp_path / "bc.pt",
                 iterations_per_epoch=1)
    tr.fit(1, progress=False)
    with pytest.raises(CheckpointError, match="conditioning"):
        training.load_policy(cfg, "final_state", tmp_path / "bc.pt")
    with pytest.raises(CheckpointError, match="round"):
        training.load_policy(cfg, "dagger", tmp_path / "bc.pt")


# ------------------------------------------------------------------------------ environments

def layout_demo(layout="ab c", seed=0):
    """A real scripted demonstration of ``layout`` (noise-free)."""
    from osil.stacking.data.dataset import episode_to_demo
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    env = load(layout, seed=seed)
    ep = run_episode(env, ScriptedPolicy.for_env(env))
    return episode_to_demo(ep, {}, clean=ep["actions"])


@pytest.fixture(scope="module")
def real_demos():
    return {"ab_c": [layout_demo("ab c", 0), layout_demo("ab c", 1)]}


def test_the_policy_view_of_demonstrations_trains_and_acts_the_same(real_demos):
    """Holding only what the policy reads (as ``experiment.load_data`` does) changes no batch and no
    action."""
    view = policy_view(real_demos)
    for d in view["ab_c"]:
        assert tuple(d.obs) == DEMO_OBS_KEYS and tuple(d.extras) == DEMO_EXTRAS
    assert len(real_demos["ab_c"][0].obs) > len(DEMO_OBS_KEYS)  # the full record has more
    a, b = (make_batch_fn(PairSampler(ds, 2, 4, extra=ds))(np.random.default_rng(3))
            for ds in (real_demos, view))
    for x, y in ((a.demo.blocks, b.demo.blocks), (a.demo.robot, b.demo.robot),
                 (a.demo.mask, b.demo.mask), (a.stage_ends, b.stage_ends),
                 (a.obs.blocks, b.obs.blocks), (a.obs.robot, b.obs.robot),
                 (a.demo_index, b.demo_index), (a.target, b.target)):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert a.seed == b.seed
    net = net_for(real_demos)
    obs = [{k: d.obs[k][3] for k in DEMO_OBS_KEYS} for d in real_demos["ab_c"]]
    np.testing.assert_array_equal(LearnedPolicy(net, real_demos["ab_c"], copies=2).act(obs),
                                  LearnedPolicy(net, view["ab_c"], copies=2).act(obs))


def test_harness_scripted_succeeds_and_do_nothing_times_out(real_demos):
    ok = EV.evaluate(EV.ScriptedSpec(0.0), real_demos, 2, seed=0, batch_envs=2)
    assert ok["outcome"].tolist() == ["success", "success"] and ok["success"].all()
    one = EV.evaluate(EV.ScriptedSpec(0.0), real_demos, 2, seed=0, batch_envs=1)
    assert one["steps"].tolist() == ok["steps"].tolist()  # lockstep = one at a time
    idle = EV.evaluate(EV.ZeroSpec(), real_demos, 1, seed=0)
    assert idle["outcome"].tolist() == ["recoverable failure"]
    assert idle["steps"].tolist() == [120] and not idle["success"].any()
    t = EV.success_table(ok)
    assert t.loc[("train", 1), "episodes"] == 2 and t.loc[("train", 1), "success"] == 1.0


@pytest.mark.slow
def test_workers_deal_episodes_round_robin_and_keep_their_order(real_demos):
    demos = {**real_demos, "abc": [layout_demo("abc", 0)]}
    eps = EV.make_episodes(demos, 3, seed=0)  # sorted by task: 3 x ab_c, then 3 x abc
    one, _ = EV.run_episodes(EV.ScriptedSpec(0.1), eps, workers=1, batch_envs=2)
    two, stats = EV.run_episodes(EV.ScriptedSpec(0.1), eps, workers=2, batch_envs=2)
    key = ["task", "episode", "seed", "outcome", "steps"]
    assert [[r[k] for k in key] for r in two] == [[r[k] for k in key] for r in one]
    assert [r["task"] for r in two] == ["ab_c"] * 3 + ["abc"] * 3 and stats["episodes"] == 6


def test_stagewise_starts_at_a_stage_and_runs_one(real_demos):
    demos = {"abc": [layout_demo("abc", 0)]}
    df = EV.evaluate_stagewise(EV.ScriptedSpec(0.0), demos, 1, seed=0)
    assert df["stage"].tolist() == [1, 2] and df["start_stage"].tolist() == [0, 1]
    assert df["success"].all() and (df["steps"] <= 120).all()


def test_dagger_aggregates_labelled_states(real_demos):
    from osil.stacking.world.demonstrator import LABEL_PARAMS, ScriptedPolicy
    from osil.stacking.world.task import load

    net = net_for(real_demos)
    new, rows = DG.collect_rollouts(net, real_demos, 1, seed=3, copies=2, batch_envs=1)
    (roll,) = new["ab_c"]
    T = roll.num_steps  # distinct states only
    assert 0 < T <= rows[0]["steps"] == roll.attrs["steps_visited"]
    assert roll.obs["block_rel"].shape[0] == T + 1 and len(roll.extras["actions_clean"]) == T
    # one label rule: DAgger labels with the collection demonstrator's own parameters
    labeller = ScriptedPolicy.for_env(load("ab c", seed=0))
    assert labeller.params is LABEL_PARAMS
    for t in (0, T // 2, T - 1):
        obs = {k: v[t] for k, v in roll.obs.items()}
        np.testing.assert_allclose(roll.extras["actions_clean"][t], labeller.act(obs))
    agg = DG.aggregate({}, new, new)
    assert DG.num_pairs(agg) == 2 * T
    sampler = PairSampler(real_demos, 16, 1, extra=agg)
    rng = np.random.default_rng(0)
    seen = [sampler.sample(rng) for _ in range(5)]
    rollout_obs = {roll.obs["block_rel"][t].tobytes() for t in range(T)}
    hits = sum(o.tobytes() in rollout_obs for b in seen for o in b.obs["block_rel"])
    assert hits > 0  # pairs are drawn from the aggregated rollouts too


@pytest.mark.slow
def test_the_funnel_options_stack_and_make_the_motion_label_continuous():
    from osil.stacking.world.demonstrator import DemoParams, ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    funnel = DemoParams(funnel_slope=2.0, align_tol=0.012, grasp_tol_xy=0.01, place_tol=0.008,
                        track_goal=True)  # the variant the methods page measures
    for seed in range(3):  # as a policy (with collection noise) it still stacks
        env = load("ab c", seed=seed)
        pol = ScriptedPolicy.for_env(env, params=funnel, noise_std=0.1,
                                     rng=np.random.default_rng(seed))
        assert run_episode(env, pol, np.random.default_rng(seed))["success"]
    env = load("ab c", seed=0)
    obs0 = {k: np.asarray(v) for k, v in env.reset().observation.items()}
    demo, lab = ScriptedPolicy.for_env(env), ScriptedPolicy.for_env(env, params=funnel)
    src = obs0["block_pos"][0]

    def at(dy, dz=0.008):  # gripper dy beside a's grasp point, fingers open
        obs = dict(obs0)
        obs["gripper_pos"] = src + np.array([0.0, dy, dz])
        obs["block_rel"] = obs["block_pos"] - obs["gripper_pos"]
        return obs

    # 1.5 cm beside, low: the demonstrator rises to the travel height; the funnel slides back
    # while staying low (its cone allows 6 mm above the grasp point there)
    assert demo.phase(at(0.015)) == "rise" and demo.act(at(0.015))[2] > 0.5
    a = lab.act(at(0.015))
    assert lab.phase(at(0.015)) == "descend_grasp" and a[1] < -0.1 and abs(a[2]) < 0.2 and a[3] > 0
    # across the closing boundary (1 cm) only the grip label flips; the motion keeps converging
    inside, outside = lab.act(at(0.0095)), lab.act(at(0.0105))
    assert lab.phase(at(0.0095)) == "close" and inside[3] < 0 < outside[3]
    assert np.abs(inside[:3] - outside[:3]).max() < 0.05 and inside[1] < -0.1


def test_rollouts_keep_each_distinct_state_once():
    rng = np.random.default_rng(0)
    moving = np.cumsum(rng.normal(0, 0.01, (6, 2, 3)), axis=0)  # (6, N=2, 3) 1 cm steps
    rel = np.concatenate([moving, np.repeat(moving[-1:], 5, 0) + 1e-4])  # then 5 stalled steps
    grip = np.tile([0.085, 1.0], (len(rel), 1))
    grip[-1, 1] = -1.0  # the grip command flips on the very last step: a new state
    obs = {"block_rel": np.concatenate([rel, rel[-1:]]), "gripper_state":
           np.concatenate([grip, grip[-1:]])}  # T + 1 frames
    T = len(rel)
    keep = DG.distinct_steps(obs, T)
    assert keep.tolist() == [0, 1, 2, 3, 4, 5, T - 1]
    labels = rng.uniform(-1, 1, (T, 4))
    row = {"trajectory": {"observations": obs, "actions": labels * 0.5, "labels": labels},
           "layout": "ab c", "outcome": "recoverable failure", "success": False, "seed": 1,
           "steps": T}
    d = DG.rollout_to_demo(row)
    assert d.num_steps == len(keep) and d.attrs["steps_visited"] == T
    np.testing.assert_allclose(d.extras["actions_clean"], labels[keep], rtol=1e-6)
    np.testing.assert_allclose(d.obs["block_rel"][:-1], obs["block_rel"][keep], rtol=1e-6)
    np.testing.assert_allclose(d.obs["block_rel"][-1], obs["block_rel"][T], rtol=1e-6)


def test_config_preprocessing_and_loss_options_reach_the_network():
    import dataclasses

    from osil.config import load_config

    cfg = dataclasses.replace(load_config("stacking", "ci"), pos_scale=5.0,
                              robot_scale=(10.0, 1.0), grip_loss="logistic",
                              grip_switch_weight=3.0, attention_init_scale=2.0)
    nc = Run.of(cfg).net_config("dagger")
    assert (nc.pos_scale, nc.robot_scale, nc.grip_loss) == (5.0, (10.0, 1.0), "logistic")
    assert (nc.grip_switch_weight, nc.attention_init_scale) == (3.0, 2.0)


def test_loss_fn_weights_grip_switching_samples():
    """loss_fn hands the observations' last grip command to the loss (grip_switch_weight)."""
    demos = fake_tasks()
    for d in (d for ds in demos.values() for d in ds):
        d.obs["gripper_state"][:, 1] = np.where(np.arange(len(d.obs["gripper_state"])) % 2, 1, -1)
    batch = make_batch_fn(PairSampler(demos, 4, 8))(np.random.default_rng(0))
    plain = net_for(demos)
    weighted = net_for(demos, grip_switch_weight=4.0)
    weighted.load_state_dict(plain.state_dict())
    a, b = loss_fn(plain, batch).item(), loss_fn(weighted, batch).item()
    assert a != pytest.approx(b, rel=1e-4)


# ------------------------------------------------------------------------------ experiment

def test_training_groups_keep_a_shared_pretraining_together():
    from osil.config import load_config

    methods = ["bc", "dagger", "snapshot", "final_state", "bc_continuous", "dagger_continuous",
               "snapshot_bc", "final_state_bc"]
    cfg = load_config("stacking", "small", methods=methods)
    for n in (1, 2, 3, 10):
        groups = experiment.training_groups(cfg, methods, n)
        assert sorted(m for g in groups for m in g) == sorted(methods)  # each exactly once
        assert len(groups) == min(n, 4)  # 4 runs for 8 methods: a DAgger run's BC shares it
        for bc, dagger in [("bc", "dagger"), ("snapshot_bc", "snapshot"),
                           ("final_state_bc", "final_state"),
                           ("bc_continuous", "dagger_continuous")]:
            (g,) = [g for g in groups if bc in g]
            assert dagger in g and g.index(bc) < g.index(dagger)
    # the heads differ, so bc_continuous is its own run with its own files
    assert Run.of(cfg).net_config("bc_continuous").action_head == "continuous"
    assert Run.of(cfg).net_config("bc").action_head == cfg.action_head == "discrete"
    paths = {m: Run.of(cfg).checkpoint_path(m, 0) for m in [*methods, "bc_discrete"]}
    assert paths["bc"] == paths["dagger"] and paths["snapshot_bc"] == paths["snapshot"]
    assert paths["bc_continuous"] == paths["dagger_continuous"] != paths["bc"]
    assert paths["bc_discrete"] == paths["bc"]  # the default head's pinned name: the same run
    assert len(set(paths.values())) == 4
    with pytest.raises(ValueError, match="unknown method"):
        experiment.run(cfg, methods=["bc", "dagr"])


def test_max_stages_keeps_only_the_short_tasks(monkeypatch):
    import dataclasses

    from osil.config import load_config
    from osil.stacking.data.dataset import layouts_for, task_name

    cfg = load_config("stacking", "ci")
    lays = layouts_for(load_config("stacking_data", cfg.data_scale))
    stages = {task_name(lay): len(lay.stages) for split in lays.values() for lay in split}
    assert set(stages.values()) == {1, 2}
    fake = lambda dcfg, split, progress=True, **keys: dict.fromkeys(stages, [])  # noqa: E731
    monkeypatch.setattr(splits, "load_dataset", fake)
    assert set(experiment.load_data(cfg).heldout) == set(stages)
    short = experiment.load_data(dataclasses.replace(cfg, max_stages=1))
    assert set(short.heldout) == set(short.train) == {t for t, s in stages.items() if s == 1}
    assert set(short.split_of.values()) == {"train"}  # the ci test tasks all have 2 stages
    with pytest.raises(ValueError, match="max_stages must be >= 1"):
        dataclasses.replace(cfg, max_stages=0)


@pytest.mark.slow
def test_training_in_two_processes_gives_the_same_numbers(tmp_path, monkeypatch):
    """Same seed, same numbers, whether the methods train in this process or in two (where the
    parent evaluates the BC pre-training and the earlier DAgger rounds while they train)."""
    import dataclasses
    import shutil

    import pandas as pd

    from osil.config import load_config

    cfg = dataclasses.replace(load_config("stacking", "ci"), eval_workers=1, dagger_rounds=2,
                              eval_dagger_rounds=True, round_eval_episodes_per_task=1)
    groups = experiment.training_groups(cfg, list(cfg.methods), 2)
    assert sorted(experiment._parent_jobs(cfg, groups)) == [
        ("bc", 0), ("dagger", 1), ("final_state", 1), ("snapshot", 1)]
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache"))
    results = {}
    for n in (1, 2):
        for d in (tmp_path / "cache" / "stacking" / "policies").glob("*"):
            shutil.rmtree(d)  # keep the collected data, retrain every policy
        results[n] = experiment.run(dataclasses.replace(cfg, train_workers=n), progress=False)
    cols = ["method", "task", "episode", "split", "stages", "outcome", "success", "steps"]
    ev = {n: r.evaluations[cols].sort_values(cols[:3]).reset_index(drop=True)
          for n, r in results.items()}
    pd.testing.assert_frame_equal(ev[1], ev[2])
    rounds = {n: r.rounds[[*cols, "round"]].sort_values(["round", *cols[:3]])
              .reset_index(drop=True) for n, r in results.items()}
    assert set(rounds[1]["round"]) == {0, 1, 2}
    pd.testing.assert_frame_equal(rounds[1], rounds[2])
    for m in cfg.methods:
        np.testing.assert_allclose(results[1].trained[m].history["loss"],
                                   results[2].trained[m].history["loss"], rtol=1e-6)
    _check_workload(cfg, results[1])
    data = experiment.load_data(cfg, progress=False)  # holds only what the policies read
    for part in (data.train, data.heldout):
        d = next(iter(part.values()))[0]
        assert tuple(d.obs) == DEMO_OBS_KEYS and tuple(d.extras) == DEMO_EXTRAS


def _check_workload(cfg, res):
    """``workload.workload`` counts what ``experiment.run`` did: episodes per evaluation (their
    steps within the bound), iterations, rollouts (their steps within the bound) and stage-wise
    episodes per training run, which methods get earlier-round evaluations and how many
    episodes."""
    w = workload.workload(cfg).set_index(["phase", "item", "unit"])
    ev = res.evaluations
    # every episode ran under the config's time limit (evaluations and DAgger rollouts)
    sps = cfg.eval_steps_per_stage
    rollouts = pd.concat([d for tr in res.trained.values() for d in tr.dagger_rows])
    for rows in (ev, rollouts):
        assert (rows["steps_per_stage"] == sps).all()
        assert (rows["steps"] <= sps * (rows["stages"] - rows["start_stage"])).all()
    for m, g in ev.groupby("method"):
        assert len(g) == w.loc[("evaluation", m, "episodes"), "count"], m
        assert g["steps"].sum() <= w.loc[("evaluation", m, "episodes"), "max_steps"], m
    assert set(ev["method"]) == set(w.loc["evaluation"].index.get_level_values("item"))
    for m, tr in res.trained.items():
        stem = Run.of(cfg).stem(m)
        if Run.of(cfg).rounds_of(m) < max(Run.of(cfg).rounds_of(o) for o in res.trained
                                     if Run.of(cfg).stem(o) == stem):
            continue  # the BC method of a shared run: its history stops at round 0
        h = tr.history
        assert h["iteration"].max() == w.loc[("training", stem, "iterations"), "count"], m
        assert sum(len(d) for d in tr.dagger_rows) == w.loc[
            ("dagger rollouts", stem, "episodes"), "count"], m
        if tr.dagger_rows:
            assert sum(int(d["steps"].sum()) for d in tr.dagger_rows) <= w.loc[
                ("dagger rollouts", stem, "episodes"), "max_steps"], m
        cols = [c for c in h.columns if c.startswith("stage") and c.endswith("_episodes")]
        assert h[cols].fillna(0).to_numpy().sum() == w.loc[
            ("stage-wise", stem, "one-stage episodes"), "count"], m
        probe = [c for c in h.columns if re.fullmatch(r"probe_(train|test)\d+_episodes", c)]
        if stem == Run.of(cfg).stem("dagger") and cfg.probe_every_epochs:
            assert probe and h[probe].fillna(0).to_numpy().sum() == w.loc[
                ("learning curve", stem, "episodes"), "count"], m
        else:
            assert not probe and ("learning curve", stem, "episodes") not in w.index, m
    later = {m for m in res.trained if cfg.eval_dagger_rounds and Run.of(cfg).rounds_of(m) > 1}
    assert set(w.loc["earlier rounds"].index.get_level_values("item")
               if "earlier rounds" in w.index else []) == later
    if res.rounds is not None and len(res.rounds):
        for m, g in res.rounds.groupby("method"):
            last = Run.of(cfg).rounds_of(m)
            between = g[(g["round"] > 0) & (g["round"] < last)]
            n = w.loc[("earlier rounds", m, "episodes"), "count"] if last > 1 else 0
            assert len(between) == n, m


def test_tables_beside_the_paper_carry_intervals_and_counts():
    from osil.stats import Rate

    rng = np.random.default_rng(0)
    rows = [{"split": split, "stages": s, "method": m, "success": bool(rng.random() < 0.6)}
            for split in ("train", "test") for s in (1, 2) for m in ("bc", "final_state")
            for _ in range(7 + 3 * s)]
    evals = pd.DataFrame(rows)
    t = tables.beside_paper(evals, "train")
    assert list(t.index) == [1, 2]
    for m in ("bc", "final_state"):
        for s in (1, 2):
            g = evals[(evals.split == "train") & (evals.stages == s) & (evals.method == m)]
            r = Rate(int(g.success.sum()), len(g))
            lo, hi = r.interval
            assert t.loc[s, f"{m} n"] == len(g)
            np.testing.assert_allclose(
                t.loc[s, [f"{m} ours", f"{m} lo", f"{m} hi"]].to_numpy(float),
                [100 * r.rate, 100 * lo, 100 * hi])
    assert "bc paper" in t.columns  # the paper's column beside ours


def test_the_readers_tables_hold_one_cell_per_method_and_stage_count():
    """Tables 3-4 as written to figures/: the paper's names, one 'rate [lo, hi] (n=...)' cell
    per method and stage count beside the paper's number, '-' where the paper has none."""
    from osil.plotting import rate_cell
    from osil.stacking.reports.tables import paper_table

    rng = np.random.default_rng(1)
    rows = [{"split": "test", "stages": s, "method": m, "success": bool(rng.random() < 0.5)}
            for s in (2, 3) for m in ("dagger", "bc_continuous") for _ in range(5 + s)]
    evals = pd.DataFrame(rows)
    t = paper_table(evals, "test")
    assert list(t.columns) == [("DAGGER", "ours"), ("DAGGER", "paper"),
                               ("BC (l2 head)", "ours"), ("BC (l2 head)", "paper")]
    g = evals[(evals.stages == 2) & (evals.method == "dagger")]
    assert t.loc[2, ("DAGGER", "ours")] == rate_cell(int(g.success.sum()), len(g))
    assert t.loc[2, ("DAGGER", "paper")] == "94.9%"  # Table 4, two stages
    assert t.loc[3, ("DAGGER", "paper")] == "-"  # the paper's test tasks skip three stages
    assert (t[("BC (l2 head)", "paper")] == "-").all()  # not one of the paper's policies
    with pytest.raises(ValueError, match="no evaluation episodes of split 'train'"):
        paper_table(evals, "train")


@pytest.mark.parametrize("conditioning", ["final_state", "snapshot", "full"])
def test_only_the_full_demonstration_reads_the_temporal_dropout_rate(conditioning):
    # Final state and Snapshot train to the same weights whatever dropout_p says (so their
    # checkpoints stay valid when only the full-demonstration dropout rate changes); full does not.
    demos = fake_tasks()
    for a, b in [({"dropout_p": 0.95}, {"dropout_p": 0.5}),
                 ({"dropout_p": 0.5}, {"dropout_p": 0.5, "max_frames_per_stage": 1})]:
        states = []
        for kw in (a, b):
            tr = _trainer(net_for(demos, conditioning=conditioning, **kw), demos)
            tr.fit(5, progress=False)
            states.append(tr.model.state_dict())
        same = all(torch.equal(states[0][k], states[1][k]) for k in states[0])
        assert same == (conditioning != "full"), (a, b)


def test_a_changed_labeller_or_beta_renames_the_dagger_rounds_but_keeps_the_bc_pretraining(
        monkeypatch, tmp_path):
    import dataclasses

    from osil.config import load_config
    from osil.stacking.world import demonstrator

    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path))
    cfg = load_config("stacking", "ci")
    before = [Run.of(cfg).checkpoint_path("dagger", r) for r in (0, 1)]
    assert "_lab" not in before[0].name and f"_lab{Run.of(cfg).labeller_tag()}" in before[1].name
    other_beta = [Run.of(dataclasses.replace(cfg, dagger_beta=0.0)).checkpoint_path("dagger", r)
                  for r in (0, 1)]
    assert other_beta[0] == before[0] and other_beta[1] != before[1]
    monkeypatch.setattr(demonstrator, "LABEL_PARAMS",
                        dataclasses.replace(demonstrator.LABEL_PARAMS, align_tol=0.02))
    after = [Run.of(cfg).checkpoint_path("dagger", r) for r in (0, 1)]
    assert after[0] == before[0] and after[1] != before[1]


def test_dagger_mixture_executes_the_labeller_with_probability_beta(real_demos):
    net = net_for(real_demos)
    new, rows = DG.collect_rollouts(net, real_demos, 1, seed=3, copies=2, batch_envs=1,
                                    expert_beta=1.0)
    (roll,) = new["ab_c"]  # beta = 1: the labeller drives, and it stacks
    np.testing.assert_allclose(roll.actions, roll.extras["actions_clean"], atol=1e-6)
    assert rows[0]["success"]
    new, _ = DG.collect_rollouts(net, real_demos, 1, seed=3, copies=2, batch_envs=1,
                                 expert_beta=0.5)
    (mixed,) = new["ab_c"]
    same = np.isclose(mixed.actions, mixed.extras["actions_clean"], atol=1e-6).all(1)
    assert 0.2 < same.mean() < 0.9  # about half the steps are the labeller's


def test_with_a_weight_average_the_policy_that_acts_is_the_average(tmp_path, monkeypatch):
    """ema_decay > 0: the returned policy, the DAgger rollouts and load_policy use the averaged
    weights, the checkpoint keeps both; the decay is part of the run's key."""
    import dataclasses

    from osil.config import load_config
    from osil.stacking.learning import dagger as DG

    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache"))
    cfg = dataclasses.replace(load_config("stacking", "ci"), eval_workers=1, ema_decay=0.9,
                              stagewise_every_epochs=0)
    assert Run.of(cfg).folder() != Run.of(dataclasses.replace(cfg, ema_decay=0.0)).folder()
    rolled = []
    real = DG.collect_rollouts
    monkeypatch.setattr(DG, "collect_rollouts",
                        lambda net, *a, **k: rolled.append(net) or real(net, *a, **k))
    res = training.train_method(cfg, "final_state", progress=False)
    payload = load_checkpoint(Run.of(cfg).checkpoint_path("final_state", 1))
    for k, v in res.net.state_dict().items():
        torch.testing.assert_close(v, payload["ema"][k], rtol=0, atol=0)
    assert any(not torch.equal(payload["ema"][k], payload["model"][k]) for k in payload["ema"])
    r0 = load_checkpoint(Run.of(cfg).checkpoint_path("final_state", 0))
    for k, v in rolled[0].state_dict().items():  # round 1 rolled out round 0's average
        torch.testing.assert_close(v, r0["ema"][k], rtol=0, atol=0)
    loaded = training.load_policy(cfg, "final_state")
    for k, v in loaded.state_dict().items():
        torch.testing.assert_close(v, payload["ema"][k], rtol=0, atol=0)


def test_success_by_round_takes_round_0_from_the_bc_partner_and_evaluates_the_rounds_between(
        tmp_path, monkeypatch):
    import dataclasses

    from osil.config import load_config

    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache"))
    assert experiment.bc_partner("dagger") == "bc"
    assert experiment.bc_partner("dagger_discrete") == "bc_discrete"
    assert experiment.bc_partner("dagger_continuous") == "bc_continuous"
    assert experiment.bc_partner("snapshot") == "snapshot_bc"
    cfg = dataclasses.replace(load_config("stacking", "ci"), eval_workers=1, train_workers=1,
                              dagger_rounds=2, stagewise_every_epochs=1, bc_iterations=25,
                              round_eval_episodes_per_task=1, eval_dagger_rounds=True,
                              methods=("final_state_bc", "final_state"))  # 25: a short epoch
    res = experiment.run(cfg, progress=False)
    r = res.rounds
    assert sorted(r["round"].unique()) == [0, 1, 2] and set(r["method"]) == {"final_state"}
    # without the earlier rounds' evaluations: round 0 (the BC partner) and the last round only
    off = experiment.by_round(dataclasses.replace(cfg, eval_dagger_rounds=False), res.evaluations,
                     experiment.load_data(cfg, progress=False), progress=False)
    assert sorted(off["round"].unique()) == [0, 2]
    cols = ["task", "episode", "outcome", "success", "steps", "stages_completed"]
    ev = res.evaluations
    pd.testing.assert_frame_equal(
        r[r["round"] == 0][cols].reset_index(drop=True),
        ev[ev["method"] == "final_state_bc"][cols].reset_index(drop=True))
    pd.testing.assert_frame_equal(
        r[r["round"] == 2][cols].reset_index(drop=True),
        ev[ev["method"] == "final_state"][cols].reset_index(drop=True))
    # round 1 evaluated afresh (not read back from the cache that by_round filled)
    run = Run.of(cfg)
    one = training.load_policy(cfg, "final_state", run.checkpoint_path("final_state", 1), round_=1)
    data = experiment.load_data(cfg, progress=False)
    spec = EV.NetSpec.from_net(one, cfg.ensemble,
                               config.seed_for(cfg.seed, "final_state", "ensemble"))
    assert run.evaluation_path("final_state", spec, 1).exists()  # of round 1's own weights
    again = EV.evaluate(spec, data.heldout, 1, config.seed_for(cfg.seed, "evaluation"),
                        data.split_of, batch_envs=3, steps_per_stage=cfg.eval_steps_per_stage)
    pd.testing.assert_frame_equal(r[r["round"] == 1][cols].reset_index(drop=True),
                                  again[cols].reset_index(drop=True))
    # the rounds between get round_eval_episodes_per_task episodes per task, the last round
    # eval_episodes_per_task
    per_task = r.groupby(["round", "task"]).size()
    assert (per_task[1] == 1).all()
    final = experiment.eval_episodes(cfg, data)  # eval_episodes_per_task, raised to fill each cell
    assert per_task[2].to_dict() == final and max(final.values()) > cfg.eval_episodes_per_task
    cells = r[r["round"] == 2].groupby(["split", "stages"]).size()
    assert (cells >= cfg.eval_min_episodes_per_cell).all()
    _check_workload(cfg, res)


def test_head_comparison_labels_each_policy_by_its_head_and_keeps_one_policy_once():
    import dataclasses

    from osil.config import load_config

    rng = np.random.default_rng(0)
    rows = []
    for m in ["bc", "bc_discrete", "dagger", "bc_continuous", "dagger_continuous", "snapshot"]:
        for i in range(6):
            rows.append({"method": m, "split": "train", "stages": 1, "task": "ab", "episode": i,
                         "success": bool(rng.integers(2)), "outcome": "success"})
    evals = pd.DataFrame(rows)
    evals["outcome"] = np.where(evals["success"], "success", "recoverable failure")
    cfg = load_config("stacking", "small")  # action_head = discrete: bc == bc_discrete
    t = tables.head_comparison(cfg, evals).reset_index()
    assert sorted(zip(t["algorithm"], t["head"])) == [("BC", "CE"), ("BC", "l2"),
                                                       ("DAGGER", "CE"), ("DAGGER", "l2")]
    got = t.set_index(["algorithm", "head"])["success"]
    for (algo, head), m in {("BC", "l2"): "bc_continuous", ("DAGGER", "CE"): "dagger",
                            ("DAGGER", "l2"): "dagger_continuous", ("BC", "CE"): "bc"}.items():
        assert got[(algo, head)] == pytest.approx(evals[evals["method"] == m]["success"].mean())
    assert (t["episodes"] == 6).all()
    # with the l2 default, bc is the l2 policy and bc_continuous the same one again
    l2 = dataclasses.replace(cfg, action_head="continuous")
    t2 = tables.head_comparison(
        l2, evals[evals["method"].isin(["bc", "bc_continuous"])]).reset_index()
    assert list(zip(t2["algorithm"], t2["head"])) == [("BC", "l2")]


def test_resolve_methods_keeps_the_head_comparison_whichever_head_is_the_default():
    import dataclasses

    from osil.config import load_config

    cfg = load_config("stacking", "small", methods=[
        "bc", "dagger", "snapshot", "final_state", "bc_continuous", "dagger_continuous"])
    assert cfg.action_head == "discrete"
    assert experiment.resolve_methods(cfg, cfg.methods) == list(cfg.methods)  # nothing to swap
    l2 = dataclasses.replace(cfg, action_head="continuous")
    got = experiment.resolve_methods(l2, cfg.methods)
    # bc / dagger are the l2 policies now: the comparison takes the CE ones
    assert "bc_continuous" not in got and "dagger_continuous" not in got
    assert "bc_discrete" in got and "dagger_discrete" in got
    assert len(got) == len(cfg.methods)
    paths = {Run.of(l2).checkpoint_path(m, Run.of(l2).rounds_of(m)) for m in got}
    assert len(paths) == len(got)  # every listed method is a policy of its own
    # a pinned method without its partner is kept; duplicates go; unknown names are refused
    assert experiment.resolve_methods(l2, ["bc_continuous", "dagger", "dagger"]) == [
        "bc_continuous", "dagger"]
    with pytest.raises(ValueError, match="unknown method"):
        experiment.resolve_methods(cfg, ["bc", "daggre"])


def test_an_environment_serves_every_layout_of_its_block_count_with_the_same_episodes(
        monkeypatch):
    """Lockstep slots reuse a finished environment for the next episode with as many blocks
    (StackingTask.set_layout): every episode comes out as in a fresh environment."""
    from osil.stacking.world.task import load

    demos = {"ab_c": [layout_demo("ab c", 0)], "a_bc": [layout_demo("a bc", 0)],
             "abc": [layout_demo("abc", 0)], "ab": [layout_demo("ab", 0)]}
    eps = EV.make_episodes(demos, 2, seed=3)  # a_bc x2, ab x2, ab_c x2, abc x2
    built = []
    real_new_env = lockstep._new_env
    monkeypatch.setattr(lockstep, "_new_env",
                        lambda lay, *a: built.append(lay) or real_new_env(lay, *a))
    pooled, _ = EV.run_episodes(EV.ScriptedSpec(0.1), eps, batch_envs=2)
    assert sorted(built) == ["a bc", "a bc", "ab", "ab"]  # ab c and abc reused a bc's two
    monkeypatch.setattr(lockstep, "_new_env", real_new_env)
    fresh = [EV.run_episodes(EV.ScriptedSpec(0.1), [ep], batch_envs=1)[0][0] for ep in eps]
    key = ["task", "episode", "outcome", "success", "steps", "stages_completed", "stage_ends"]
    assert [[r[k] for k in key] for r in pooled] == [[r[k] for k in key] for r in fresh]
    assert [r["stages_completed"] for r in pooled] == [1, 1, 1, 1, 1, 1, 2, 2]
    env = load("ab c", seed=0)
    env.task.set_start_stage(1)
    env.task.set_layout("abc")
    assert env.task.start_stage == 0 and env.task.time_limit_steps == 2 * env.task.steps_per_stage
    assert env.task.layout.num_stages == 2
    with pytest.raises(ValueError, match="has 2 blocks but this environment was built for 3"):
        env.task.set_layout("ab")
