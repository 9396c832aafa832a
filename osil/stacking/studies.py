"""Studies of trained block-stacking policies beyond the main evaluation (appendix B.2-B.4,
Figures 4 and 8-11): what notebook 04 draws.

* **Ensembles** (Table 5, appendix Figure 5): :func:`ensemble_sweep` evaluates one policy with
  K = 1, 2, 5, 10, 20 downsampled copies of each conditioning demonstration on the *same*
  episodes (initial states and demonstrations), so that :func:`ensemble_pairs` compares sizes
  episode by episode. The episodes are the first ones of the main evaluation's
  (``experiment.eval_episodes``), so the size the main evaluation used is read from its cached
  rows, not run again.
* **Relabellings** (Table 6, appendix Figure 4): :func:`relabelled_demos` collects
  demonstrations of the 24 relabellings of ``abcd`` (the training split holds ``abcd`` alone
  of its class) and :func:`evaluate_relabellings` runs the policy on each, conditioned on a
  demonstration of that relabelling; :func:`osil.significance.homogeneity_test` asks whether
  the 24 rates are equal.
* **One episode watched** (Figures 4, 8-11): :func:`watch_episode` runs one episode of the
  main evaluation exactly as :func:`osil.stacking.evaluation.run_lockstep` does (the same
  states, actions, outcome and stage boundaries as a recorded run; tested; the main
  evaluation's rows, not recorded, carry no stage boundaries), keeping the attention weights of
  every step, the
  demonstration frames each ensemble copy embedded, and, with ``render=True``, a frame per
  step; :func:`replay_demonstration` re-runs the collection of a stored demonstration to
  render it (checked against the stored one).

Everything cached here is keyed by what made it, as in :mod:`osil.stacking.experiment`: the run
directory (data and learning code), the weights' digest, the ensemble, the episodes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from osil.config import StackingConfig, config_hash, load_config, seed_for
from osil.data.hdf5 import Demo as StoredDemo
from osil.io import cache_dir, load_pickle
from osil.provenance import state_digest
from osil.significance import paired_difference
from osil.stacking import evaluation as EV
from osil.stacking import experiment as X
from osil.stacking import network as N
from osil.stacking import policy as P
from osil.stacking.dataset import FAMILY, data_key, layout_of, task_name
from osil.stacking.layouts import Layout

# The ensemble sizes of Table 5 and appendix Figure 5.
ENSEMBLE_SIZES = (1, 2, 5, 10, 20)
# The task whose relabellings Table 6 evaluates (a 4-block tower, 3 stages; always a training
# task, ``layouts.FORCED_TRAIN``).
RELABEL_LAYOUT = "abcd"
# What identifies one episode across evaluations of the same episode list.
EPISODE_KEY = ("task", "episode", "start_stage")


# ------------------------------------------------------------------------------ data

def load_heldout(cfg: StackingConfig, progress: bool = True, first: bool | None = None
                 ) -> X.StackingData:
    """``cfg``'s data with only the held-out demonstrations (what conditioning and evaluation
    read; ``train`` is empty).

    Where the held-out file is cached (notebook 01 ran), it is read whole. Otherwise (``first``
    None) or with ``first=True`` nothing is collected yet: each task's demonstrations are a
    :class:`HeldoutDemos`, which collects the first slots a study reads when it first reads
    them, exactly as the held-out file has them (tested). :func:`prefetch_heldout` collects
    what a study will read in one parallel pass first: a fresh clone with shipped policies
    then collects the slots notebook 04 reads (about a fifth of the held-out split) instead of
    the whole split. ``first=False``: collect (or read) the whole file."""
    from osil.stacking.dataset import dataset_path, load_dataset

    dcfg = load_config("stacking_data", cfg.data_scale)
    split_of = X._split_of(cfg)
    if first is None:
        first = not dataset_path(dcfg, "heldout").exists()
    if first:
        total = _heldout_counts(dcfg)
        held = {t: HeldoutDemos(dcfg, t, total[t]) for t in split_of}
    else:
        held = load_dataset(dcfg, "heldout", progress, obs_keys=P.DEMO_OBS_KEYS,
                            extras=P.DEMO_EXTRAS)
    return X.StackingData({}, {t: d for t, d in held.items() if t in split_of}, split_of, dcfg,
                          X.data_identity(cfg))


def _heldout_counts(dcfg) -> dict[str, int]:
    from osil.stacking.dataset import _shards

    out: dict[str, int] = {}
    for shard in _shards(dcfg, "heldout"):
        t = task_name(shard["layout"])
        out[t] = out.get(t, 0) + shard["count"]
    return out


def _first_path(dcfg, first: Mapping[str, int]):
    key = {"data": data_key(dcfg), "heldout_first": {t: int(n) for t, n in sorted(first.items())}}
    return (cache_dir() / FAMILY / config_hash(data_key(dcfg)) / "heldout_first"
            / f"{config_hash(key)}.h5"), config_hash(key)


def collect_heldout_first(dcfg, first: Mapping[str, int], progress: bool = True
                          ) -> dict[str, list[StoredDemo]]:
    """The first ``first[task]`` held-out demonstrations of each task, collected (resumably, in
    the data config's workers) into a file of their own and read back as the held-out file's
    are: the same shards with fewer successes asked for, so the same random streams give the
    same demonstrations (each attempt bound kept at the whole shard's)."""
    from osil.config import config_dict
    from osil.data.collect import collect_sharded
    from osil.data.hdf5 import DemoFile
    from osil.stacking.dataset import _collect_shard, _shards

    total = _heldout_counts(dcfg)
    bad = {t: n for t, n in first.items() if t not in total or not 1 <= int(n) <= total[t]}
    if bad:
        raise ValueError(f"held-out slots asked for that the data config has not: {bad} (each "
                         f"task has {dcfg.test_demos_per_task}; tasks: {sorted(total)[:6]} ...)")
    shards, start_of = [], {}
    for shard in _shards(dcfg, "heldout"):
        t = task_name(shard["layout"])
        start = start_of.get(t, 0)
        start_of[t] = start + shard["count"]
        want = int(first.get(t, 0)) - start
        if want > 0:  # the shard's seed and attempt bound, fewer successes
            shards.append({**shard, "count": min(want, shard["count"])})
    # longest layouts first, so that no long shard starts last (a task's shards keep their order)
    shards.sort(key=lambda sh: -Layout.parse(sh["layout"]).num_stages)
    path, key = _first_path(dcfg, first)
    lays = {task_name(sh["layout"]): Layout.parse(sh["layout"]) for sh in shards}
    collect_sharded(
        path, shards, _collect_shard, family=FAMILY, env_kwargs={"options": {}},
        config={**config_dict(dcfg), "split": "heldout (first slots)"}, config_hash=key,
        task_attrs={t: {"layout": str(lay), "stages": lay.num_stages, "blocks": lay.num_blocks}
                    for t, lay in lays.items()},
        workers=dcfg.workers, progress=progress,
    )
    return DemoFile(path, family=FAMILY).load_all(P.DEMO_OBS_KEYS, P.DEMO_EXTRAS)


class HeldoutDemos(Sequence):
    """One task's held-out demonstrations, of which only the first are collected: its length is
    the held-out split's count per task (so episode ``e`` is conditioned on slot ``e mod len``,
    as with the whole file), and reading a slot not collected yet collects it with every slot
    before it (one shard's slots come from one random stream). Pickles with what it holds."""

    def __init__(self, dcfg, task: str, total: int, demos: Sequence[StoredDemo] = ()):
        self.dcfg, self.task, self.total, self.demos = dcfg, task, int(total), list(demos)

    def __len__(self) -> int:
        return self.total

    def collected(self) -> int:
        """How many leading slots are in memory."""
        return len(self.demos)

    def ensure(self, n: int, progress: bool = False) -> None:
        """Collect (or read from the cache) the first ``n`` slots."""
        if n > len(self.demos):
            self.demos = collect_heldout_first(self.dcfg, {self.task: n}, progress)[self.task]

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(self.total))]
        k = int(i) + (self.total if int(i) < 0 else 0)
        if not 0 <= k < self.total:
            raise IndexError(f"{self.task} has held-out slots 0..{self.total - 1}, not {i}")
        self.ensure(k + 1)
        return self.demos[k]

    def __repr__(self) -> str:
        return f"HeldoutDemos({self.task!r}, {len(self.demos)} of {self.total} collected)"


