"""One stacking run: its config, its data config, its task split, its cache key and its folder,
derived once (:meth:`Run.of`) and passed down to training, evaluation and the reports.

Caching (the rule of :mod:`osil.provenance`): a run's files live in
``cache_dir()/stacking/policies/<hash>/`` where the hash (:attr:`Run.key`) covers the
training-relevant config fields, the data's key (its config and code version) and the version of
the learning code (and, for a data-parallel run of N > 1 processes under torchrun, N and the
version of :mod:`osil.distributed`: docs/distributed_training.md). In that folder:

* ``<conditioning>_<head>_round0.pt`` (BC) and ``<conditioning>_<head>_round<r>_lab<hash>.pt``
  (DAgger round r >= 1; the hash is that of the labeller and the round fields: ``dagger_beta``,
  rollouts per task, iterations per round, :meth:`Run.labeller_tag`) are
  :class:`osil.train.Trainer` checkpoints (resume exactly; their history holds the stage-wise
  and learning-curve points);
* ``<...>_round<r>_lab<hash>_by<digest>_rollouts.pkl``: the labelled DAgger rollouts of round r,
  named by the digest of the weights that rolled out (:meth:`Run.rollouts_path`);
* ``eval_<method>_<hash>.pkl``: an evaluation, keyed by the weights' digest, the ensemble and
  the episode count (:meth:`Run.evaluation_path`).

While an evaluation or a round's rollouts run, their finished parts wait in ``<file>.parts/``
(a killed run resumes from them; removed once the file is written). Pickles and checkpoints
carry a digest checked on load (``osil.io``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from osil import distributed
from osil.config import config_dict, config_hash, load_config
from osil.io import cache_dir
from osil.nn import scoring
from osil.provenance import code_version, fingerprint, state_digest
from osil.stacking.config import StackingConfig, StackingDataConfig
from osil.stacking.data import dataset, splits
from osil.stacking.learning.evaluation import NetSpec
from osil.stacking.learning.network import StackingNetConfig
from osil.stacking.methods import METHODS, check_method
from osil.stacking.world import demonstrator

FAMILY = "stacking"
# The config fields that change what a run trains, rolls out or evaluates (the rest change only
# speed: worker counts, batch sizes of the lockstep runner, progress output).
TRAIN_FIELDS = ("D", "heads", "hidden", "action_head", "bins", "dropout_p",
                "max_frames_per_stage", "batch_tasks", "batch_grouping", "pairs_per_demo",
                "bc_iterations", "iterations_per_epoch", "stagewise_every_epochs",
                "stagewise_episodes", "probe_every_epochs", "probe_episodes_per_cell",
                "stagewise_episodes_per_stage", "eval_steps_per_stage", "freeze_stop_steps",
                "ensemble",
                "pos_scale", "robot_scale",
                "grip_loss", "grip_switch_weight", "attention_init_scale", "max_stages", "seed")
# The fields that only the DAgger rounds read: they name the rounds' files
# (:meth:`Run.labeller_tag`), not the run's folder, so that a change reruns the rounds but keeps
# the BC pre-training.
ROUND_FIELDS = ("dagger_beta", "dagger_episodes_per_task", "dagger_iterations")


def training_device() -> str:
    """Where training runs: CUDA when present (as :class:`osil.train.Trainer` picks), else the
    CPU."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def distributed_code() -> str:
    """Fingerprint of :mod:`osil.distributed`'s source. It enters the key of the runs that use
    it (world size > 1), not ``provenance.CODE``, where editing it would move the keys of
    one-process runs, which never train with it (refused once the file changed after this
    process imported osil, as every keyed source is)."""
    return fingerprint("osil.distributed")[:16]


def _keyed_fields(cfg: StackingConfig) -> dict:
    fields = config_dict(cfg)
    # torch_threads: a reduction's float rounding depends on how many threads split it
    return {k: fields[k] for k in (*TRAIN_FIELDS, "ema_decay", "torch_threads")}


def run_key(cfg: StackingConfig, data_config: StackingDataConfig | None = None) -> dict:
    """What determines a run's checkpoints, rollouts and evaluations (``osil.provenance``): the
    training fields, the data's key (its config and code) and the learning code's version."""
    data_config = data_config or load_config("stacking_data", cfg.data_scale)
    # the device: CUDA kernels round differently from CPU ones; the attention scoring's
    # implementation on the CPU (the C++ kernel or its torch-ops fallback) likewise
    key = {"train": _keyed_fields(cfg), "device": training_device(),
           "scoring": scoring.implementation(),
           "data": dataset.data_key(data_config),
           "code": code_version("stacking_policy")}
    world = distributed.world_size()
    if world > 1:  # another float summation order, and the code that splits the batch
        key["distributed"] = {"world_size": world, "code": distributed_code()}
    return key


def config_of(cfg: StackingConfig | Run) -> StackingConfig:
    """The config of ``cfg`` (a config or a :class:`Run`), without building a run."""
    return cfg.cfg if isinstance(cfg, Run) else cfg


