"""Data-parallel training of a stacking policy (``torchrun``, :mod:`osil.distributed`): each rank
takes an equal share of every batch's demonstrations, with the loss normalised over the whole
batch, so that N processes train what one process trains (docs/distributed_training.md)."""

from __future__ import annotations

from dataclasses import dataclass

from osil.stacking.config import StackingConfig
from osil.stacking.learning.network import DemoBatch, Observation, StackingPolicyNet
from osil.stacking.learning.policy import TrainBatch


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
    """One rank's part of a :class:`~.policy.TrainBatch`; ``skip``: the temporal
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
        DemoBatch(d.blocks[lo:hi], d.robot[lo:hi], d.mask[lo:hi], d.block_mask[lo:hi]),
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
    :func:`osil.stacking.learning.policy.loss_fn` on it, and its total sample weight.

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