def prefetch_heldout(data: X.StackingData, first: Mapping[str, int], progress: bool = True
                     ) -> None:
    """Collect, in one parallel pass, the first ``first[task]`` held-out slots of each task
    whose :class:`HeldoutDemos` has fewer (nothing where the whole file was read)."""
    lazy = {t: d for t, d in data.heldout.items() if isinstance(d, HeldoutDemos)}
    todo = {t: min(int(n), len(lazy[t])) for t, n in first.items()
            if t in lazy and int(n) > lazy[t].collected()}
    if not todo:
        return
    got = collect_heldout_first(data.data_config, todo, progress)
    for t, demos in got.items():
        lazy[t].demos = demos


def heldout_needed(cfg: StackingConfig, sc, data: X.StackingData,
                   evals: pd.DataFrame | None = None) -> dict[str, int]:
    """How many leading held-out slots per task notebook 04 reads for the studies config ``sc``:
    the ensemble sweep's episodes, the watched episode and, with ``evals`` (the main
    evaluation) and ``sc.videos``, the first episode of each outcome of ``sc.method``."""
    need: dict[str, int] = {}

    def add(task: str, episode: int) -> None:
        slot = episode % len(data.heldout[task])
        need[task] = max(need.get(task, 0), slot + 1)

    for t, n in ensemble_episodes(cfg, data, sc.ensemble_min_episodes_per_cell).items():
        for e in range(n):
            add(t, e)
    task = watched_task(data, sc)
    if task in data.heldout:
        add(task, sc.attention_episode)
    if evals is not None and sc.videos:
        rows = evals[evals["method"] == sc.method].sort_values(["stages", "task", "episode"])
        for _, g in rows.groupby("outcome"):
            add(g.iloc[0]["task"], int(g.iloc[0]["episode"]))
    return need


def watched_task(data: X.StackingData, sc) -> str:
    """The task whose execution Figures 4 and 8-11 watch: ``sc.attention_layout``, or the first
    test task."""
    return (sc.attention_layout
            or sorted(t for t, s in data.split_of.items() if s == "test")[0]).replace(" ", "_")


def main_episode(cfg: StackingConfig, data: X.StackingData, task: str, episode: int) -> dict:
    """Episode ``episode`` of ``task`` in the main evaluation (its seed and demonstration)."""
    n = X.eval_episodes(cfg, data).get(task)
    if n is None:
        raise ValueError(f"{task!r} is not a task of this run's data: choose one of "
                         f"{sorted(data.heldout)[:6]} ...")
    if not 0 <= episode < n:
        raise ValueError(f"the main evaluation has episodes 0..{n - 1} of {task!r}, not "
                         f"{episode}")
    held = data.heldout[task]
    slot = episode % len(held)
    # only this episode's demonstration is read (a HeldoutDemos collects no other slot)
    demos = [held[slot] if k == slot else None for k in range(len(held))]
    eps = EV.make_episodes({task: demos}, {task: n}, seed_for(cfg.seed, "evaluation"),
                           data.split_of, steps_per_stage=cfg.eval_steps_per_stage)
    return eps[episode]


