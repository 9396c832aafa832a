"""Block stacking end to end (what notebook 03 calls): train the BC / DAgger / Snapshot /
Final-state policies, evaluate them and the scripted Demo policy, compare with the paper.

Methods (section 5): ``bc`` = full demonstration (temporal dropout), behavioural cloning;
``dagger`` = full, DAgger; ``snapshot`` = stage-end frames, DAgger; ``final_state`` = last frame,
DAgger (all four with ``StackingConfig.action_head``); ``bc_discrete`` / ``dagger_discrete`` and
``bc_continuous`` / ``dagger_continuous`` = ``bc`` / ``dagger`` with the discretised cross-entropy
head / the l2 head whatever ``action_head`` says (the head comparison, :func:`head_comparison`;
each pair shares its BC pre-training, and the pair of the default head shares ``bc``'s files);
``snapshot_bc`` / ``final_state_bc`` = the BC pre-training of ``snapshot`` / ``final_state`` (their
round 0, evaluated as a policy of its own: what DAgger changed).
Every DAgger variant starts from BC pre-training with its own conditioning (``round 0``; ``bc``
and ``dagger`` share it), then runs ``dagger_rounds`` rounds. ``train_workers > 1`` trains the
methods in that many processes side by side (one BC pre-training stays in one process).

Caching (the rule of :mod:`osil.provenance`): a run's files live in
``cache_dir()/stacking/policies/<hash>/`` where the hash (:func:`run_key`) covers the
training-relevant config fields, the data's key (its config and code version) and the version of
the learning code (and, for a data-parallel run of N > 1 processes under torchrun, N and the
version of :mod:`osil.distributed`: docs/distributed_training.md);
``<conditioning>_<head>_round0.pt`` (BC) and ``<conditioning>_<head>_round<r>_lab<hash>.pt``
(DAgger round r >= 1; the hash is that of the labeller and ``dagger_beta``,
:func:`labeller_tag`) are :class:`osil.train.Trainer` checkpoints (resume exactly; their history
holds the stage-wise points), ``<...>_round<r>_lab<hash>_by<digest>_rollouts.pkl`` the labelled
DAgger rollouts of round r, named by the digest of the weights that rolled out
(:func:`rollouts_path`), and ``eval_<method>_<hash>.pkl`` an evaluation, keyed by the weights'
digest, the ensemble and the episode count (:func:`evaluation_path`); while an evaluation or a
round's rollouts run, their finished parts wait in ``<file>.parts/`` (a killed run resumes from
them; removed once the file is written). Pickles and checkpoints carry a digest checked on load
(``osil.io``). A checkpoint of another architecture or variant is refused with
:class:`osil.train.CheckpointError`.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from osil.config import StackingConfig, config_dict, config_hash, load_config
from osil.executor import spawn_context
from osil.io import cache_dir, load_pickle, save_pickle
from osil.nn import set_torch_threads
from osil.provenance import code_version, source_fingerprint, state_digest
from osil.stacking import dagger as DG
from osil.stacking import evaluation as EV
from osil.stacking.dataset import data_key, layouts_for, load_dataset, seed_for, task_name
from osil.stacking.methods import METHODS, PRETTY
from osil.stacking.network import Demo, Observation, StackingNetConfig, StackingPolicyNet
from osil.stacking.policy import (
    DEMO_EXTRAS,
    DEMO_OBS_KEYS,
    PairSampler,
    TrainBatch,
    build_net,
    loss_fn,
    make_batch_fn,
    policy_view,
)
from osil.train import Trainer, load_checkpoint

FAMILY = "stacking"
_TRAIN_FIELDS = ("D", "heads", "hidden", "action_head", "bins", "dropout_p",
                 "max_frames_per_stage", "batch_tasks", "batch_grouping", "pairs_per_demo",
                 "bc_iterations", "dagger_episodes_per_task", "dagger_iterations",
                 "iterations_per_epoch", "stagewise_every_epochs", "stagewise_episodes",
                 "stagewise_episodes_per_stage", "eval_steps_per_stage", "ensemble",
                 "pos_scale", "robot_scale",
                 "grip_loss", "grip_switch_weight", "attention_init_scale", "max_stages", "seed")


# ------------------------------------------------------------------------------ data

@dataclass
class StackingData:
    train: dict  # {task: [Demo]} training demonstrations (training layouts)
    heldout: dict  # {task: [Demo]} held-out demonstrations (training and test layouts)
    split_of: dict  # task -> "train" | "test"
    data_config: object
    key: dict = field(default_factory=dict)  # what load_data read (:func:`data_identity`)


def task_layouts(cfg: StackingConfig) -> dict[str, list]:
    """``{"train": [...], "test": [...]}``: the layouts of ``cfg``'s data that ``cfg`` trains
    and evaluates on (at most ``max_stages`` stages)."""
    lays = layouts_for(load_config("stacking_data", cfg.data_scale))
    return {split: [lay for lay in ls if cfg.max_stages is None
                    or len(lay.stages) <= cfg.max_stages] for split, ls in lays.items()}


def _split_of(cfg: StackingConfig) -> dict[str, str]:
    lays = task_layouts(cfg)
    split_of = {task_name(lay): "train" for lay in lays["train"]}
    split_of.update({task_name(lay): "test" for lay in lays["test"]})
    return split_of


def data_identity(cfg: StackingConfig) -> dict:
    """What :func:`load_data` reads for ``cfg``: the dataset's key and the tasks kept."""
    dcfg = load_config("stacking_data", cfg.data_scale)
    return {"data": data_key(dcfg), "tasks": sorted(_split_of(cfg))}