@dataclass(frozen=True)
class Run:
    """A stacking run: everything its files are named by, computed once.

    Build it with :meth:`Run.of` (a config) and hand it down; every public entry point of
    :mod:`osil.stacking.learning` takes a config or a ``Run``. A ``Run`` describes the process
    that built it (its device, its world size, its code): build a new one in a new process.
    """

    cfg: StackingConfig
    data_config: StackingDataConfig
    split_of: Mapping[str, str]  # task -> "train" | "test", the tasks the run reads
    key: dict  # :func:`run_key`
    dir: Path  # cache_dir()/stacking/policies/<hash of key>

    @classmethod
    def of(cls, cfg: StackingConfig | Run) -> Run:
        """The run of ``cfg`` (a ``Run`` is returned as it is)."""
        if isinstance(cfg, Run):
            return cfg
        if not isinstance(cfg, StackingConfig):
            raise TypeError(f"expected a StackingConfig (load_config('stacking', scale)) or a "
                            f"Run, got {type(cfg).__name__}")
        data_config = load_config("stacking_data", cfg.data_scale)
        key = run_key(cfg, data_config)
        return cls(cfg, data_config, splits.split_of(cfg, data_config), key,
                   cache_dir() / FAMILY / "policies" / config_hash(key))

    def with_config(self, **changes) -> Run:
        """This run with config fields that no key holds changed (worker counts): the same
        folder and files."""
        cfg = dataclasses.replace(self.cfg, **changes)
        if (_keyed_fields(cfg) != self.key["train"] or cfg.data_scale != self.cfg.data_scale
                or any(getattr(cfg, k) != getattr(self.cfg, k) for k in ROUND_FIELDS)):
            raise ValueError(f"{sorted(changes)} change the run's key: build Run.of(cfg)")
        return dataclasses.replace(self, cfg=cfg)

    def folder(self) -> Path:
        """:attr:`dir`, created on first use."""
        self.dir.mkdir(parents=True, exist_ok=True)
        return self.dir

    # ------------------------------------------------------------------ methods and files

    def net_config(self, method: str) -> StackingNetConfig:
        """The network of ``method`` under this run's config."""
        check_method(method)
        cfg = self.cfg
        return StackingNetConfig(
            D=cfg.D, heads=cfg.heads, nbr_heads=cfg.heads, hidden=tuple(cfg.hidden),
            action_head=METHODS[method].get("action_head", cfg.action_head),
            bins=tuple(cfg.bins), dropout_p=cfg.dropout_p,
            max_frames_per_stage=cfg.max_frames_per_stage,
            conditioning=METHODS[method]["conditioning"], pos_scale=cfg.pos_scale,
            grip_loss=cfg.grip_loss, grip_switch_weight=cfg.grip_switch_weight,
            attention_init_scale=cfg.attention_init_scale, robot_scale=tuple(cfg.robot_scale),
        )

    def rounds_of(self, method: str) -> int:
        """DAgger rounds of ``method`` (0 for a BC method)."""
        return self.cfg.dagger_rounds if METHODS[check_method(method)]["dagger"] else 0

    def model_meta(self, method: str, round_: int) -> dict:
        """What a checkpoint of ``method``'s round ``round_`` must say it holds."""
        nc = self.net_config(method)
        return {"architecture": "StackingPolicyNet", "conditioning": nc.conditioning,
                "net_config": config_dict(nc), "round": round_}

    def stem(self, method: str) -> str:
        """File stem shared by the methods that share a training run (``bc`` and ``dagger``)."""
        nc = self.net_config(method)
        return f"{nc.conditioning}_{nc.action_head}"

    def labeller_tag(self) -> str:
        """Short hash of how DAgger labels, rolls out and retrains (``LABEL_PARAMS`` and
        :data:`ROUND_FIELDS`: the mixture, rollouts per task, iterations per round): names the
        files of DAgger rounds, so that changing any reruns the rounds but keeps the BC
        pre-training."""
        key: dict = dataclasses.asdict(demonstrator.LABEL_PARAMS)
        key.update({k: getattr(self.cfg, k) for k in ROUND_FIELDS})
        return config_hash(key)[:8]

    def round_stem(self, method: str, round_: int) -> str:
        base = f"{self.stem(method)}_round{round_}"
        return base if round_ == 0 else f"{base}_lab{self.labeller_tag()}"

    def checkpoint_path(self, method: str, round_: int) -> Path:
        return self.folder() / f"{self.round_stem(method, round_)}.pt"

    def rollouts_path(self, method: str, round_: int, policy) -> Path:
        """Round ``round_``'s labelled rollouts, named by the weights that rolled out
        (:func:`osil.provenance.state_digest` of ``policy``, the previous round's acting
        network)."""
        digest = state_digest(policy)[:12]
        return self.folder() / f"{self.round_stem(method, round_)}_by{digest}_rollouts.pkl"

    def evaluation_path(self, method: str, spec, episodes: int | dict) -> Path:
        """The cached evaluation of ``spec`` (a :class:`~.evaluation.NetSpec`: its weights'
        digest, ensemble size and seed; or a scripted spec) on ``episodes`` episodes per task
        (one count, or one per task), in this run's folder (whose key holds the data and the
        code)."""
        if isinstance(episodes, dict) and len(set(episodes.values())) == 1:
            episodes = next(iter(episodes.values()))  # one count for all: the key of an int
        key = {"method": method, "episodes": episodes, "seed": self.cfg.seed}
        if isinstance(spec, NetSpec):  # the weights and the preprocessing / head around them
            key.update(weights=state_digest(spec.state), copies=spec.copies,
                       ensemble_seed=spec.seed, net=repr(spec.config))
        else:
            key["spec"] = repr(spec)
        return self.folder() / f"eval_{method}_{config_hash(key)}.pkl"