def policy_spec(cfg: StackingConfig, method: str, net: N.StackingPolicyNet,
                copies: int | None = None) -> EV.NetSpec:
    """The spec the main evaluation acts ``method``'s ``net`` with (its ensemble seed), with
    ``copies`` (default ``cfg.ensemble``)."""
    return EV.NetSpec.from_net(net, copies or cfg.ensemble, seed_for(cfg.seed, method,
                                                                      "ensemble"))


def workload(cfg: StackingConfig, sc, data: X.StackingData,
             first: Mapping[str, int] | None = None) -> pd.DataFrame:
    """What notebook 04 runs for the studies config ``sc`` (``StackingStudiesConfig``) when
    nothing of it is cached: episodes per phase with their step bound (time limits), and the
    demonstrations it collects (with ``first``, :func:`heldout_needed`: the held-out slots
    not collected yet). The main evaluation's ensemble size is read, not run."""
    from osil.stacking.task import STEPS_PER_STAGE

    sps = cfg.eval_steps_per_stage or STEPS_PER_STAGE  # the policies' time limit per stage
    steps = {t: sps * layout_of(t).num_stages for t in data.heldout}
    per = ensemble_episodes(cfg, data, sc.ensemble_min_episodes_per_cell)
    sweep_eps = sum(per.values())
    sweep_steps = sum(n * steps[t] for t, n in per.items())
    sizes = [k for k in sc.ensemble_sizes if k != cfg.ensemble]
    lays = relabellings(sc.relabel_layout)
    rl = sps * Layout.parse(sc.relabel_layout).num_stages
    rows = []
    if first:
        missing = {t: int(n) for t, n in first.items() if isinstance(data.heldout.get(t),
                   HeldoutDemos) and int(n) > data.heldout[t].collected()}
        if missing:
            rows.append({"phase": "held-out demonstrations", "item": f"{len(missing)} tasks",
                         "unit": "demonstrations", "count": sum(missing.values()),
                         "max_steps": None})
    rows += [
        {"phase": "ensemble sweep", "item": f"sizes {sizes}", "unit": "episodes",
         "count": sweep_eps * len(sizes), "max_steps": sweep_steps * len(sizes)},
        {"phase": "relabellings", "item": f"{len(lays)} tasks", "unit": "demonstrations",
         "count": len(lays) * sc.relabel_demos_per_task, "max_steps": None},
        {"phase": "relabellings", "item": f"{len(lays)} tasks", "unit": "episodes",
         "count": len(lays) * sc.relabel_episodes_per_task,
         "max_steps": len(lays) * sc.relabel_episodes_per_task * rl},
    ]
    return pd.DataFrame(rows).set_index(["phase", "item", "unit"])


# ------------------------------------------------------------------------------ ensembles

def ensemble_episodes(cfg: StackingConfig, data: X.StackingData, min_per_cell: int
                      ) -> dict[str, int]:
    """Episodes per task for the sweep: ``min_per_cell`` per number of stages (training and
    test tasks pooled, as Table 5 pools them) spread over its tasks, but never more per task
    than the main evaluation's (so they are its first episodes; a cell can then get fewer)."""
    full = X.eval_episodes(cfg, data)
    sweep = EV.episodes_per_cell(sorted(data.heldout), 1, min_per_cell)  # cells: stages only
    return {t: min(n, full[t]) for t, n in sweep.items()}


def _first_episodes(rows: pd.DataFrame, episodes: Mapping[str, int]) -> pd.DataFrame:
    keep = rows["episode"] < rows["task"].map(episodes).fillna(0)
    return rows[keep].reset_index(drop=True)


def ensemble_sweep(cfg: StackingConfig, data: X.StackingData, method: str = "dagger",
                   sizes: Sequence[int] = ENSEMBLE_SIZES, min_per_cell: int = 30,
                   net: N.StackingPolicyNet | None = None, progress: bool = True,
                   main: pd.DataFrame | None = None) -> pd.DataFrame:
    """``method``'s policy with each ensemble size in ``sizes`` on the same episodes
    (:func:`ensemble_episodes`); one row per (size, episode), column ``copies``. A size's
    evaluation is cached; the main evaluation's size reuses that evaluation's rows when they
    are cached, or ``main`` (the main evaluation of this run, e.g. the shipped one, whose rows
    of ``method`` are taken; every episode depends on its own seed alone, so the rows are the
    same)."""
    if not sizes or min(sizes) < 1:
        raise ValueError(f"ensemble sizes must be >= 1, got {list(sizes)}")
    net = net if net is not None else X.load_policy(cfg, method)
    episodes = ensemble_episodes(cfg, data, min_per_cell)
    seed = seed_for(cfg.seed, method, "ensemble")  # the main evaluation's ensemble seed
    out = []
    for k in sizes:
        spec = EV.NetSpec.from_net(net, int(k), seed)
        full = X.evaluation_path(cfg, method, spec, X.eval_episodes(cfg, data))
        if full.exists():
            rows = _first_episodes(load_pickle(full), episodes)
        elif main is not None and int(k) == cfg.ensemble and (main["method"] == method).any():
            rows = _first_episodes(main[main["method"] == method], episodes)
            if len(rows) != sum(episodes.values()):
                raise ValueError(f"the main evaluation given lacks some of the sweep's "
                                 f"{sum(episodes.values())} episodes of {method!r}: pass the "
                                 "whole main evaluation of this run")
        else:
            rows = X._cached(X.evaluation_path(cfg, method, spec, episodes),
                             lambda parts, spec=spec: EV.evaluate(
                spec, data.heldout, episodes, seed_for(cfg.seed, "evaluation"),
                data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
                progress=progress, parts_dir=parts,
                steps_per_stage=cfg.eval_steps_per_stage).assign(method=method))
        out.append(rows.assign(copies=int(k)))
    return pd.concat(out, ignore_index=True)