def _check_data(cfg: StackingConfig, data: StackingData) -> None:
    """The caches of training and evaluation are keyed by ``cfg``'s data (:func:`run_key`):
    refuse data that is not what :func:`load_data` gives for ``cfg``."""
    if data.key != data_identity(cfg):
        raise ValueError(
            "this data is not the dataset of the config (its data_scale / max_stages, or built "
            "by hand): training and evaluation results are cached under the config's data, so "
            "pass X.load_data(cfg), or train with osil.train.Trainer directly")


def load_data(cfg: StackingConfig, progress: bool = True) -> StackingData:
    dcfg = load_config("stacking_data", cfg.data_scale)
    split_of = _split_of(cfg)
    if not split_of:
        raise ValueError(f"max_stages={cfg.max_stages} leaves no task of the {cfg.data_scale!r} "
                         "data: raise it or set None")
    # only what the policies read (policy.DEMO_OBS_KEYS / DEMO_EXTRAS): the full records
    # (positions, quaternions) stay on disk; ~2.6x less memory per step at 8 blocks
    train, heldout = (load_dataset(dcfg, split, progress, obs_keys=DEMO_OBS_KEYS,
                                   extras=DEMO_EXTRAS) for split in ("train", "heldout"))
    return StackingData({t: d for t, d in train.items() if t in split_of},
                        {t: d for t, d in heldout.items() if t in split_of}, split_of, dcfg,
                        data_identity(cfg))


# ------------------------------------------------------------------------------ training

def net_config(cfg: StackingConfig, method: str) -> StackingNetConfig:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: choose one of {list(METHODS)}")
    return StackingNetConfig(
        D=cfg.D, heads=cfg.heads, nbr_heads=cfg.heads, hidden=tuple(cfg.hidden),
        action_head=METHODS[method].get("action_head", cfg.action_head), bins=tuple(cfg.bins),
        dropout_p=cfg.dropout_p, max_frames_per_stage=cfg.max_frames_per_stage,
        conditioning=METHODS[method]["conditioning"], pos_scale=cfg.pos_scale,
        grip_loss=cfg.grip_loss, grip_switch_weight=cfg.grip_switch_weight,
        attention_init_scale=cfg.attention_init_scale, robot_scale=tuple(cfg.robot_scale),
    )


def run_key(cfg: StackingConfig) -> dict:
    """What determines a run's checkpoints, rollouts and evaluations (``osil.provenance``): the
    training fields, the data's key (its config and code) and the learning code's version."""
    dcfg = load_config("stacking_data", cfg.data_scale)
    fields = config_dict(cfg)
    # torch_threads and the device: a reduction's float rounding depends on how many threads
    # split it, and CUDA kernels round differently from CPU ones
    key = {"train": {k: fields[k] for k in (*_TRAIN_FIELDS, "ema_decay", "torch_threads")},
           "device": training_device(), "data": data_key(dcfg),
           "code": code_version("stacking_policy")}
    world = _dist().world_size()
    if world > 1:  # another float summation order, and the code that splits the batch
        key["distributed"] = {"world_size": world, "code": _distributed_code()}
    return key


