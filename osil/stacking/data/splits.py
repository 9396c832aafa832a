"""The data a stacking run reads: the tasks of its config (training and test layouts of at most
``max_stages`` stages) and their training and held-out demonstrations."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from osil.config import load_config
from osil.stacking.config import StackingConfig, StackingDataConfig
from osil.stacking.data.dataset import data_key, layouts_for, load_dataset, task_name


@dataclass
class StackingData:
    train: dict  # {task: [StoredDemo]} training demonstrations (training layouts)
    heldout: dict  # {task: [StoredDemo]} held-out demonstrations (training and test layouts)
    split_of: dict  # task -> "train" | "test"
    data_config: StackingDataConfig
    key: dict = field(default_factory=dict)  # what load_data read (:func:`data_identity`)


def _data_config(cfg: StackingConfig, data_config: StackingDataConfig | None
                 ) -> StackingDataConfig:
    return data_config or load_config("stacking_data", cfg.data_scale)


def task_layouts(cfg: StackingConfig, data_config: StackingDataConfig | None = None
                 ) -> dict[str, list]:
    """``{"train": [...], "test": [...]}``: the layouts of ``cfg``'s data that ``cfg`` trains
    and evaluates on (at most ``max_stages`` stages)."""
    lays = layouts_for(_data_config(cfg, data_config))
    return {split: [lay for lay in ls if cfg.max_stages is None
                    or len(lay.stages) <= cfg.max_stages] for split, ls in lays.items()}


def split_of(cfg: StackingConfig, data_config: StackingDataConfig | None = None
             ) -> dict[str, str]:
    """task -> ``"train"`` | ``"test"`` for every task of :func:`task_layouts`."""
    lays = task_layouts(cfg, data_config)
    out = {task_name(lay): "train" for lay in lays["train"]}
    out.update({task_name(lay): "test" for lay in lays["test"]})
    return out


def data_identity(cfg: StackingConfig, data_config: StackingDataConfig | None = None) -> dict:
    """What :func:`load_data` reads for ``cfg``: the dataset's key and the tasks kept."""
    data_config = _data_config(cfg, data_config)
    return {"data": data_key(data_config), "tasks": sorted(split_of(cfg, data_config))}


def check_data(cfg: StackingConfig, data: StackingData) -> None:
    """The caches of training and evaluation are keyed by ``cfg``'s data: refuse data that is
    not what :func:`load_data` gives for ``cfg``."""
    if data.key != data_identity(cfg, data.data_config):
        raise ValueError(
            "this data is not the dataset of the config (its data_scale / max_stages, or built "
            "by hand): training and evaluation results are cached under the config's data, so "
            "pass load_data(cfg), or train with osil.train.Trainer directly")


def load_data(cfg: StackingConfig, progress: bool = True, *,
              obs_keys: Sequence[str] | None = None, extras: Sequence[str] | None = None,
              data_config: StackingDataConfig | None = None) -> StackingData:
    """The training and held-out demonstrations of ``cfg``'s tasks (collected if missing),
    with only ``obs_keys`` and ``extras`` read from the files (None: all)."""
    data_config = _data_config(cfg, data_config)
    tasks = split_of(cfg, data_config)
    if not tasks:
        raise ValueError(f"max_stages={cfg.max_stages} leaves no task of the {cfg.data_scale!r} "
                         "data: raise it or set None")
    train, heldout = (load_dataset(data_config, split, progress, obs_keys=obs_keys,
                                   extras=extras) for split in ("train", "heldout"))
    return StackingData({t: d for t, d in train.items() if t in tasks},
                        {t: d for t, d in heldout.items() if t in tasks}, tasks, data_config,
                        data_identity(cfg, data_config))