def ensemble_table(sweep: pd.DataFrame, by: Sequence[str] = ("stages",)) -> pd.DataFrame:
    """Success per ensemble size and group (Table 5 pools the training and test tasks by
    number of stages): rate, 95% interval, episodes; columns ``(copies, field)``."""
    parts = {}
    for k, g in sweep.groupby("copies"):
        parts[int(k)] = EV.success_table(g, by=list(by))
    return pd.concat(parts, axis=1, names=["copies", None])


def ensemble_pairs(sweep: pd.DataFrame, reference: int = 1, by: Sequence[str] = ("stages",)
                   ) -> pd.DataFrame:
    """Each size against ``reference`` copies on the same episodes, per group: the difference
    of success rates with Newcombe's paired 95% interval and the exact McNemar p-value
    (:func:`osil.significance.paired_difference`)."""
    key = list(EPISODE_KEY)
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


# ------------------------------------------------------------------------------ relabellings

def relabellings(layout: str = RELABEL_LAYOUT) -> list[Layout]:
    """Every relabelling of ``layout`` (itself included; 24 for ``abcd``), sorted."""
    return Layout.parse(layout).permutations()


def relabelling_split(cfg: StackingConfig, layout: str = RELABEL_LAYOUT) -> dict[str, str]:
    """Where each relabelling of ``layout`` is among ``cfg``'s tasks: ``"train"``, ``"test"``
    or ``"unseen"`` (Table 6 wants ``layout`` trained and every other relabelling unseen)."""
    split_of = X._split_of(cfg)
    return {str(lay): split_of.get(task_name(lay), "unseen") for lay in relabellings(layout)}


def relabelled_demos_path(cfg: StackingConfig, layout: str, demos_per_task: int):
    dcfg = load_config("stacking_data", cfg.data_scale)
    key = {"data": data_key(dcfg), "relabellings_of": str(Layout.parse(layout)),
           "demos_per_task": int(demos_per_task)}
    return cache_dir() / FAMILY / config_hash(key) / f"relabel_{task_name(layout)}.h5"


def relabelled_demos(cfg: StackingConfig, layout: str = RELABEL_LAYOUT,
                     demos_per_task: int = 10, progress: bool = True
                     ) -> dict[str, list[StoredDemo]]:
    """``demos_per_task`` new demonstrations of every relabelling of ``layout``, collected
    (resumably, in a process pool) with the data config's demonstrator and noise, from seeds of
    their own; ``{task: [Demo]}`` with what the policy reads (``policy.policy_view``)."""
    from osil.config import config_dict
    from osil.data.collect import collect_sharded
    from osil.data.hdf5 import DemoFile
    from osil.stacking.dataset import _collect_shard

    if demos_per_task < 1:
        raise ValueError(f"demos_per_task must be >= 1, got {demos_per_task}")
    dcfg = load_config("stacking_data", cfg.data_scale)
    lays = relabellings(layout)
    shards = []
    for lay in lays:
        for start in range(0, demos_per_task, dcfg.demos_per_shard):
            count = min(dcfg.demos_per_shard, demos_per_task - start)
            shards.append({
                "layout": str(lay), "count": count, "noise_std": dcfg.noise_std,
                "bins": tuple(dcfg.bins), "max_attempts": dcfg.max_attempts_per_demo * count,
                "seed": seed_for(dcfg.seed, "relabel", str(lay), start),
            })
    path = relabelled_demos_path(cfg, layout, demos_per_task)
    key = {"data": data_key(dcfg), "relabellings_of": str(Layout.parse(layout)),
           "demos_per_task": int(demos_per_task)}
    collect_sharded(
        path, shards, _collect_shard, family=FAMILY, env_kwargs={"options": {}},
        config={**config_dict(dcfg), "split": f"relabel {layout}"}, config_hash=config_hash(key),
        task_attrs={task_name(lay): {"layout": str(lay), "stages": lay.num_stages,
                                     "blocks": lay.num_blocks} for lay in lays},
        workers=dcfg.workers, progress=progress,
    )
    demos = DemoFile(path, family=FAMILY).load_all(P.DEMO_OBS_KEYS, P.DEMO_EXTRAS)
    return P.policy_view(demos)


def evaluate_relabellings(cfg: StackingConfig, demos: Mapping[str, Sequence[StoredDemo]],
                          method: str = "dagger", episodes_per_task: int = 30,
                          net: N.StackingPolicyNet | None = None, progress: bool = True
                          ) -> pd.DataFrame:
    """``method``'s policy (the main evaluation's ensemble) on every task of ``demos``,
    episode ``e`` of a task conditioned on its demonstration ``e mod n``; one row per episode
    (cached under the run directory, keyed by the weights, the ensemble, the demonstrations'
    file and the episodes)."""
    net = net if net is not None else X.load_policy(cfg, method)
    spec = EV.NetSpec.from_net(net, cfg.ensemble, seed_for(cfg.seed, method, "ensemble"))
    key = {"method": method, "weights": state_digest(spec.state), "copies": spec.copies,
           "ensemble_seed": spec.seed, "net": repr(spec.config), "seed": cfg.seed,
           "episodes": int(episodes_per_task),
           "demos": {t: [d.attrs.get("seed") for d in ds] for t, ds in sorted(demos.items())},
           "demo_steps": {t: [int(d.actions.shape[0]) for d in ds]
                          for t, ds in sorted(demos.items())}}
    path = X.run_dir(cfg) / f"relabel_{method}_{config_hash(key)}.pkl"
    split_of = {t: "relabelled" for t in demos}
    return X._cached(path, lambda parts: EV.evaluate(
        spec, demos, int(episodes_per_task), seed_for(cfg.seed, "relabel evaluation"),
        split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs, progress=progress,
        parts_dir=parts, steps_per_stage=cfg.eval_steps_per_stage).assign(method=method))


