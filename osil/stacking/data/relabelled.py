"""Demonstrations of the relabellings of one layout (Table 6, appendix Figure 4): the 24
relabellings of ``abcd`` (the training split holds ``abcd`` alone of its class), collected
with the data config's demonstrator and noise from seeds of their own."""

from __future__ import annotations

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
    policy_view,
    task_name,
)
from osil.stacking.world.layouts import Layout

# The task whose relabellings Table 6 evaluates (a 4-block tower, 3 stages; always a training
# task, ``layouts.FORCED_TRAIN``).
RELABEL_LAYOUT = "abcd"


def relabellings(layout: str = RELABEL_LAYOUT) -> list[Layout]:
    """Every relabelling of ``layout`` (itself included; 24 for ``abcd``), sorted."""
    return Layout.parse(layout).permutations()


def relabelling_split(cfg: StackingConfig, layout: str = RELABEL_LAYOUT) -> dict[str, str]:
    """Where each relabelling of ``layout`` is among ``cfg``'s tasks: ``"train"``, ``"test"``
    or ``"unseen"`` (Table 6 wants ``layout`` trained and every other relabelling unseen)."""
    split_of = splits.split_of(cfg)
    return {str(lay): split_of.get(task_name(lay), "unseen") for lay in relabellings(layout)}


def _relabel_key(dcfg, layout: str, demos_per_task: int) -> dict:
    # the data's key, what is collected, and this module's code (its shards' seeds)
    return {"data": data_key(dcfg), "relabellings_of": str(Layout.parse(layout)),
            "demos_per_task": int(demos_per_task),
            "code": code_version("stacking_studies_data")}


def _relabel_path(dcfg, layout: str, demos_per_task: int):
    key = _relabel_key(dcfg, layout, demos_per_task)
    return cache_dir() / FAMILY / config_hash(key) / f"relabel_{task_name(layout)}.h5"


def relabelled_demos_path(cfg: StackingConfig, layout: str, demos_per_task: int):
    """Where :func:`relabelled_demos` keeps the demonstrations of ``layout``'s relabellings."""
    return _relabel_path(load_config("stacking_data", cfg.data_scale), layout, demos_per_task)


def relabelled_demos(cfg: StackingConfig, layout: str = RELABEL_LAYOUT,
                     demos_per_task: int = 10, progress: bool = True
                     ) -> dict[str, list[StoredDemo]]:
    """``demos_per_task`` new demonstrations of every relabelling of ``layout``, collected
    (resumably, in a process pool) with the data config's demonstrator and noise, from seeds of
    their own; ``{task: [StoredDemo]}`` with what the policy reads (``policy_view``)."""
    from osil.config import config_dict
    from osil.data.collect import collect_sharded
    from osil.data.hdf5 import DemoFile
    from osil.stacking.data.dataset import collect_shard, shards_of

    if demos_per_task < 1:
        raise ValueError(f"demos_per_task must be >= 1, got {demos_per_task}")
    dcfg = load_config("stacking_data", cfg.data_scale)
    lays = relabellings(layout)
    shards = shards_of(dcfg, [(lay, demos_per_task) for lay in lays], "relabel")
    path = _relabel_path(dcfg, layout, demos_per_task)
    key = _relabel_key(dcfg, layout, demos_per_task)
    collect_sharded(
        path, shards, collect_shard, family=FAMILY, env_kwargs={"options": {}},
        config={**config_dict(dcfg), "split": f"relabel {layout}"}, config_hash=config_hash(key),
        task_attrs={task_name(lay): {"layout": str(lay), "stages": lay.num_stages,
                                     "blocks": lay.num_blocks} for lay in lays},
        workers=dcfg.workers, progress=progress,
    )
    demos = DemoFile(path, family=FAMILY).load_all(DEMO_OBS_KEYS, DEMO_EXTRAS)
    return policy_view(demos)
