"""Data-parallel training over processes (``torch.distributed``), launched by ``torchrun``.

:class:`DistributedTrainer` is :class:`osil.train.Trainer` spread over ``WORLD_SIZE`` processes
with ``DistributedDataParallel`` (gloo on the CPU, NCCL on CUDA); it reads ``RANK``,
``WORLD_SIZE`` and ``LOCAL_RANK`` from the environment that ``torchrun`` sets. Outside torchrun
(no ``WORLD_SIZE``, or 1) it is a one-process trainer.

What makes N processes train the run that one process trains:

* **The same data per step.** Every rank draws the whole global batch with the trainer's
  generator (so the generators of all ranks stay in lockstep, and a checkpoint's generator state
  is the same whatever N), then keeps its part: ``split_fn(batch, rank, world_size)``, the task
  family's.
* **A globally normalised loss.** ``loss_fn(model, shard)`` returns ``(loss, weight)``: the
  shard's weighted mean loss and its total weight (its number of samples for a plain mean). The
  global loss is ``sum(weight_r * loss_r) / sum(weight_r)`` (a mean of the ranks' means is not
  the batch's mean when their weights differ). Each rank backpropagates
  ``loss_r * weight_r * N / sum(weight)``, so that DDP's average over the ranks is the gradient of
  the global loss. The logged loss is the global one, the same on every rank.
* So the gradient equals the one-process gradient of the whole batch up to the float summation
  order (the ranks' partial sums are added by the all-reduce), and the weights agree with a
  one-process run to float rounding, not bit for bit. Runs of the same N are bit-identical.

Checkpoints are written by rank 0 only (atomically, as :class:`osil.train.Trainer` writes them),
then every rank waits at a barrier; every rank resumes from the same file. With N > 1 the
checkpoint's ``meta`` holds ``world_size``: a checkpoint of another N (or of one process) is
refused with :class:`osil.train.CheckpointError`, since continuing it would not give the run
of either N. One process writes the one-process ``meta`` (no ``world_size``).

Callbacks run on rank 0 only (they evaluate, plot or log), except those with a true
``all_ranks`` attribute, which run on every rank (a callback that changes the training state
must, or the ranks would part ways; the weight average is kept in ``step``, not a callback).
After the callbacks, rank 0's epoch row (with the metrics its callbacks added) is sent to every
rank, so all ranks keep the same ``history``. The weight average (``ema_decay``) is kept on
every rank: the weights are the same on all of them after every step, so are the averages.

Waiting ranks (while rank 0 evaluates or rolls out) sit in a collective for as long as
``OSIL_DIST_TIMEOUT_S`` (default 24 h); if a rank fails, ``torchrun`` stops the others.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from osil.train import Callback, CheckpointError, Trainer

DEFAULT_TIMEOUT_S = 24 * 3600


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value in (None, ""):
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer: launch "
                         "with torchrun, which sets RANK, WORLD_SIZE and LOCAL_RANK") from None


def world_size() -> int:
    """Processes of this run: the process group's size, else ``$WORLD_SIZE``, else 1."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return _env_int("WORLD_SIZE", 1)


def rank() -> int:
    """This process's rank: the process group's, else ``$RANK``, else 0."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return _env_int("RANK", 0)


def local_rank() -> int:
    """This process's index on its node (``$LOCAL_RANK``, else 0): its CUDA device."""
    return _env_int("LOCAL_RANK", 0)


def is_main() -> bool:
    """Whether this is rank 0 (the only rank of a one-process run)."""
    return rank() == 0