def relabelling_table(rows: pd.DataFrame) -> pd.DataFrame:
    """Success per relabelled task: rate, 95% interval, episodes (index ``layout``)."""
    out = EV.success_table(rows, by=["layout"])
    return out


def _cell(rate: float, episodes: int) -> str:
    from osil.plotting import rate_cell

    n = int(episodes)
    return rate_cell(int(round(rate * n)), n)


def ensemble_paper_table(table: pd.DataFrame) -> pd.DataFrame:
    """Table 5 as a reader sees it, from :func:`ensemble_table`: per number of stages and
    ensemble size our ``"83.3% [66.4, 92.7] (n=30)"`` beside the paper's number (``"-"``
    where it has none)."""
    from osil import reference

    out = {}
    for k in table.columns.get_level_values("copies").unique():
        t = table[k]
        name = f"{k} cop{'y' if k == 1 else 'ies'}"
        out[(name, "ours")] = [_cell(r, n) for r, n in zip(t["success"], t["episodes"])]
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


def relabelling_paper_table(table: pd.DataFrame) -> pd.DataFrame:
    """Table 6 as a reader sees it, from :func:`relabelling_table`: per relabelling our cell
    with its interval and episodes beside the paper's number."""
    from osil import reference

    names = [str(t).replace("_", " ") for t in table.index]
    return pd.DataFrame({
        "ours": [_cell(r, n) for r, n in zip(table["success"], table["episodes"])],
        "paper": [f"{reference.TABLE_6[t]:.1f}%" if t in reference.TABLE_6.index else "-"
                  for t in names]}, index=pd.Index(names, name="layout"))


# ------------------------------------------------------------------------------ one episode

@dataclass
class Watched:
    """One episode watched step by step (:func:`watch_episode`)."""

    row: dict  # as run_lockstep's row; stage_ends: the step at which each stage completed
    attention: dict[str, np.ndarray]  # name -> (steps, K, ...) weights at every step
    demo_frames: np.ndarray  # (K, T') demonstration frame of each embedded frame, -1 = padding
    demo_stage_ends: list[int]  # the conditioning demonstration's stage-end frames
    demo_length: int  # frames of the conditioning demonstration
    observations: dict[str, np.ndarray]  # name -> (steps + 1, ...) every observation
    actions: np.ndarray  # (steps, 4) the actions taken
    frames: list[np.ndarray] = field(default_factory=list)  # rendered: before each step + final


def embedded_frames(net: N.StackingPolicyNet, demo: StoredDemo, copies: int, seed: int
                    ) -> np.ndarray:
    """``(K, T')`` the demonstration frame behind each frame the network embeds for ``demo``
    when :func:`osil.stacking.policy.embed_each` draws with ``seed`` (-1: padding); K =
    ``copies`` for the full demonstration, 1 for the snapshot and the final state.

    The frame selection depends on the demonstration's length and stage ends and on the
    generator only, so selecting from a demonstration whose every frame holds its own index
    recovers the indices."""
    d, ends = P.collate_demos([demo])
    T = d.blocks.shape[1]
    index = torch.arange(T, dtype=torch.float64).view(1, T, 1, 1).expand(*d.blocks.shape)
    tagged = N.Demo(index.to(d.blocks.dtype).clone(), d.robot, d.mask, d.block_mask)
    g = torch.Generator().manual_seed(int(seed))  # as embed_each
    sel = net.prepare_demo(tagged, g, copies, ends)
    frames = sel.blocks[:, :, 0, 0].round().long()  # (K, T')
    return torch.where(sel.mask, frames, -1).numpy()


def watch_episode(spec: EV.NetSpec, episode: Mapping, render: bool = False,
                  camera: str = "front", height: int = 240, width: int = 320,
                  label_blocks: bool = True) -> Watched:
    """Run ``episode`` (an entry of :func:`osil.stacking.evaluation.make_episodes`) with the
    policy of ``spec`` in one environment, as the evaluation runs it, keeping every step's
    attention weights (all K ensemble copies) and, with ``render``, a frame before every step
    and one after the last (blocks lettered when ``label_blocks``)."""
    from osil.stacking.outcomes import Outcome

    net = spec.build()
    ep_seed = int(episode["seed"])
    demo_seed = seed_for(spec.seed, "episode", ep_seed)  # as evaluation._NetActor
    policy = P.LearnedPolicy(net, [episode["demo"]], copies=spec.copies, seeds=[demo_seed])
    acting = getattr(policy, "_act_net", net)  # the network whose passes hold the maps
    k = int(episode.get("start_stage", 0))
    env = EV._new_env(episode["layout"], ep_seed % (2**32), k)
    env.task.set_start_stage(k)
    EV._set_time_limit(env, episode)
    ts = env.reset()
    task = env.task
    one = bool(episode.get("one_stage"))
    limit = task.steps_per_stage if one else task.time_limit_steps
    best, steps, boundaries = task.stages_completed(), 0, []
    maps: dict[str, list[np.ndarray]] = {}
    frames: list[np.ndarray] = []
    observations, actions = [ts.observation], []
    shoot = _Shooter(env, camera, height, width, label_blocks)

    while True:
        if render:
            frames.append(shoot())
        a = policy.act([ts.observation])[0]
        for name, w in acting.attention_maps().items():
            if not name.startswith("neighbourhood/"):  # those belong to the embedding
                maps.setdefault(name, []).append(w.float().cpu().numpy())
        a = np.asarray(a, np.float32)
        ts = env.step(a)
        steps += 1
        actions.append(a)
        observations.append(ts.observation)
        done = task.stages_completed()
        while done > best:
            best += 1
            if best > k:
                boundaries.append(steps)
        if ts.last() or steps >= limit or (one and done >= k + 1):
            break
    if render:
        frames.append(shoot())
    timed_out = steps >= limit
    done = task.stages_completed()
    if one:
        success = done >= k + 1
        outcome = Outcome.SUCCESS.value if success else task.outcome(timed_out=timed_out).value
    else:
        outcome = task.outcome(timed_out=timed_out).value
        success = outcome == Outcome.SUCCESS.value
    row = {key: v for key, v in episode.items() if key not in ("demo", "layout_obj")}
    row.update(outcome=outcome, success=bool(success), steps=steps,
               stages_completed=int(done), stage_ends=boundaries)
    env.close()
    demo_frames = embedded_frames(net, episode["demo"], spec.copies, demo_seed)
    return Watched(row, {n: np.stack(v) for n, v in maps.items()}, demo_frames,
                   [int(x) for x in episode["demo"].extras.get("stage_ends", ())],
                   int(episode["demo"].obs[P.BLOCK_KEY].shape[0]),
                   {k: np.stack([o[k] for o in observations]) for k in observations[0]},
                   np.asarray(actions, np.float32).reshape(-1, 4), frames)


