"""Held-out demonstrations read lazily: what conditioning and evaluation read of the held-out
split, collected slot by slot where the held-out file is not cached yet (a fresh clone with the
shipped policies collects only what notebook 04 reads)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from osil.config import config_hash, load_config
from osil.data.hdf5 import StoredDemo
from osil.io import cache_dir
from osil.provenance import code_version
from osil.stacking.config import StackingConfig
from osil.stacking.data import splits
from osil.stacking.data.dataset import (
    DEMO_EXTRAS,
    DEMO_OBS_KEYS,
    FAMILY,
    data_key,
    task_name,
)
from osil.stacking.world.layouts import Layout


def load_heldout(cfg: StackingConfig, progress: bool = True, first: bool | None = None
                 ) -> splits.StackingData:
    """``cfg``'s data with only the held-out demonstrations (what conditioning and evaluation
    read; ``train`` is empty).

    Where the held-out file is cached (notebook 01 ran), it is read whole. Otherwise (``first``
    None) or with ``first=True`` nothing is collected yet: each task's demonstrations are a
    :class:`HeldoutDemos`, which collects the first slots a study reads when it first reads
    them, exactly as the held-out file has them (tested). :func:`prefetch_heldout` collects
    what a study will read in one parallel pass first: a fresh clone with shipped policies
    then collects the slots notebook 04 reads (about a fifth of the held-out split) instead of
    the whole split. ``first=False``: collect (or read) the whole file."""
    from osil.stacking.data.dataset import dataset_path, load_dataset

    dcfg = load_config("stacking_data", cfg.data_scale)
    split_of = splits.split_of(cfg, dcfg)
    if first is None:
        first = not dataset_path(dcfg, "heldout").exists()
    if first:
        total = _heldout_counts(dcfg)
        held = {t: HeldoutDemos(dcfg, t, total[t]) for t in split_of}
    else:
        held = load_dataset(dcfg, "heldout", progress, obs_keys=DEMO_OBS_KEYS,
                            extras=DEMO_EXTRAS)
    return splits.StackingData({}, {t: d for t, d in held.items() if t in split_of}, split_of,
                               dcfg, splits.data_identity(cfg, dcfg))


def _heldout_counts(dcfg) -> dict[str, int]:
    from osil.stacking.data.dataset import collection_shards

    out: dict[str, int] = {}
    for shard in collection_shards(dcfg, "heldout"):
        t = task_name(shard["layout"])
        out[t] = out.get(t, 0) + shard["count"]
    return out


def heldout_first_path(dcfg, first: Mapping[str, int]) -> tuple[Path, str]:
    """Where :func:`collect_heldout_first` keeps the first ``first[task]`` held-out slots, and
    the hash of its key: the data's key, the slots and this module's code (which shards it
    collects, and how)."""
    data = data_key(dcfg)
    key = {"data": data, "heldout_first": {t: int(n) for t, n in sorted(first.items())},
           "code": code_version("stacking_studies_data")}
    return (cache_dir() / FAMILY / config_hash(data) / "heldout_first"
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
    from osil.stacking.data.dataset import collect_shard, collection_shards

    total = _heldout_counts(dcfg)
    bad = {t: n for t, n in first.items() if t not in total or not 1 <= int(n) <= total[t]}
    if bad:
        raise ValueError(f"held-out slots asked for that the data config has not: {bad} (each "
                         f"task has {dcfg.test_demos_per_task}; tasks: {sorted(total)[:6]} ...)")
    shards, start_of = [], {}
    for shard in collection_shards(dcfg, "heldout"):
        t = task_name(shard["layout"])
        start = start_of.get(t, 0)
        start_of[t] = start + shard["count"]
        want = int(first.get(t, 0)) - start
        if want > 0:  # the shard's seed and attempt bound, fewer successes
            shards.append({**shard, "count": min(want, shard["count"])})
    # longest layouts first, so that no long shard starts last (a task's shards keep their order)
    shards.sort(key=lambda sh: -Layout.parse(sh["layout"]).num_stages)
    path, key = heldout_first_path(dcfg, first)
    lays = {task_name(sh["layout"]): Layout.parse(sh["layout"]) for sh in shards}
    collect_sharded(
        path, shards, collect_shard, family=FAMILY, env_kwargs={"options": {}},
        config={**config_dict(dcfg), "split": "heldout (first slots)"}, config_hash=key,
        task_attrs={t: {"layout": str(lay), "stages": lay.num_stages, "blocks": lay.num_blocks}
                    for t, lay in lays.items()},
        workers=dcfg.workers, progress=progress,
    )
    return DemoFile(path, family=FAMILY).load_all(DEMO_OBS_KEYS, DEMO_EXTRAS)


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


def prefetch_heldout(data: splits.StackingData, first: Mapping[str, int], progress: bool = True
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