def is_distributed() -> bool:
    """Whether this process is in a process group of more than one rank."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def default_device() -> str:
    """``cuda:<LOCAL_RANK>`` when CUDA is present, else ``cpu``."""
    return f"cuda:{local_rank()}" if torch.cuda.is_available() else "cpu"


def init_from_env(backend: str | None = None, timeout_s: float | None = None) -> tuple[int, int]:
    """Join the process group that ``torchrun`` describes in the environment; returns
    ``(rank, world_size)``. With ``WORLD_SIZE`` unset or 1 nothing is initialised (a
    one-process run). Idempotent. ``backend``: None picks NCCL when CUDA is present, else gloo.
    ``timeout_s``: how long a collective waits (None: ``$OSIL_DIST_TIMEOUT_S`` or 24 h, since
    the other ranks wait while rank 0 evaluates and rolls out)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    world = _env_int("WORLD_SIZE", 1)
    if world < 1:
        raise ValueError(f"WORLD_SIZE={world}: it must be >= 1")
    if world == 1:
        return 0, 1
    r = _env_int("RANK", -1)
    if not 0 <= r < world:
        raise ValueError(f"RANK={os.environ.get('RANK')!r} with WORLD_SIZE={world}: launch with "
                         "torchrun (python -m torch.distributed.run --nproc-per-node N ...), "
                         "which sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT")
    missing = [k for k in ("MASTER_ADDR", "MASTER_PORT") if not os.environ.get(k)]
    if missing:
        raise ValueError(f"WORLD_SIZE={world} but {', '.join(missing)} unset: launch with "
                         "torchrun, which sets them")
    if not dist.is_available():
        raise RuntimeError("this torch build has no torch.distributed")
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local_rank())
    if timeout_s is None:
        timeout_s = float(os.environ.get("OSIL_DIST_TIMEOUT_S") or DEFAULT_TIMEOUT_S)
    dist.init_process_group(backend, rank=r, world_size=world,
                            timeout=datetime.timedelta(seconds=timeout_s))
    return r, world


def barrier() -> None:
    """Wait for every rank (nothing in a one-process run)."""
    if is_distributed():
        if dist.get_backend() == "nccl":
            dist.barrier(device_ids=[torch.cuda.current_device()])
        else:
            dist.barrier()


def shutdown() -> None:
    """Leave the process group (if any)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """``obj`` of rank ``src`` on every rank (itself in a one-process run)."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def check_same(value: Any, what: str, hint: str = "") -> None:
    """Raise on every rank unless all ranks hold an equal ``value`` (compared on rank 0's
    terms: picklable values, e.g. digests and iteration counts)."""
    if not is_distributed():
        return
    values: list[Any] = [None] * world_size()
    dist.all_gather_object(values, value)
    if any(v != values[0] for v in values):
        each = "; ".join(f"rank {r}: {str(v)[:200]}" for r, v in enumerate(values))
        raise RuntimeError(f"the ranks disagree on {what} ({each}). {hint}".rstrip())


def main_first(fn: Callable[[], Any]) -> Any:
    """``fn()`` on rank 0, then (after a barrier) on the other ranks: for a call that computes a
    cached file on its first call and reads it on later ones (data, rollouts, evaluations), so
    that only rank 0 computes."""
    if not is_distributed():
        return fn()
    out = fn() if is_main() else None
    barrier()
    return out if is_main() else fn()


class _ShareRow(Callback):
    """Last callback of every rank: rank 0's epoch row replaces the others' (its callbacks'
    metrics included), so that every rank keeps the same history."""

    all_ranks = True

    def on_epoch_end(self, trainer: Trainer, row: dict[str, Any]) -> None:
        shared = broadcast_object(dict(row))
        row.clear()
        row.update(shared)


class _Forward:
    """What ``loss_fn`` receives: calling it runs the DDP wrapper's forward (which hooks the
    gradient all-reduce); any other attribute (``loss``, ``config``, ``parameters``) is the
    plain module's."""

    def __init__(self, ddp: torch.nn.Module):
        self._ddp = ddp

    def __call__(self, *args, **kwargs):
        return self._ddp(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._ddp.module, name)


