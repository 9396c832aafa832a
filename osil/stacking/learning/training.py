"""Training a stacking method: BC pre-training, then its DAgger rounds, each round a resumable
:class:`osil.train.Trainer` checkpoint in the run's folder (:class:`~.runs.Run`).

Methods (section 5): ``bc`` = full demonstration (temporal dropout), behavioural cloning;
``dagger`` = full, DAgger; ``snapshot`` = stage-end frames, DAgger; ``final_state`` = last frame,
DAgger (:data:`osil.stacking.methods.METHODS` lists them all, the head comparison's and the BC
pre-trainings evaluated as policies of their own included). Every DAgger variant starts from BC
pre-training with its own conditioning (``round 0``; ``bc`` and ``dagger`` share it), then runs
``dagger_rounds`` rounds. A checkpoint of another architecture or variant is refused with
:class:`osil.train.CheckpointError`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from osil import distributed
from osil.config import seed_for
from osil.io import cached_pickle, load_pickle
from osil.nn import set_torch_threads
from osil.provenance import state_digest
from osil.stacking.config import StackingConfig
from osil.stacking.data import splits
from osil.stacking.data.splits import StackingData, check_data
from osil.stacking.learning import dagger, evaluation, sharding
from osil.stacking.learning.network import StackingPolicyNet
from osil.stacking.learning.policy import (
    DEMO_EXTRAS,
    DEMO_OBS_KEYS,
    PairSampler,
    build_net,
    loss_fn,
    make_batch_fn,
    policy_view,
)
from osil.stacking.learning.runs import Run, training_device
from osil.train import Trainer, load_checkpoint


def load_data(cfg: StackingConfig | Run, progress: bool = True) -> StackingData:
    """The run's training and held-out demonstrations (collected if missing), with only what
    the policies read (``policy.DEMO_OBS_KEYS`` / ``DEMO_EXTRAS``): the full records (positions,
    quaternions) stay on disk, ~2.6x less memory per step at 8 blocks."""
    run = Run.of(cfg)
    return splits.load_data(run.cfg, progress, obs_keys=DEMO_OBS_KEYS, extras=DEMO_EXTRAS,
                            data_config=run.data_config)


def _cached_on_main(path: Path, fn):
    """:func:`osil.io.cached_pickle` on rank 0 only; the other ranks wait, then read rank 0's
    file."""
    if not distributed.is_distributed():
        return cached_pickle(path, fn)
    out = cached_pickle(path, fn) if distributed.is_main() else None
    distributed.barrier()
    if distributed.is_main():
        return out
    if not path.exists():
        raise RuntimeError(f"rank {distributed.rank()} cannot see {path}, which rank 0 wrote: "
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
    cfg: StackingConfig | Run,
    method: str,
    data: StackingData | None = None,
    callbacks_for: Callable[[str, int], Sequence] | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume, or load) ``method``: BC pre-training, then its DAgger rounds.

    Under ``torchrun`` (``WORLD_SIZE`` > 1; :mod:`.train` is the launcher) every
    round trains with :class:`osil.distributed.DistributedTrainer`: each rank takes
    ``batch_tasks / WORLD_SIZE`` demonstrations of every batch (:func:`.sharding.split_batch`),
    with the loss normalised over the whole batch (:func:`.sharding.shard_loss_fn`). Rank 0
    alone collects missing
    data, rolls out DAgger's policies and runs the callbacks (the stage-wise evaluation); the
    other ranks wait and read its files. The run's files live under a key of their own
    (:attr:`.runs.Run.key` holds the world size)."""
    set_torch_threads((cfg.cfg if isinstance(cfg, Run) else cfg).torch_threads)
    distributed.init_from_env()  # before the run's key, which holds the world size
    run = Run.of(cfg)
    cfg = run.cfg
    world = distributed.world_size()
    if world > 1:
        sharding.check_world_size(cfg, world)
    # rank 0 collects missing data; the others then read its files
    data = data or distributed.main_first(lambda: load_data(run, progress
                                                            and distributed.is_main()))
    check_data(cfg, data)
    nc = run.net_config(method)
    cond = run.stem(method) if nc.action_head != "continuous" else nc.conditioning  # seeds
    extra: dict = {}
    histories, dagger_rows = [], []
    offset, seconds = 0, 0.0
    prev_payload = None
    net = policy = None  # the network being trained; the one acting (its average with EMA)
    for r in range(run.rounds_of(method) + 1):
        if r > 0:  # DAgger: roll out the previous round's policy, label, aggregate
            rpath = run.rollouts_path(method, r, policy)
            # rank 0 rolls out; the other ranks read its file
            new, rows = _cached_on_main(rpath, lambda parts, policy=policy, r=r: (
                dagger.collect_rollouts(
                    policy, data.train, cfg.dagger_episodes_per_task,
                    seed_for(cfg.seed, cond, r), copies=cfg.ensemble,
                    workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
                    expert_beta=cfg.dagger_beta ** r, parts_dir=parts,
                    steps_per_stage=cfg.eval_steps_per_stage)))
            extra = dagger.aggregate(extra, policy_view(new))  # the file keeps every observation
            dagger_rows.append(pd.DataFrame(rows).assign(round=r))
        sampler = PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo, extra=extra,
                              grouping=cfg.batch_grouping)
        seed = seed_for(cfg.seed, cond, "round", r)
        if net is None:
            net = build_net(nc, data.train, seed, cfg.batch_tasks, cfg.pairs_per_demo)
        path = run.checkpoint_path(method, r)
        iterations = cfg.bc_iterations if r == 0 else cfg.dagger_iterations
        cbs = list(callbacks_for(method, r)) if callbacks_for else []
        if cfg.stagewise_every_epochs and (method != "bc" or r == 0):
            cbs.append(evaluation.StagewiseCallback(
                data.train, cfg.stagewise_every_epochs, cfg.stagewise_episodes,
                seed_for(cfg.seed, cond, "stagewise", r), copies=cfg.ensemble,
                workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
                per_stage=cfg.stagewise_episodes_per_stage or None,
                steps_per_stage=cfg.eval_steps_per_stage, freeze_steps=cfg.freeze_stop_steps))
        if cfg.probe_every_epochs and run.stem(method) == run.stem("dagger") and (
                method != "bc" or r == 0):  # the full-demonstration policy's learning curve
            cbs.append(evaluation.ProbeCallback(
                data.heldout, data.split_of, cfg.probe_every_epochs, cfg.probe_episodes_per_cell,
                seed_for(cfg.seed, "evaluation"), seed_for(cfg.seed, "dagger", "ensemble"),
                copies=cfg.ensemble, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
                steps_per_stage=cfg.eval_steps_per_stage, freeze_steps=cfg.freeze_stop_steps))
        common = dict(seed=seed, device=training_device(), meta=run.model_meta(method, r),
                      checkpoint_path=path, iterations_per_epoch=cfg.iterations_per_epoch,
                      checkpoint_every=1, callbacks=cbs, ema_decay=cfg.ema_decay)
        if world > 1:  # callbacks (the stage-wise evaluation) run on rank 0
            trainer = distributed.DistributedTrainer(
                net, make_batch_fn(sampler), sharding.shard_loss_fn,
                split_fn=sharding.split_batch, **common)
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
            distributed.check_same(state_digest(policy), f"the weights of {method} after round {r}")
    hist = pd.concat(histories, ignore_index=True)
    return TrainResult(method, policy.eval(), hist, dagger_rows, seconds)


def load_policy(cfg: StackingConfig | Run, method: str, path: str | Path | None = None,
                round_: int | None = None) -> StackingPolicyNet:
    """The trained policy of ``method`` (its last round's checkpoint, or ``path`` written for
    ``round_``); CheckpointError when the file belongs to another architecture, variant or
    round."""
    run = Run.of(cfg)
    r = run.rounds_of(method) if round_ is None else round_  # rounds_of checks the name
    path = Path(path) if path is not None else run.checkpoint_path(method, r)
    payload = load_checkpoint(path, run.model_meta(method, r))
    net = StackingPolicyNet(run.net_config(method))
    ema = payload.get("ema") if run.cfg.ema_decay else None
    net.load_state_dict(ema if ema is not None else payload["model"])  # the acting weights
    return net.eval()


def checkpoint_complete(run: Run, method: str, round_: int) -> bool:
    """Whether round ``round_`` of ``method`` has its checkpoint with all its iterations (a
    checkpoint is written atomically, so a complete one holds the round's final weights)."""
    path = run.checkpoint_path(method, round_)
    if not path.exists():
        return False
    want = run.cfg.bc_iterations if round_ == 0 else run.cfg.dagger_iterations
    return int(load_checkpoint(path).get("iteration", 0)) >= want