def label_block_letters(env, img: np.ndarray, camera: str = "front", cam=None) -> np.ndarray:
    """``img`` (a frame of ``env``'s current state from ``camera``) with each block's letter
    drawn where the block's centre projects; ``cam``: a ``dm_control`` ``Camera`` of that size
    to reuse (one is made otherwise)."""
    from PIL import Image, ImageDraw

    from osil.stacking.render import block_pixels

    h, w = img.shape[:2]
    pix = block_pixels(env, camera, height=h, width=w, cam=cam)  # (N, 2)
    out = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(out)
    for i, (x, y) in enumerate(pix):
        draw.text((float(x) - 3, float(y) - 6), chr(ord("a") + i), fill=(255, 255, 255),
                  stroke_width=2, stroke_fill=(0, 0, 0))
    return np.asarray(out)


class _Shooter:
    """Renders ``env`` from ``camera`` (the blocks lettered when ``letters``), one camera
    for the whole episode."""

    def __init__(self, env, camera: str, height: int, width: int, letters: bool):
        self.env, self.camera, self.h, self.w, self.letters = env, camera, height, width, letters
        self.cam = None

    def __call__(self) -> np.ndarray:
        from dm_control.mujoco.engine import Camera

        from osil.stacking.render import frame

        img = frame(self.env, self.camera, height=self.h, width=self.w)
        if not self.letters:
            return img
        if self.cam is None:
            self.cam = Camera(self.env.physics, height=self.h, width=self.w,
                              camera_id=self.camera)
        return label_block_letters(self.env, img, self.camera, self.cam)


def key_frames(watched: Watched) -> list[tuple[str, np.ndarray]]:
    """The rendered frames at the start and at each completed stage of a watched episode
    (appendix Figures 10-11, right halves)."""
    if not watched.frames:
        raise ValueError("the episode was watched without render=True: no frames to pick")
    lay = layout_of(watched.row["task"])
    start = int(watched.row.get("start_stage", 0))
    out = [("start", watched.frames[0])]
    for j, step in enumerate(watched.row["stage_ends"]):
        src, dst = lay.stages[start + j]
        out.append((f"stage {start + j + 1}: {chr(97 + src)} on {chr(97 + dst)} (step {step})",
                    watched.frames[min(step, len(watched.frames) - 1)]))
    if not watched.row["success"]:
        out.append((f"end: {watched.row['outcome']} (step {watched.row['steps']})",
                    watched.frames[-1]))
    return out


# ------------------------------------------------------------------------------ demonstrations

def replay_demonstration(cfg: StackingConfig, split: str, task: str, index: int,
                         stored: StoredDemo | None = None, render: bool = True,
                         camera: str = "front", height: int = 240, width: int = 320,
                         label_blocks: bool = True) -> list[np.ndarray]:
    """Frames of stored demonstration ``index`` of ``task`` in the ``split`` file of ``cfg``'s
    data, made by running its collection shard again (same seeds, the attempts before it
    included) and rendering that attempt: a frame before every step and one after the last.

    With ``stored`` (that demonstration as loaded), the replay's block observations must equal
    it, else RuntimeError (the collecting code changed since the file was made)."""
    from osil.stacking.dataset import _Labelling, _shards
    from osil.stacking.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.task import load

    dcfg = load_config("stacking_data", cfg.data_scale)
    layout = str(layout_of(task))
    starts: list[tuple[int, dict]] = []
    offset = 0
    for sh in _shards(dcfg, split):
        if sh["layout"] == layout:
            starts.append((offset, sh))
            offset += sh["count"]
    found = [(s, sh) for s, sh in starts if s <= index < s + sh["count"]]
    if not found:
        raise ValueError(f"{split} has {offset} demonstrations of {task!r}; no index {index}")
    start, shard = found[0]
    rng = np.random.default_rng(shard["seed"])
    env = load(shard["layout"], seed=rng)
    scripted = ScriptedPolicy.for_env(env, noise_std=shard["noise_std"], rng=rng)
    frames: list[np.ndarray] = []
    shoot = _Shooter(env, camera, height, width, label_blocks)
    successes = attempts = 0
    while True:
        if attempts >= shard["max_attempts"]:
            raise RuntimeError(f"the replay of {task!r} demonstration {index} found no success "
                               f"in {attempts} attempts: the world or the demonstrator changed "
                               "since the data were collected; recollect them (notebook 01)")
        attempts += 1
        target = successes == index - start
        labelled = _Labelling(scripted)

        def act(obs, rng=None, labelled=labelled, target=target):
            if target and render:
                frames.append(shoot())
            return labelled(obs, rng=rng)

        ep = run_episode(env, act, rng)
        if ep["success"]:
            if target:
                break
            successes += 1
        elif target:
            frames.clear()  # a failed attempt before the stored success
    if render:
        frames.append(shoot())
    if stored is not None and not np.array_equal(ep["observations"][P.BLOCK_KEY],
                                                 stored.obs[P.BLOCK_KEY]):
        raise RuntimeError(f"the replay of {task!r} demonstration {index} differs from the "
                           "stored one: the world or the demonstrator changed since the data "
                           "were collected; recollect them (notebook 01)")
    env.close()
    return frames


