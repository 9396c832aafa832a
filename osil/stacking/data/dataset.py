"""Block-stacking demonstrations: collection into the project's HDF5 layout, and the scripted
demonstrator's own success and failure breakdown (the paper's "Demo" column and Table 7).

Files (``cache/stacking/<hash of data_key>/<split>.h5``, layout of ``osil/data/hdf5.py``; the key
holds the config and the collecting code's version, :func:`data_key`):

* ``train.h5``: ``demos_per_task`` successful noisy demonstrations of every training layout
  with at most ``train_max_stages`` stages;
* ``heldout.h5``: ``test_demos_per_task`` further demonstrations of those training layouts and
  of the test layouts with at most ``test_max_stages`` stages, never trained on (evaluation
  conditions on them).

Task groups are named after the layout with ``_`` for spaces (``ab_cde``) and carry the layout
string, its number of stages and blocks as attributes. Each demonstration stores

* ``obs/{block_rel, gripper_state, block_pos, block_quat, gripper_pos}`` ``(T + 1, ...)``;
* ``actions`` ``(T, 4)``: the noisy action applied; ``actions_clean`` ``(T, 4)``: the
  demonstrator's noise-free action in that state (the training target of both heads; the
  discrete head bins it on its own grid, ``network.ActionGrid``);
* ``stage_ends`` ``(S,)`` int32: index of the last frame of each stage (the frame at which the
  stage's relation first held), for the Snapshot conditioning;
* attributes ``layout``, ``seed`` (of its shard), ``attempts`` (episodes run for this
  success, failures included), ``noise_std``, ``outcome``, ``success``.

Collection runs shards of ``demos_per_shard`` demonstrations in a process pool
(:func:`osil.data.collect.collect_sharded`): a killed collection resumes with nothing lost or
duplicated, and the result does not depend on the number of workers. Failed attempts are not
stored; their count is kept per demonstration (``attempts``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from osil.config import config_dict, config_hash, seed_for
from osil.data.collect import collect_sharded
from osil.data.hdf5 import DemoFile, StoredDemo
from osil.executor import run_jobs
from osil.io import cache_dir
from osil.provenance import code_version
from osil.stacking.config import StackingDataConfig
from osil.stacking.world.layouts import Layout, train_test_split
from osil.stacking.world.outcomes import Outcome
from osil.stats import Rate

FAMILY = "stacking"
SPLITS = ("train", "heldout")
OBS_KEYS = ("block_rel", "gripper_state", "block_pos", "block_quat", "gripper_pos")
OUTCOME_ORDER = [o.value for o in Outcome]
# The arrays of a stored demonstration that the policies read (training pairs, conditioning,
# evaluation, DAgger): the learning code loads only these (2.6x fewer bytes per step at 8 blocks
# than all five observations).
BLOCK_KEY = "block_rel"
ROBOT_KEY = "gripper_state"
TARGET_KEY = "actions_clean"
DEMO_OBS_KEYS = (BLOCK_KEY, ROBOT_KEY)
DEMO_EXTRAS = (TARGET_KEY, "stage_ends")


def policy_view(demos: Mapping[str, Sequence[StoredDemo]]) -> dict[str, list[StoredDemo]]:
    """``demos`` with only :data:`DEMO_OBS_KEYS` and :data:`DEMO_EXTRAS` (the arrays shared,
    not copied): what the learning code holds, also for demonstrations made in memory (DAgger
    rollouts)."""
    return {task: [StoredDemo({k: d.obs[k] for k in DEMO_OBS_KEYS}, d.actions,
                        {k: d.extras[k] for k in DEMO_EXTRAS}, d.attrs) for d in ds]
            for task, ds in demos.items()}


def task_name(layout: Layout | str) -> str:
    return str(layout).replace(" ", "_")


def layout_of(task: str) -> Layout:
    return Layout.parse(task.replace("_", " "))


def task_set(split_seed: int = 0) -> dict[str, list[Layout]]:
    """The 140 training and 43 test layouts."""
    train, test = train_test_split(split_seed)
    return {"train": list(train), "test": list(test)}


def _limit(layouts: Sequence[Layout], max_stages: int, per_stage: int) -> list[Layout]:
    out, count = [], {}
    for lay in layouts:
        s = lay.num_stages
        if s > max_stages or (per_stage and count.get(s, 0) >= per_stage):
            continue
        count[s] = count.get(s, 0) + 1
        out.append(lay)
    return out


def layouts_for(cfg: StackingDataConfig) -> dict[str, list[Layout]]:
    """Layouts collected at this config: ``train`` (training layouts), ``test``."""
    ts = task_set(cfg.split_seed)
    return {
        "train": _limit(ts["train"], cfg.train_max_stages, cfg.layouts_per_stage),
        "test": _limit(ts["test"], cfg.test_max_stages, cfg.layouts_per_stage),
    }


# ------------------------------------------------------------------------------ collection

def episode_to_demo(ep: dict, attrs: dict, clean=None) -> StoredDemo:
    """A :func:`osil.stacking.world.demonstrator.run_episode` result as a
    :class:`~osil.data.hdf5.StoredDemo` (``clean``: the noise-free labels, ``actions_clean``)."""
    start = ep["observations"]["block_rel"].shape[0] - ep["actions"].shape[0] - 1
    assert start == 0
    extras = {
        "stage_ends": np.asarray(ep["stage_boundaries"], dtype=np.int32),
    }
    if clean is not None:
        extras["actions_clean"] = np.asarray(clean, dtype=np.float32)
    return StoredDemo(
        obs={k: np.asarray(ep["observations"][k], dtype=np.float32) for k in OBS_KEYS},
        actions=np.asarray(ep["actions"], dtype=np.float32),
        extras=extras,
        attrs={**attrs, "outcome": ep["outcome"].value, "success": bool(ep["success"]),
               "layout": ep["layout"]},
    )


def _clean_actions(policy, observations) -> np.ndarray:
    """The noise-free label of every state of an episode, decided afresh."""
    T = observations["block_rel"].shape[0] - 1
    return np.stack([policy.act({k: v[t] for k, v in observations.items()}) for t in range(T)])


class Labelling:
    """A scripted policy that keeps the noise-free label of every action it takes (the same
    decision, so the labels equal :func:`_clean_actions` of the episode without deciding each
    state twice)."""

    def __init__(self, policy):
        self.policy, self.labels = policy, []

    def __call__(self, obs, rng=None):
        action, label = self.policy.act_and_label(obs, rng=rng)
        self.labels.append(label)
        return action


def collect_shard(shard: dict) -> dict[str, list[StoredDemo]]:
    """Worker: ``shard["count"]`` successful demonstrations of one layout."""
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    rng = np.random.default_rng(shard["seed"])
    env = load(shard["layout"], seed=rng)
    policy = ScriptedPolicy.for_env(env, noise_std=shard["noise_std"], rng=rng)
    demos: list[StoredDemo] = []
    attempts = last = 0
    while len(demos) < shard["count"]:
        if attempts >= shard["max_attempts"]:
            raise RuntimeError(
                f"layout {shard['layout']!r}: only {len(demos)} successes in {attempts} "
                f"attempts with noise {shard['noise_std']}; lower the noise or raise "
                "max_attempts_per_demo"
            )
        attempts += 1
        labelled = Labelling(policy)
        ep = run_episode(env, labelled, rng)
        if ep["success"]:
            demos.append(episode_to_demo(
                ep,
                {"seed": shard["seed"], "attempts": attempts - last,
                 "noise_std": shard["noise_std"]},
                clean=np.stack(labelled.labels),
            ))
            last = attempts
    return {task_name(shard["layout"]): demos}


def data_key(cfg: StackingDataConfig) -> dict:
    """What determines the demonstrations of ``cfg`` (``osil.provenance``): its fields (not
    ``workers``, which changes speed only) and the version of the code that collects them (the
    world, the demonstrator, the collection loop, the file layout)."""
    key = {k: v for k, v in config_dict(cfg).items() if k not in ("workers",)}
    key["code"] = code_version("stacking_data")
    return key


def dataset_path(cfg: StackingDataConfig, split: str) -> Path:
    return cache_dir() / FAMILY / config_hash(data_key(cfg)) / f"{split}.h5"


def collection_shards(cfg: StackingDataConfig, split: str) -> list[dict]:
    lays = layouts_for(cfg)
    if split == "train":
        jobs = [(lay, cfg.demos_per_task) for lay in lays["train"]]
    elif split == "heldout":
        jobs = [(lay, cfg.test_demos_per_task) for lay in lays["train"] + lays["test"]]
    else:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return shards_of(cfg, jobs, split)


def shards_of(cfg: StackingDataConfig, jobs: Sequence[tuple[Layout, int]], label: str
              ) -> list[dict]:
    """Collection jobs of ``cfg.demos_per_shard`` demonstrations for ``(layout, total)`` in
    ``jobs``, each seeded by ``(cfg.seed, label, layout, first index)``: what a killed
    collection resumes from."""
    shards = []
    for lay, total in jobs:
        for start in range(0, total, cfg.demos_per_shard):
            count = min(cfg.demos_per_shard, total - start)
            shards.append({
                "layout": str(lay), "count": count, "noise_std": cfg.noise_std,
                "max_attempts": cfg.max_attempts_per_demo * count,
                "seed": seed_for(cfg.seed, label, str(lay), start),
            })
    return shards


def get_dataset(cfg: StackingDataConfig, split: str, progress: bool = True) -> Path:
    """Path of the ``split`` demonstration file for ``cfg``, collected (or resumed) if needed."""
    path = dataset_path(cfg, split)
    lays = layouts_for(cfg)
    all_lays = lays["train"] + (lays["test"] if split == "heldout" else [])
    return collect_sharded(
        path, collection_shards(cfg, split), collect_shard, family=FAMILY,
        env_kwargs={"options": {}}, config={**config_dict(cfg), "split": split},
        config_hash=config_hash(data_key(cfg)),
        task_attrs={task_name(lay): {"layout": str(lay), "stages": lay.num_stages,
                                     "blocks": lay.num_blocks} for lay in all_lays},
        workers=cfg.workers, progress=progress,
    )


def load_dataset(cfg: StackingDataConfig, split: str, progress: bool = True,
                 obs_keys: Sequence[str] | None = None, extras: Sequence[str] | None = None):
    """``{task: [StoredDemo]}`` of the ``split`` file (collected first if needed); ``obs_keys`` /
    ``extras``: only these (None: all; :data:`DEMO_OBS_KEYS` / :data:`DEMO_EXTRAS`
    are what the policies read)."""
    return DemoFile(get_dataset(cfg, split, progress), family=FAMILY).load_all(obs_keys, extras)


def dataset_statistics(demos: dict[str, list[StoredDemo]]) -> pd.DataFrame:
    """Per number of stages: layouts, demonstrations, steps per demo, attempts per success."""
    rows = []
    for task, ds in demos.items():
        lay = layout_of(task)
        for d in ds:
            rows.append({"stages": lay.num_stages, "task": task, "blocks": lay.num_blocks,
                         "steps": d.num_steps, "attempts": d.attrs.get("attempts", 1)})
    df = pd.DataFrame(rows)
    return df.groupby("stages").agg(
        layouts=("task", "nunique"), demonstrations=("task", "size"),
        blocks_mean=("blocks", "mean"), steps_mean=("steps", "mean"),
        steps_max=("steps", "max"), attempts_per_demo=("attempts", "mean"),
    )


# -------------------------------------------------------------- demonstrator evaluation

def _demonstrator_job(job: dict) -> list[dict]:
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    rng = np.random.default_rng(job["seed"])
    env = load(job["layout"], seed=rng)
    policy = ScriptedPolicy.for_env(env, noise_std=job["noise_std"], rng=rng)
    lay = Layout.parse(job["layout"])
    rows = []
    for _ in range(job["episodes"]):
        ep = run_episode(env, policy, rng)
        rows.append({"layout": job["layout"], "stages": lay.num_stages,
                     "blocks": lay.num_blocks, "outcome": ep["outcome"].value,
                     "success": bool(ep["success"]), "steps": ep["num_steps"],
                     "stages_completed": ep["stages_completed"]})
    return rows


def evaluate_demonstrator(
    cfg: StackingDataConfig, noise_std: float, progress: bool = True
) -> pd.DataFrame:
    """One row per episode of the scripted demonstrator on layouts of 1..max stages.

    For each stage count, ``cfg.demonstrator_episodes`` episodes are spread round-robin over
    that count's layouts of the task set (training and test layouts together).
    """
    ts = task_set(cfg.split_seed)
    pool = sorted(ts["train"] + ts["test"], key=lambda lay: (lay.num_stages, str(lay)))
    jobs = []
    for s in range(1, cfg.demonstrator_max_stages + 1):
        lays = [lay for lay in pool if lay.num_stages == s]
        if cfg.layouts_per_stage:
            lays = lays[: cfg.layouts_per_stage]
        if not lays:
            continue
        per = np.bincount(np.arange(cfg.demonstrator_episodes) % len(lays), minlength=len(lays))
        for lay, k in zip(lays, per):
            if k:
                jobs.append({"layout": str(lay), "episodes": int(k), "noise_std": noise_std,
                             "seed": seed_for(cfg.seed, "demonstrator", str(lay), noise_std)})
    rows = run_jobs(_demonstrator_job, jobs, cfg.workers, progress)
    return pd.DataFrame([r for chunk in rows for r in chunk])


def success_by(df: pd.DataFrame, by: str = "stages") -> pd.DataFrame:
    """Success rate per group with its 95% interval and episode count."""
    rows = []
    for key, g in df.groupby(by):
        rows.append({by: key, **Rate(int(g["success"].sum()), len(g)).as_dict()})
    return pd.DataFrame(rows).set_index(by)


def breakdown_by(df: pd.DataFrame, by: str = "stages") -> pd.DataFrame:
    """Percent of episodes in each outcome class per group (the paper's Tables 7-11)."""
    counts = pd.crosstab(df[by], df["outcome"]).reindex(columns=OUTCOME_ORDER, fill_value=0)
    out = 100 * counts.div(counts.sum(axis=1), axis=0)
    out["episodes"] = counts.sum(axis=1)
    return out