def training_device() -> str:
    """Where :func:`train_method` trains: CUDA when present (as :class:`osil.train.Trainer`
    picks), else the CPU."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def run_dir(cfg: StackingConfig) -> Path:
    path = cache_dir() / FAMILY / "policies" / config_hash(run_key(cfg))
    path.mkdir(parents=True, exist_ok=True)
    return path


def model_meta(cfg: StackingConfig, method: str, round_: int) -> dict:
    nc = net_config(cfg, method)
    return {"architecture": "StackingPolicyNet", "conditioning": nc.conditioning,
            "net_config": config_dict(nc), "round": round_}


def _stem(cfg: StackingConfig, method: str) -> str:
    """File stem shared by the methods that share a training run (``bc`` and ``dagger``)."""
    nc = net_config(cfg, method)
    return f"{nc.conditioning}_{nc.action_head}"


def labeller_tag(cfg: StackingConfig) -> str:
    """Short hash of how DAgger labels and rolls out (``LABELLER_PARAMS`` and ``dagger_beta``):
    names the files of DAgger rounds, so that changing either reruns the rounds but keeps the BC
    pre-training."""
    from osil.stacking.demonstrator import LABELLER_PARAMS

    key: dict = dataclasses.asdict(LABELLER_PARAMS)
    if cfg.dagger_beta:
        key["dagger_beta"] = cfg.dagger_beta
    return config_hash(key)[:8]


def _round_stem(cfg: StackingConfig, method: str, round_: int) -> str:
    base = f"{_stem(cfg, method)}_round{round_}"
    return base if round_ == 0 else f"{base}_lab{labeller_tag(cfg)}"


def checkpoint_path(cfg: StackingConfig, method: str, round_: int) -> Path:
    return run_dir(cfg) / f"{_round_stem(cfg, method, round_)}.pt"


def rollouts_path(cfg: StackingConfig, method: str, round_: int, policy) -> Path:
    """Round ``round_``'s labelled rollouts, named by the weights that rolled out
    (:func:`osil.provenance.state_digest` of ``policy``, the previous round's acting network)."""
    digest = state_digest(policy)[:12]
    return run_dir(cfg) / f"{_round_stem(cfg, method, round_)}_by{digest}_rollouts.pkl"


def evaluation_path(cfg: StackingConfig, method: str, spec, episodes: int | dict) -> Path:
    """The cached evaluation of ``spec`` (a :class:`~osil.stacking.evaluation.NetSpec`: its
    weights' digest, ensemble size and seed; or a scripted spec) on ``episodes`` episodes per
    task (one count, or one per task), in :func:`run_dir` (whose key holds the data and the
    code)."""
    if isinstance(episodes, dict) and len(set(episodes.values())) == 1:
        episodes = next(iter(episodes.values()))  # one count for all: the key of an int
    key = {"method": method, "episodes": episodes, "seed": cfg.seed}
    if isinstance(spec, EV.NetSpec):  # the weights and the preprocessing / head around them
        key.update(weights=state_digest(spec.state), copies=spec.copies, ensemble_seed=spec.seed,
                   net=repr(spec.config))
    else:
        key["spec"] = repr(spec)
    return run_dir(cfg) / f"eval_{method}_{config_hash(key)}.pkl"


def rounds_of(cfg: StackingConfig, method: str) -> int:
    return cfg.dagger_rounds if METHODS[method]["dagger"] else 0


# ------------------------------------------------------------------------------ distributed

def _dist():
    """:mod:`osil.distributed`. Its source enters the key of the runs that use it
    (:func:`run_key` with ``world_size`` > 1), not ``provenance.CODE`` (it is declared in
    ``provenance.NEUTRAL``), where editing it would move the keys of one-process runs, which
    never train with it."""
    from osil import distributed

    return distributed


@functools.lru_cache(maxsize=None)
def _distributed_code() -> str:
    """Fingerprint of :mod:`osil.distributed`'s source (refused once the file changed after
    this process imported osil, as ``osil.provenance`` refuses the modules it keys)."""
    import os

    import osil
    from osil.provenance import SourceChangedError

    path = _dist().__file__
    if os.path.getmtime(path) > osil.IMPORTED_AT:
        raise SourceChangedError(f"{path} changed after this process imported osil: restart "
                                 "the process so that the cache keys describe the code that runs")
    return source_fingerprint(Path(path).read_text())[:16]


def check_world_size(cfg: StackingConfig, world: int) -> None:
    """Each rank takes ``batch_tasks / world`` demonstrations of every batch: refuse a batch
    that does not split evenly."""
    if cfg.batch_tasks % world:
        raise ValueError(
            f"batch_tasks={cfg.batch_tasks} does not split over {world} processes: each takes "
            f"an equal share of a batch's demonstrations, so choose batch_tasks divisible by "
            f"the number of processes (--nproc-per-node x nodes)")


@dataclass
class TrainShard:
    """One rank's part of a :class:`~osil.stacking.policy.TrainBatch`; ``skip``: the temporal
    dropout draws of the demonstrations before it (:func:`shard_loss_fn`)."""

    batch: TrainBatch
    skip: int


def split_batch(batch: TrainBatch, rank: int, world: int) -> TrainShard:
    """Rank ``rank``'s share of ``batch``: demonstrations ``[rank * B / world, (rank + 1) * B /
    world)`` and the observation-action pairs conditioned on them, padded as in the whole batch
    (frames and blocks), so that each pair sees what it sees in one process."""
    d = batch.demo
    B, T = d.mask.shape
    if B % world:
        raise ValueError(f"a batch of {B} demonstrations does not split over {world} processes: "
                         "choose batch_tasks divisible by the number of processes")
    lo, hi = rank * B // world, (rank + 1) * B // world
    keep = (batch.demo_index >= lo) & (batch.demo_index < hi)  # (B_obs,)
    part = TrainBatch(
        Demo(d.blocks[lo:hi], d.robot[lo:hi], d.mask[lo:hi], d.block_mask[lo:hi]),
        batch.stage_ends[lo:hi],
        Observation(batch.obs.blocks[keep], batch.obs.robot[keep]),
        batch.demo_index[keep] - lo, batch.target[keep], batch.seed)
    return TrainShard(part, lo * T)


def _loss_weight(model: StackingPolicyNet, target, last_grip):
    """The total sample weight of ``StackingPolicyNet.loss`` (a weighted mean) on a batch: its
    number of samples, or with ``grip_switch_weight`` != 1 the weights of that mean."""
    import torch

    w_switch = model.config.grip_switch_weight
    if w_switch == 1.0:
        return target.shape[0]
    if target.is_floating_point():
        grip = target[:, -1]
    else:  # bin indices: the upper half of the grip bins opens
        grip = target[:, -1].float() - (model.config.bins[-1] - 1) / 2
    switch = (grip >= 0) != (last_grip.to(grip.device) >= 0)  # (B,)
    return torch.where(switch, w_switch, 1.0).sum()


def shard_loss_fn(model: StackingPolicyNet, shard: TrainShard):
    """``(loss, weight)`` of one rank's shard for :class:`osil.distributed.DistributedTrainer`:
    :func:`osil.stacking.policy.loss_fn` on it, and its total sample weight.

    Temporal dropout draws one row of ``T`` uniform numbers per demonstration, in order, from a
    generator seeded by the batch; the shard skips the draws of the demonstrations before it, so
    each demonstration keeps the frames it keeps in one process (torch's CPU generator makes the
    same numbers whether drawn at once or in pieces: tested)."""
    import torch

    dev = next(model.parameters()).device
    batch = shard.batch.to(dev)
    g = torch.Generator().manual_seed(batch.seed)  # CPU generator: device-independent frames
    if shard.skip:
        torch.rand(shard.skip, generator=g)
    out = model(batch.demo, batch.obs, batch.demo_index, generator=g,
                stage_ends=batch.stage_ends)
    last_grip = batch.obs.robot[:, 1]
    return (model.loss(out, batch.target, last_grip=last_grip),
            _loss_weight(model, batch.target, last_grip))


def _cached_on_main(path: Path, fn):
    """:func:`_cached` on rank 0 only; the other ranks wait, then read rank 0's file."""
    D = _dist()
    if not D.is_distributed():
        return _cached(path, fn)
    out = _cached(path, fn) if D.is_main() else None
    D.barrier()
    if D.is_main():
        return out
    if not path.exists():
        raise RuntimeError(f"rank {D.rank()} cannot see {path}, which rank 0 wrote: "
                           "OSIL_CACHE_DIR must be storage shared by every node")
    return load_pickle(path)


@dataclass
class TrainResult:
    method: str
    net: StackingPolicyNet
    history: pd.DataFrame  # all rounds, ``iteration`` cumulative, column ``round``
    dagger_rows: list = field(default_factory=list)  # rollout outcomes per round
    train_seconds: float = 0.0


def train_method(
    cfg: StackingConfig,
    method: str,
    data: StackingData | None = None,
    callbacks_for: Callable[[str, int], Sequence] | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume, or load) ``method``: BC pre-training, then its DAgger rounds.

    Under ``torchrun`` (``WORLD_SIZE`` > 1; :mod:`osil.stacking.train` is the launcher) every
    round trains with :class:`osil.distributed.DistributedTrainer`: each rank takes
    ``batch_tasks / WORLD_SIZE`` demonstrations of every batch (:func:`split_batch`), with the
    loss normalised over the whole batch (:func:`shard_loss_fn`). Rank 0 alone collects missing
    data, rolls out DAgger's policies and runs the callbacks (the stage-wise evaluation); the
    other ranks wait and read its files. The run's files live under a key of their own
    (:func:`run_key` holds the world size)."""
    set_torch_threads(cfg.torch_threads)
    D = _dist()
    D.init_from_env()
    world = D.world_size()
    if world > 1:
        check_world_size(cfg, world)
    # rank 0 collects missing data; the others then read its files
    data = data or D.main_first(lambda: load_data(cfg, progress and D.is_main()))
    _check_data(cfg, data)
    nc = net_config(cfg, method)
    cond = _stem(cfg, method) if nc.action_head != "continuous" else nc.conditioning  # seeds
    extra: dict = {}
    histories, dagger_rows = [], []
    offset, seconds = 0, 0.0
    prev_payload = None
    net = policy = None  # the network being trained; the one acting (its average with EMA)
    for r in range(rounds_of(cfg, method) + 1):
        if r > 0:  # DAgger: roll out the previous round's policy, label, aggregate
            rpath = rollouts_path(cfg, method, r, policy)
            # rank 0 rolls out; the other ranks read its file
            new, rows = _cached_on_main(rpath, lambda parts, policy=policy, r=r: (
                DG.collect_rollouts(
                    policy, data.train, cfg.dagger_episodes_per_task,
                    seed_for(cfg.seed, cond, r), bins=data.data_config.bins,
                    copies=cfg.ensemble, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
                    expert_beta=cfg.dagger_beta ** r, parts_dir=parts,
                    steps_per_stage=cfg.eval_steps_per_stage)))
            extra = DG.aggregate(extra, policy_view(new))  # the file keeps every observation
            dagger_rows.append(pd.DataFrame(rows).assign(round=r))
        sampler = PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo, extra=extra,
                              grouping=cfg.batch_grouping)
        seed = seed_for(cfg.seed, cond, "round", r)
        if net is None:
            net = build_net(nc, data.train, seed, cfg.batch_tasks, cfg.pairs_per_demo)
        path = checkpoint_path(cfg, method, r)
        iterations = cfg.bc_iterations if r == 0 else cfg.dagger_iterations
        cbs = list(callbacks_for(method, r)) if callbacks_for else []
        if cfg.stagewise_every_epochs and (method != "bc" or r == 0):
            cbs.append(EV.StagewiseCallback(
                data.train, cfg.stagewise_every_epochs, cfg.stagewise_episodes,
                seed_for(cfg.seed, cond, "stagewise", r), copies=cfg.ensemble,
                workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
                per_stage=cfg.stagewise_episodes_per_stage or None,
                steps_per_stage=cfg.eval_steps_per_stage))
        common = dict(seed=seed, device=training_device(), meta=model_meta(cfg, method, r),
                      checkpoint_path=path, iterations_per_epoch=cfg.iterations_per_epoch,
                      checkpoint_every=1, callbacks=cbs, ema_decay=cfg.ema_decay)
        if world > 1:  # callbacks (the stage-wise evaluation) run on rank 0
            trainer = D.DistributedTrainer(net, make_batch_fn(sampler), shard_loss_fn,
                                           split_fn=split_batch, **common)
        else:
            trainer = Trainer(net, make_batch_fn(sampler), loss_fn, **common)
        if trainer.iteration == 0 and prev_payload is not None:
            trainer.model.load_state_dict(prev_payload["model"])  # continue from round r-1
            trainer.optimizer.load_state_dict(prev_payload["optimizer"])
            trainer.reset_ema(prev_payload.get("ema"))  # the average goes on across rounds
        trainer.fit(iterations, progress=progress, desc=f"{method} r{r}")
        prev_payload = trainer.state()
        h = trainer.history.assign(round=r)
        h["iteration"] = h["iteration"] + offset
        histories.append(h)
        offset += iterations
        seconds += trainer.train_seconds
        net, policy = trainer.model, trainer.eval_model  # the next round rolls out policy
        if world > 1:
            D.check_same(state_digest(policy), f"the weights of {method} after round {r}")
    hist = pd.concat(histories, ignore_index=True)
    return TrainResult(method, policy.eval(), hist, dagger_rows, seconds)


def load_policy(cfg: StackingConfig, method: str, path: str | Path | None = None,
                round_: int | None = None) -> StackingPolicyNet:
    """The trained policy of ``method`` (its last round's checkpoint, or ``path`` written for
    ``round_``); CheckpointError when the file belongs to another architecture, variant or
    round."""
    r = rounds_of(cfg, method) if round_ is None else round_
    path = Path(path) if path is not None else checkpoint_path(cfg, method, r)
    payload = load_checkpoint(path, model_meta(cfg, method, r))
    net = StackingPolicyNet(net_config(cfg, method))
    ema = payload.get("ema") if cfg.ema_decay else None
    net.load_state_dict(ema if ema is not None else payload["model"])  # the acting weights
    return net.eval()


# ------------------------------------------------------------------------------ evaluation

def _parts_dir(path: Path) -> Path:
    """Where the parts of ``path``'s episodes are kept until ``path`` is written."""
    return path.with_name(path.name + ".parts")


def _cached(path: Path, fn):
    """``path``'s result, or ``fn(parts_dir)`` saved there (its episodes run in resumable
    parts under ``parts_dir``, removed once the whole result is saved)."""
    if path.exists():
        return load_pickle(path)
    parts = _parts_dir(path)
    result = fn(parts)
    save_pickle(path, result)
    shutil.rmtree(parts, ignore_errors=True)
    return result


def eval_episodes(cfg: StackingConfig, data: StackingData, rounds: bool = False
                  ) -> dict[str, int]:
    """Episodes per task of a final evaluation (``rounds``: of an earlier DAgger round's):
    ``eval_episodes_per_task`` each, raised so that every cell (split x stages) gets
    ``eval_min_episodes_per_cell`` (:func:`osil.stacking.evaluation.episodes_per_cell`)."""
    if rounds:
        per_task = cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task
        per_cell = cfg.round_eval_min_episodes_per_cell
    else:
        per_task, per_cell = cfg.eval_episodes_per_task, cfg.eval_min_episodes_per_cell
    return EV.episodes_per_cell(sorted(data.heldout), per_task, per_cell, data.split_of)


def evaluate_method(cfg: StackingConfig, method: str, net: StackingPolicyNet,
                    data: StackingData, progress: bool = True,
                    episodes: dict[str, int] | None = None) -> pd.DataFrame:
    """Greedy policy (``ensemble`` copies), ``episodes`` per task (default
    :func:`eval_episodes`) of the held-out demonstrations (training and test layouts), one row
    per episode."""
    _check_data(cfg, data)
    episodes = episodes or eval_episodes(cfg, data)
    spec = EV.NetSpec.from_net(net, cfg.ensemble, seed_for(cfg.seed, method, "ensemble"))
    return _cached(evaluation_path(cfg, method, spec, episodes), lambda parts: EV.evaluate(
        spec, data.heldout, episodes, seed_for(cfg.seed, "evaluation"),
        data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
        progress=progress, parts_dir=parts,
        steps_per_stage=cfg.eval_steps_per_stage).assign(method=method))


def evaluate_demo(cfg: StackingConfig, data: StackingData, progress: bool = True
                  ) -> pd.DataFrame:
    """The scripted demonstrator (with the data's injected noise) on the same episodes."""
    _check_data(cfg, data)
    spec = EV.ScriptedSpec(data.data_config.noise_std)
    episodes = eval_episodes(cfg, data)
    return _cached(evaluation_path(cfg, "demo", spec, episodes),
                   lambda parts: EV.evaluate(
        spec, data.heldout, episodes, seed_for(cfg.seed, "evaluation"),
        data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
        progress=progress, parts_dir=parts,
        steps_per_stage=cfg.eval_steps_per_stage).assign(method="demo"))


@dataclass
class Results:
    evaluations: pd.DataFrame  # one row per episode, column ``method`` (incl. "demo")
    trained: dict  # method -> TrainResult
    rounds: pd.DataFrame | None = None  # DAgger methods after every round (:func:`by_round`)


def bc_partner(method: str) -> str | None:
    """The BC method whose policy is ``method``'s round 0 (same conditioning and head)."""
    spec = METHODS[method]
    for m, other in METHODS.items():
        if (not other["dagger"] and other["conditioning"] == spec["conditioning"]
                and other.get("action_head") == spec.get("action_head")):
            return m
    return None


def evaluate_earlier_rounds(cfg: StackingConfig, method: str, data: StackingData,
                            progress: bool = True) -> pd.DataFrame:
    """Evaluations (as :func:`evaluate_method`, ``round_eval_episodes_per_task`` episodes per
    task) of ``method``'s policy after each DAgger round before its last
    (1 .. dagger_rounds - 1), column ``round``; empty for BC methods."""
    n = eval_episodes(cfg, data, rounds=True)
    out = [evaluate_method(cfg, method, load_policy(cfg, method, round_=r), data,
                           progress, episodes=n).assign(round=r)
           for r in range(1, rounds_of(cfg, method))]
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame()


def by_round(cfg: StackingConfig, evals: pd.DataFrame, data: StackingData,
             progress: bool = True) -> pd.DataFrame:
    """Every DAgger method of ``evals`` after every round: round 0 is its BC partner's
    evaluation (the same checkpoint; needs that method in ``evals``), the last round its own,
    the rounds between evaluated (cached) by :func:`evaluate_earlier_rounds` when
    ``eval_dagger_rounds`` is on (else left out). One row per
    episode, columns ``method`` (the DAgger method) and ``round``."""
    parts = []
    for m in evals["method"].unique():
        if m not in METHODS or not METHODS[m]["dagger"]:
            continue
        bc = bc_partner(m)
        if bc in set(evals["method"]):
            parts.append(evals[evals["method"] == bc].assign(method=m, round=0))
        if cfg.eval_dagger_rounds:
            parts.append(evaluate_earlier_rounds(cfg, m, data, progress))
        parts.append(evals[evals["method"] == m].assign(round=rounds_of(cfg, m)))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


_OTHER_HEAD = {"discrete": "continuous", "continuous": "discrete"}


def resolve_methods(cfg: StackingConfig, methods: Sequence[str], verbose: bool = False
                    ) -> list[str]:
    """``methods`` checked, with each head-pinned method (``bc_continuous``, ``dagger_discrete``,
    ...) whose head is ``cfg.action_head`` while its unpinned partner (``bc`` / ``dagger``) is
    listed too swapped for the other head's: the two would be one policy evaluated twice, and a
    list meant as a head comparison (the default) stays one whichever ``action_head`` is set.
    Duplicates are dropped; the order is kept."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}: choose from {list(METHODS)}")
    out: list[str] = []
    for m in methods:
        head = METHODS[m].get("action_head")
        partner = "dagger" if METHODS[m]["dagger"] else "bc"
        if head == cfg.action_head and partner in methods:
            swapped = f"{partner}_{_OTHER_HEAD[head]}"
            if verbose:
                print(f"{m} is {partner} (action_head = {cfg.action_head!r}): comparing with "
                      f"{swapped} instead", flush=True)
            m = swapped
        if m not in out:
            out.append(m)
    return out


def _cost(cfg: StackingConfig, method: str) -> float:
    """Rough relative cost of training + evaluating ``method`` (for balancing processes)."""
    # measured ms per iteration at small (1 thread): full 75, snapshot 70, final_state 69
    per_it = {"full": 1.0, "snapshot": 0.93, "final_state": 0.92}[METHODS[method]["conditioning"]]
    its = cfg.bc_iterations + rounds_of(cfg, method) * (cfg.dagger_iterations
                                                         + 0.3 * cfg.bc_iterations)
    return per_it * its + 0.2 * cfg.bc_iterations  # + evaluation


def training_groups(cfg: StackingConfig, methods: Sequence[str], n: int) -> list[list[str]]:
    """``methods`` split into at most ``n`` groups of similar cost; methods sharing a training
    run (``bc`` and ``dagger``: one BC pre-training) always share a group."""
    runs: dict[str, list[str]] = {}
    for m in methods:
        runs.setdefault(_stem(cfg, m), []).append(m)
    cost = {k: sum(_cost(cfg, m) for m in ms) - (len(ms) - 1) * cfg.bc_iterations
            for k, ms in runs.items()}
    groups: list[list[str]] = [[] for _ in range(max(1, min(n, len(runs))))]
    load = [0.0] * len(groups)
    for k in sorted(runs, key=lambda k: -cost[k]):  # longest first onto the lightest group
        i = int(np.argmin(load))
        groups[i] += sorted(runs[k], key=lambda m: rounds_of(cfg, m))
        load[i] += cost[k]
    return [g for g in groups if g]


def _train_group(cfg: StackingConfig, methods: Sequence[str], log_path: str,
                 not_evaluated: Sequence[str] = ()) -> None:
    """Process body of ``run(train_workers > 1)``: train ``methods`` and evaluate their final
    policies except ``not_evaluated`` (the parent evaluates those, and every earlier DAgger
    round, meanwhile: :func:`_parent_jobs`). Results land in the cache, where the parent finds
    them."""
    import sys

    with open(log_path, "a", buffering=1) as log:
        sys.stdout = sys.stderr = log
        data = load_data(cfg, progress=False)
        for m in methods:
            tr = train_method(cfg, m, data, progress=True)
            if m not in not_evaluated:
                evaluate_method(cfg, m, tr.net, data, progress=True)
            print(f"{m}: done ({tr.train_seconds / 60:.1f} min of training)", flush=True)


def _parent_jobs(cfg: StackingConfig, groups: Sequence[Sequence[str]]) -> list[tuple[str, int]]:
    """The evaluations ``run`` leaves to its own process while the training processes go on,
    as ``(method, round)``: the BC policy of a training run that its process continues with
    DAgger rounds (round 0), and with ``eval_dagger_rounds`` every DAgger method's rounds before
    its last. Each can start once its checkpoint is complete (:func:`_checkpoint_complete`), so
    a training process runs only its training and its final evaluations."""
    jobs = []
    for g in groups:
        for m in g:
            if not METHODS[m]["dagger"] and any(
                    METHODS[o]["dagger"] and _stem(cfg, o) == _stem(cfg, m) for o in g):
                jobs.append((m, 0))
            if cfg.eval_dagger_rounds:
                jobs += [(m, r) for r in range(1, rounds_of(cfg, m))]
    return jobs


def _checkpoint_complete(cfg: StackingConfig, method: str, round_: int) -> bool:
    """Whether round ``round_`` of ``method`` has its checkpoint with all its iterations (a
    checkpoint is written atomically, so a complete one holds the round's final weights)."""
    path = checkpoint_path(cfg, method, round_)
    if not path.exists():
        return False
    want = cfg.bc_iterations if round_ == 0 else cfg.dagger_iterations
    return int(load_checkpoint(path).get("iteration", 0)) >= want


def _run_parent_jobs(cfg: StackingConfig, data: StackingData, jobs, procs, progress: bool,
                     poll_s: float = 5.0) -> None:
    """Run ``jobs`` (:func:`_parent_jobs`) as their checkpoints complete, until every one ran
    and every training process ended; a failed process raises with its log."""
    import time

    pending = list(jobs)
    while True:
        for p, g, log in procs:
            if not p.is_alive() and p.exitcode != 0:
                raise RuntimeError(f"training process for {g} failed (exit code {p.exitcode}); "
                                   f"its log is {log}. Rerun to resume from the last checkpoint.")
        ready = [j for j in pending if _checkpoint_complete(cfg, *j)]
        for m, r in ready:
            episodes = eval_episodes(cfg, data, rounds=r > 0)
            evaluate_method(cfg, m, load_policy(cfg, m, round_=r), data, progress,
                            episodes=episodes)
            pending.remove((m, r))
        alive = any(p.is_alive() for p, _, _ in procs)
        if not pending and not alive:
            return
        if not alive and not ready:
            raise RuntimeError(f"the training processes ended without the checkpoints of "
                               f"{pending}: rerun to resume")
        if not ready:
            time.sleep(poll_s)


def run(cfg: StackingConfig, methods: Sequence[str] | None = None, callbacks_for=None,
        progress: bool = True) -> Results:
    """Train every method of ``cfg.methods`` (cached), evaluate them and the Demo policy.

    With ``cfg.train_workers > 1`` the methods train in that many processes at once
    (:func:`training_groups`; their logs go to ``run_dir(cfg)/train_<i>.log``, and
    ``callbacks_for`` is not called); this process evaluates the Demo policy meanwhile, then
    each BC pre-training whose process goes on with DAgger rounds and the DAgger rounds before
    the last as their checkpoints complete (:func:`_parent_jobs`), and then loads everything
    from the cache. Which process evaluates a policy changes no number.
    """
    methods = resolve_methods(cfg, methods or cfg.methods, progress)
    data = load_data(cfg, progress)
    if cfg.train_workers > 1:
        groups = training_groups(cfg, methods, cfg.train_workers)
        sub = dataclasses.replace(cfg, eval_workers=max(1, cfg.eval_workers // len(groups)))
        jobs = _parent_jobs(cfg, groups)
        parent_evaluates = sorted({m for m, r in jobs if r == 0})
        ctx = spawn_context()  # its processes do not import a calling script (no guard needed)
        procs = []
        for i, g in enumerate(groups):
            log = run_dir(cfg) / f"train_{i}.log"
            p = ctx.Process(target=_train_group, args=(sub, g, str(log), parent_evaluates),
                            daemon=False)
            p.start()
            procs.append((p, g, log))
            if progress:
                print(f"process {i}: {', '.join(g)} (log: {log})", flush=True)
        try:
            evals = [evaluate_demo(sub, data, progress)]
            _run_parent_jobs(sub, data, jobs, procs, progress)
            for p, g, log in procs:
                p.join()
                if p.exitcode != 0:
                    raise RuntimeError(f"training process for {g} failed (exit code "
                                       f"{p.exitcode}); its log is {log}. Rerun to resume "
                                       "from the last checkpoint.")
        finally:
            for p, _, _ in procs:
                if p.is_alive():
                    p.terminate()
    else:
        evals = [evaluate_demo(cfg, data, progress)]
    trained = {}
    for m in methods:
        trained[m] = train_method(cfg, m, data, callbacks_for, progress)
        evals.append(evaluate_method(cfg, m, trained[m].net, data, progress))
    evals = pd.concat(evals, ignore_index=True)
    rounds = by_round(cfg, evals, data, progress)
    return Results(evals, trained, rounds)


# The reports (workload, tables, figures) live in osil.stacking.report, outside the code version of
# the policies' cache key; they stay reachable here.
_REPORT = ("workload", "success_by_stages", "rates_long", "beside_paper", "head_comparison",
           "breakdown_beside_paper", "plot_success_by_stages", "plot_stagewise_curves",
           "success_by_iterations", "plot_success_by_iterations", "compare_methods")


def __getattr__(name):
    if name in _REPORT:
        from osil.stacking import report

        return getattr(report, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "METHODS", "PRETTY", "Results", "StackingData", "TrainResult", "bc_partner", "by_round",
    "checkpoint_path", "evaluate_demo", "evaluate_earlier_rounds", "evaluate_method",
    "data_identity", "eval_episodes", "evaluation_path", "load_data", "load_policy",
    "model_meta", "net_config",
    "rollouts_path", "run", "run_dir", "run_key", "task_layouts", "train_method",
    "training_groups", "training_device", *_REPORT,
]