class DistributedTrainer(Trainer):
    """:class:`osil.train.Trainer` over ``WORLD_SIZE`` processes (DistributedDataParallel).

    Args (beyond :class:`~osil.train.Trainer`'s):
        split_fn: ``split_fn(batch, rank, world_size)``: this rank's part of the global batch
            (None: the whole batch; only valid in a one-process run).
        loss_fn: ``loss_fn(model, shard) -> (loss, weight)``: the shard's weighted mean loss
            and its total weight (see the module docstring); ``model(...)`` runs the DDP
            forward, other attributes are the module's.
        device: None: ``cuda:<LOCAL_RANK>`` when CUDA is present, else the CPU; ``"cuda"``
            means this rank's device.

    ``model`` stays the plain module (its state dict keys are a one-process run's); the DDP
    wrapper is :attr:`ddp` (None in a one-process run).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        batch_fn: Callable[[np.random.Generator], Any],
        loss_fn: Callable[[Any, Any], tuple[torch.Tensor, Any]],
        *,
        split_fn: Callable[[Any, int, int], Any] | None = None,
        seed: int,
        meta: dict[str, Any] | None = None,
        checkpoint_path: str | Path | None = None,
        iterations_per_epoch: int = 100,
        checkpoint_every: int = 5,
        callbacks: Sequence[Callback] = (),
        lr: float = 1e-3,
        ema_decay: float = 0.0,
        device: str | None = None,
    ):
        self.rank, self.world_size = init_from_env()
        if self.world_size > 1 and split_fn is None:
            raise ValueError("DistributedTrainer over several processes needs split_fn (each "
                             "rank's part of the batch)")
        self.split_fn = split_fn
        if device is None:
            device = default_device()
        elif device == "cuda":
            device = f"cuda:{local_rank()}"
        meta = {k: v for k, v in (meta or {}).items() if k != "world_size"}
        cbs = [cb for cb in callbacks if self.rank == 0 or getattr(cb, "all_ranks", False)]
        if self.world_size > 1:
            cbs.append(_ShareRow())
        super().__init__(model, batch_fn, loss_fn, seed=seed, meta=meta,
                         checkpoint_path=checkpoint_path,
                         iterations_per_epoch=iterations_per_epoch,
                         checkpoint_every=checkpoint_every, callbacks=cbs, lr=lr,
                         ema_decay=ema_decay, device=device)
        self.ddp: torch.nn.Module | None = None
        if self.world_size > 1:
            from osil.provenance import state_digest

            self.meta["world_size"] = self.world_size
            # the ranks must start from one state: same checkpoint (a cache that is not
            # shared storage fails here), same generator, same weights
            check_same((self.iteration, state_digest(self.model),
                        repr(self.rng.bit_generator.state)), "the restored training state",
                       "Every rank must read the same checkpoint: OSIL_CACHE_DIR must be "
                       "storage shared by all nodes.")
            from torch.nn.parallel import DistributedDataParallel as DDP

            dev = torch.device(self.device)
            self.ddp = DDP(self.model, device_ids=[dev.index] if dev.type == "cuda" else None)
        self._forward = _Forward(self.ddp) if self.ddp is not None else self.model

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def _restore(self, payload: dict[str, Any]) -> None:
        found = payload.get("meta", {}).get("world_size", 1)
        if found != self.world_size:
            raise CheckpointError(
                f"checkpoint {self.checkpoint_path} was written by a run of {found} process(es), "
                f"but this run has {self.world_size}: the gradients' float summation order "
                f"differs, so it would continue neither run. Resume it with "
                f"--nproc-per-node {found} (world size {found}), or delete it to train from "
                "scratch.")
        super()._restore(payload)

    def save(self) -> None:
        if self.is_main:
            super().save()
        barrier()

    def step(self) -> float:
        """One optimisation step on this rank's part of a fresh global batch; returns the
        global loss."""
        self.model.train()
        batch = self.batch_fn(self.rng)  # the whole batch, on every rank
        shard = self.split_fn(batch, self.rank, self.world_size) if self.split_fn else batch
        out = self.loss_fn(self._forward, shard)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise TypeError("DistributedTrainer's loss_fn must return (loss, weight): the "
                            "shard's weighted mean loss and its total weight")
        loss, weight = out
        weight = torch.as_tensor(weight, dtype=torch.float64, device=loss.device)
        stats = torch.stack([loss.detach().double() * weight, weight])  # (2,) sum, weight
        if self.world_size > 1:
            dist.all_reduce(stats)
        # DDP averages the ranks' gradients: scaled so, the average is the global loss's
        scale = (weight * self.world_size / stats[1]).to(loss.dtype)
        self.optimizer.zero_grad(set_to_none=True)
        (loss * scale).backward()
        self.optimizer.step()
        if self.ema_model is not None:
            with torch.no_grad():
                torch._foreach_lerp_(*self._ema_params, 1.0 - self.ema_decay)
                for eb, b in self._ema_buffers:
                    eb.copy_(b)
        self.iteration += 1
        return float(stats[0] / stats[1])

    def fit(self, iterations: int, progress: bool = True, desc: str = "train"):
        """As :meth:`osil.train.Trainer.fit`; the progress bar shows on rank 0 only."""
        return super().fit(iterations, progress=progress and self.is_main, desc=desc)


__all__ = [
    "DistributedTrainer", "barrier", "broadcast_object", "check_same", "default_device",
    "init_from_env", "is_distributed", "is_main", "local_rank", "main_first", "rank",
    "shutdown", "world_size",
]