# ------------------------------------------------------------------------------ pictures

def _errorbar(ax, x, t, label, color, marker="o", offset=0.0):
    y = 100 * t["success"].to_numpy()
    lo, hi = 100 * t["ci_low"].to_numpy(), 100 * t["ci_high"].to_numpy()
    ax.errorbar(np.asarray(x, float) + offset, y, yerr=[y - lo, hi - y], fmt=marker + "-",
                color=color, capsize=2, lw=1, ms=4, label=label)


def ensemble_figure_table(sweep: pd.DataFrame) -> pd.DataFrame:
    """What appendix Figure 5 is drawn from: per ensemble size and number of stages, success,
    its 95% interval and episodes (index ``(copies, stages)``), from the sweep's rows."""
    parts = [EV.success_table(g, by=["stages"]).assign(copies=int(k)).reset_index()
             for k, g in sweep.groupby("copies")]
    return pd.concat(parts, ignore_index=True).set_index(["copies", "stages"]).sort_index()


def plot_ensembles(data: pd.DataFrame, ax=None, paper: bool = True):
    """Appendix Figure 5: success (95% intervals) by number of stages for each ensemble size,
    training and test tasks pooled; the paper's Table 5 as open markers. ``data``: the sweep's
    rows, or their :func:`ensemble_figure_table` (e.g. read back from its csv)."""
    import matplotlib.pyplot as plt

    from osil import reference

    table = ensemble_figure_table(data) if "episode" in data.columns else data
    ax = ax or plt.subplots(figsize=(7, 3.6))[1]
    sizes = sorted(table.index.get_level_values("copies").unique())
    from osil.plotting import qualitative_colours

    colours = qualitative_colours(len(sizes))
    for i, k in enumerate(sizes):
        t = table.xs(k, level="copies")
        _errorbar(ax, t.index, t, f"{k} ours", colours[i], offset=0.06 * (i - len(sizes) / 2))
        if paper and k in reference.TABLE_5.columns:
            ref = reference.TABLE_5[k].reindex(t.index)
            ax.plot(ref.index, ref.to_numpy(), "D", mfc="none", color=colours[i], ms=6,
                    label=f"{k} paper")
    n = table["episodes"].groupby(level="stages").first().astype(int)
    ax.set_xticks(list(n.index), [f"{s}\n(n={c})" for s, c in n.items()])
    ax.set(xlabel="number of stages (episodes per size)", ylabel="success (%)",
           title="Ensembles of downsampled demonstrations", ylim=(0, 105))
    ax.legend(ncol=2, fontsize=7, title="copies", title_fontsize=7)
    return ax


def plot_relabellings(table: pd.DataFrame, ax=None, paper: bool = True):
    """Appendix Figure 4: success (95% intervals) of each relabelled task; the paper's
    Table 6 as open markers."""
    import matplotlib.pyplot as plt

    from osil import reference

    ax = ax or plt.subplots(figsize=(9, 3.4))[1]
    x = np.arange(len(table))
    y = 100 * table["success"].to_numpy()
    err = [y - 100 * table["ci_low"].to_numpy(), 100 * table["ci_high"].to_numpy() - y]
    from osil.plotting import OKABE_ITO, PAPER_MARK

    ax.bar(x, y, color=OKABE_ITO["blue"], label="ours (95% interval)")
    ax.errorbar(x, y, yerr=err, fmt="none", ecolor="black", capsize=2, lw=1)
    if paper:
        ref = reference.TABLE_6.reindex([str(t).replace("_", " ") for t in table.index])
        ax.scatter(x, ref.to_numpy(), label="paper", **PAPER_MARK)
    ax.set_xticks(x, [str(t) for t in table.index], rotation=0, fontsize=7, family="monospace")
    n = int(table["episodes"].median())
    ax.set(ylabel="success (%)", ylim=(0, 105),
           title=f"Relabellings of one training task ({n} episodes each)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    return ax


# Okabe-Ito colours (osil.plotting.OKABE_ITO), told apart with colour-vision deficiencies
OUTCOME_COLORS = {"success": "#009E73", "recoverable failure": "#F0E442",
                  "manipulation failure": "#D55E00", "wrong move": "#CC79A7"}


def plot_breakdown(evals: pd.DataFrame, methods: Sequence[str], axes=None, paper: bool = True):
    """Figure 6: the outcome classes' share of episodes by number of stages, one stacked-area
    panel per method; the paper's Tables 7-11 as dashed boundaries."""
    import matplotlib.pyplot as plt

    from osil import reference
    from osil.stacking.report import PRETTY

    methods = [m for m in methods if m in set(evals["method"])]
    if axes is None:
        _, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 3.2),
                               sharey=True, squeeze=False)
        axes = axes[0]
    classes = list(OUTCOME_COLORS)
    for ax, m in zip(axes, methods):
        b = EV.outcome_breakdown(evals[evals["method"] == m])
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


def _stage_lines(ax, steps, horizontal=False):
    for s in steps:
        (ax.axhline if horizontal else ax.axvline)(s - 0.5, color="white", lw=0.8, ls="--")


