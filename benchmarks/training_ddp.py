"""Data-parallel training speed: 1 process x 2 threads against 2 processes x 1 thread (gloo).

    python benchmarks/training_ddp.py [--iters 30] [--repeats 2] [--scale small] [--quick]

Prints, measured side by side in one run, training samples/s of the ``small`` preset's
(``--scale paper``: the paper's) full-demonstration network and batch (``batch_tasks`` x
``pairs_per_demo`` pairs a step; at small, batches of one stage count and at most
``max_frames_per_stage`` frames a stage) through the real sampler, collation, temporal dropout
and loss:

* one process with 2 torch threads (:class:`osil.train.Trainer`, one process);
* two processes with 1 thread each (:class:`osil.distributed.DistributedTrainer`, gloo): every
  process draws the whole batch and trains on half of its demonstrations;

and the ratio of the two (samples/s of the whole batch, so > 1 means the two processes train
faster). The demonstrations are synthetic (random block positions, the lengths and block counts
of two training layouts of every stage count 1-7, ~55 steps a stage, actions that follow a simple
rule): the speed depends on the shapes, not the values. ``--quick``: a tiny run that checks the
script works (not a measurement). On a shared CPU the numbers move with the other jobs' load:
compare within one run.
"""

from __future__ import annotations

import argparse
import os
import socket
import time

import numpy as np
import torch

STEPS_PER_STAGE = 55


def synthetic_demos(per_task: int, max_stages: int = 7, layouts_per_stage: int = 2,
                    steps_per_stage: int = STEPS_PER_STAGE, seed: int = 0) -> dict:
    """``{task: [StoredDemo]}``: random demonstrations shaped like the collected ones (the first
    ``layouts_per_stage`` training layouts of every stage count up to ``max_stages``; ``T`` =
    ``steps_per_stage`` x stages, stage ends evenly spaced), holding what the policies read."""
    from osil.data.hdf5 import StoredDemo
    from osil.stacking.data.dataset import task_name, task_set

    rng = np.random.default_rng(seed)
    out: dict = {}
    for stages in range(1, max_stages + 1):
        lays = [lay for lay in task_set()["train"] if lay.num_stages == stages]
        for lay in lays[:layouts_per_stage]:
            demos = []
            for _ in range(per_task):
                T = steps_per_stage * stages + int(rng.integers(-5, 6))
                n = lay.num_blocks
                rel = rng.normal(0, 0.1, (T + 1, n, 3)).astype(np.float32)
                ends = np.linspace(T / stages, T, stages).astype(np.int32)
                # a learnable rule (so that a check can see the loss fall): move towards block
                # 0, close the gripper in the second half of each stage
                phase = (np.arange(T) % (T // stages)) / (T // stages)
                clean = np.concatenate([np.clip(5 * rel[:-1, 0], -1, 1),
                                        np.where(phase < 0.5, 1.0, -1.0)[:, None]],
                                       1).astype(np.float32)
                demos.append(StoredDemo(
                    obs={"block_rel": rel,
                         "gripper_state": rng.normal(0, 1, (T + 1, 2)).astype(np.float32)},
                    actions=clean,
                    extras={"actions_clean": clean, "stage_ends": ends}))
            out[task_name(lay)] = demos
    return out


def _setup(cfg, demos, distributed: bool):
    from osil.distributed import DistributedTrainer
    from osil.stacking.learning import sharding
    from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
    from osil.stacking.learning.runs import Run
    from osil.train import Trainer

    torch.manual_seed(0)
    net = build_net(Run.of(cfg).net_config("bc"), demos, 0, cfg.batch_tasks, cfg.pairs_per_demo)
    batch_fn = make_batch_fn(PairSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo,
                                         grouping=cfg.batch_grouping))
    if distributed:
        return DistributedTrainer(net, batch_fn, sharding.shard_loss_fn,
                                  split_fn=sharding.split_batch, seed=0, device="cpu")
    return Trainer(net, batch_fn, loss_fn, seed=0, device="cpu")


def _rate(trainer, iters: int, samples: int, sync=lambda: None) -> float:
    trainer.step()  # warm-up
    sync()
    tic = time.perf_counter()
    for _ in range(iters):
        trainer.step()
    sync()
    return samples * iters / (time.perf_counter() - tic)


def one_process(cfg, demos, iters: int, threads: int = 2) -> float:
    from osil.nn import set_torch_threads

    set_torch_threads(threads)
    return _rate(_setup(cfg, demos, False), iters, cfg.batch_tasks * cfg.pairs_per_demo)


def _worker(rank: int, world: int, port: int, cfg, demos, iters: int, out: str) -> None:
    from osil import distributed as D
    from osil.nn import set_torch_threads

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    set_torch_threads(1)
    try:
        t = _setup(cfg, demos, True)
        rate = _rate(t, iters, cfg.batch_tasks * cfg.pairs_per_demo, D.barrier)
        if rank == 0:
            with open(out, "w") as f:
                f.write(repr(rate))
    finally:
        D.shutdown()


def two_processes(cfg, demos, iters: int) -> float:
    import tempfile

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rate")
        mp.spawn(_worker, args=(2, port, cfg, demos, iters, out), nprocs=2, join=True)
        with open(out) as f:
            return float(f.read())


def main(argv=None):
    import dataclasses

    from osil.config import load_config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, default=30, help="timed iterations per measurement")
    p.add_argument("--repeats", type=int, default=2,
                   help="measurements of each setting, alternating (the best is printed)")
    p.add_argument("--demos", type=int, default=4, help="synthetic demonstrations per task")
    p.add_argument("--scale", default="small", choices=("small", "paper"),
                   help="whose network and batch (default: small)")
    p.add_argument("--quick", action="store_true",
                   help="tiny run that checks the script works (not a measurement)")
    args = p.parse_args(argv)
    if min(args.iters, args.repeats, args.demos) < 1 or args.demos < 2:
        p.error("--iters and --repeats must be >= 1 and --demos >= 2 (the paired sampler "
                "needs two demonstrations per task)")
    cfg = load_config("stacking", args.scale)
    max_stages = 7
    if args.quick:
        args.iters, args.repeats, args.demos, max_stages = 2, 1, 2, 2
        cfg = dataclasses.replace(cfg, batch_tasks=4)
    demos = synthetic_demos(args.demos, max_stages)
    one, two = [], []
    for _ in range(args.repeats):
        one.append(one_process(cfg, demos, args.iters))
        two.append(two_processes(cfg, demos, args.iters))
    a, b = max(one), max(two)
    print(f"{args.scale} network, {cfg.batch_tasks} x {cfg.pairs_per_demo} pairs a step, "
          f"{len(demos)} synthetic tasks of 1-{max_stages} stages, {args.iters} iterations "
          f"(best of {args.repeats}){' [--quick: not a measurement]' if args.quick else ''}:")
    print(f"training samples/s  1 process x 2 threads {a:7.1f}   2 processes x 1 thread "
          f"{b:7.1f}   ratio 2p/1p {b / a:.2f}")


if __name__ == "__main__":
    main()