def plot_block_attention(watched: Watched, axes=None, copy: int = 0):
    """Figures 4(a) and 8: attention over the blocks of the current state (the final
    attention's 2 queries x H heads) at every step, ``copy``'s of the ensemble; dashed lines:
    the steps at which a stage completed."""
    import matplotlib.pyplot as plt

    w = watched.attention["final"][:, copy]  # (steps, 2, H, N)
    steps, Q, H, N = w.shape
    if axes is None:
        _, axes = plt.subplots(Q * H, 1, figsize=(10, 1.1 * Q * H + 0.6), sharex=True,
                               squeeze=False)
        axes = axes[:, 0]
    letters = [chr(97 + i) for i in range(N)]
    for i, ax in enumerate(axes):
        q, h = divmod(i, H)
        ax.imshow(w[:, q, h].T, aspect="auto", cmap="viridis", vmin=0, vmax=1,
                  interpolation="nearest")
        ax.set_yticks(range(N), letters, fontsize=7)
        ax.set_ylabel(f"q{q} h{h}", fontsize=7)
        _stage_lines(ax, watched.row["stage_ends"])
    axes[-1].set_xlabel("step of the execution (dashed: a stage completed)")
    axes[0].set_title(f"Attention over the current blocks, {watched.row['layout']}")
    return axes


def plot_demo_attention(watched: Watched, axes=None, copy: int = 0):
    """Figures 4(b) and 9: attention over the downsampled demonstration at every step, per
    LSTM step and head, ``copy``'s of the ensemble; y: the embedded frames (labelled by their
    demonstration frame), dashed: the demonstration's stage ends and the execution's."""
    import matplotlib.pyplot as plt

    names = sorted((n for n in watched.attention if n.startswith("temporal/")),
                   key=lambda n: int(n.split("/")[1]))
    H = watched.attention[names[0]].shape[2]
    frames = watched.demo_frames[copy]
    real = frames[frames >= 0]
    if axes is None:
        _, axes = plt.subplots(len(names) * H, 1, figsize=(10, 1.5 * len(names) * H + 0.6),
                               sharex=True, squeeze=False)
        axes = axes[:, 0]
    # the embedded frame index at which each demonstration stage ends
    ends = [int(np.searchsorted(real, e, side="right")) for e in watched.demo_stage_ends]
    for i, ax in enumerate(axes):
        s, h = divmod(i, H)
        w = watched.attention[names[s]][:, copy, h, : len(real)]  # (steps, T')
        ax.imshow(w.T, aspect="auto", cmap="viridis", interpolation="nearest")
        ticks = (np.arange(len(real)) if len(real) <= 12
                 else np.linspace(0, len(real) - 1, 6).astype(int))
        ax.set_yticks(ticks, [str(real[t]) for t in ticks], fontsize=6)
        ax.set_ylabel(f"LSTM {s} h{h}", fontsize=7)
        _stage_lines(ax, watched.row["stage_ends"])
        _stage_lines(ax, ends, horizontal=True)
    axes[-1].set_xlabel("step of the execution")
    axes[0].set_title(f"Attention over the downsampled demonstration ({len(real)} of its "
                      f"{watched.demo_length} frames; y: demonstration frame), "
                      f"{watched.row['layout']}")
    return axes


def plot_key_frames(demo: Sequence[tuple[str, np.ndarray]],
                    policy: Sequence[tuple[str, np.ndarray]]):
    """Appendix Figures 10-11: the demonstration's key frames (left) beside the policy's
    (right), one row per stage."""
    import matplotlib.pyplot as plt

    rows = max(len(demo), len(policy))
    fig, axes = plt.subplots(rows, 2, figsize=(6.4, 2.4 * rows), squeeze=False)
    for col, frames in enumerate((demo, policy)):
        for r in range(rows):
            ax = axes[r, col]
            ax.axis("off")
            if r < len(frames):
                title, img = frames[r]
                ax.imshow(img)
                ax.set_title(title, fontsize=8)
    axes[0, 0].text(0.5, 1.25, "demonstration", transform=axes[0, 0].transAxes,
                    ha="center", fontsize=10, weight="bold")
    axes[0, 1].text(0.5, 1.25, "policy, new initial state", transform=axes[0, 1].transAxes,
                    ha="center", fontsize=10, weight="bold")
    fig.tight_layout()
    return fig


def demonstration_key_frames(frames: Sequence[np.ndarray], demo: StoredDemo, layout: str
                             ) -> list[tuple[str, np.ndarray]]:
    """Key frames of a replayed demonstration (:func:`replay_demonstration`): its start and
    the frame at which each stage ended (``stage_ends``)."""
    lay = Layout.parse(layout)
    out = [("start", frames[0])]
    for j, end in enumerate(np.asarray(demo.extras.get("stage_ends", ()), int)):
        src, dst = lay.stages[j]
        out.append((f"stage {j + 1}: {chr(97 + src)} on {chr(97 + dst)} (frame {end})",
                    frames[min(int(end), len(frames) - 1)]))
    return out


__all__ = [
    "ENSEMBLE_SIZES", "EPISODE_KEY", "OUTCOME_COLORS", "RELABEL_LAYOUT", "Watched",
    "demonstration_key_frames", "embedded_frames", "ensemble_episodes", "ensemble_figure_table",
    "ensemble_pairs", "ensemble_pairs_table", "ensemble_paper_table",
    "ensemble_sweep", "ensemble_table", "evaluate_relabellings", "key_frames",
    "label_block_letters", "load_heldout", "HeldoutDemos", "prefetch_heldout", "heldout_needed",
    "watched_task", "collect_heldout_first", "main_episode", "plot_block_attention",
    "plot_breakdown", "plot_demo_attention", "plot_ensembles", "plot_key_frames",
    "plot_relabellings", "policy_spec", "relabelled_demos", "relabelled_demos_path",
    "relabelling_paper_table", "relabelling_table", "replay_demonstration", "watch_episode",
]
