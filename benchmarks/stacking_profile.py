"""Where the stacking network's time goes: torch.profiler on training steps and on batched
acting steps of the ``small`` preset's network (1 thread).

    python benchmarks/stacking_profile.py [--per-layout 3] [--rows 12] [--reference]

* training: the full-demonstration network (``bc``) on mixed-length batches of scripted
  demonstrations (``--per-layout`` per layout, two training layouts of every stage count 1-7,
  as ``stacking_policy.py`` makes them), through the real sampler, collation, temporal dropout
  and loss; prints ms per step, samples/s and the ops by self CPU time over 10 steps;
* acting: the same network (untrained) with the evaluation's 10-copy ensemble and 16
  environments in one forward; prints ms per environment step and the ops over 20 calls.

``--reference`` profiles the network's reference implementation
(``network.reference_implementation()``, the plain torch composition) instead of the default one.

Run it on a quiet machine: the table is a share of this process's time, the ms are wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--per-layout", type=int, default=3, help="demonstrations per layout")
    p.add_argument("--rows", type=int, default=25, help="ops listed per table")
    p.add_argument("--reference", action="store_true",
                   help="profile the network's reference implementation")
    args = p.parse_args(argv)
    if args.reference:
        from osil.stacking.learning.network import reference_implementation

        with reference_implementation():
            return _profile(args)
    return _profile(args)


def _profile(args) -> None:
    import stacking_policy
    from torch.profiler import ProfilerActivity, profile

    from osil.config import load_config
    from osil.nn import set_torch_threads
    from osil.stacking.learning.network import StackingPolicyNet
    from osil.stacking.learning.policy import (
        LearnedPolicy,
        PairSampler,
        build_net,
        loss_fn,
        make_batch_fn,
    )
    from osil.stacking.learning.runs import Run

    set_torch_threads(1)
    demos = stacking_policy.mixed_length_demos(args.per_layout)
    cfg = load_config("stacking", "small")
    net: StackingPolicyNet = build_net(Run.of(cfg).net_config("bc"), demos, seed=0,
                                       batch_tasks=cfg.batch_tasks,
                                       pairs_per_demo=cfg.pairs_per_demo)
    batch_fn = make_batch_fn(PairSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo))
    rng = np.random.default_rng(0)
    batches = [batch_fn(rng) for _ in range(40)]
    opt = torch.optim.Adamax(net.parameters(), lr=1e-3, foreach=True)  # as osil.train.Trainer

    def step(batch) -> None:
        net.train()
        loss = loss_fn(net, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for b in batches[:5]:
        step(b)
    tic = time.perf_counter()
    for b in batches[5:30]:
        step(b)
    dt = (time.perf_counter() - tic) / 25
    samples = cfg.batch_tasks * cfg.pairs_per_demo
    print(f"training (small, D={cfg.D}, {samples} samples a step): {dt * 1e3:.1f} ms a step, "
          f"{samples / dt:.0f} samples/s")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for b in batches[30:40]:
            step(b)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows))

    net.eval()
    conds = [d for ds in demos.values() for d in ds][:16]
    policy = LearnedPolicy(net, conds, copies=10, seed=0)
    obs = [{"block_rel": d.obs["block_rel"][0], "gripper_state": d.obs["gripper_state"][0]}
           for d in conds]
    policy.act(obs)
    tic = time.perf_counter()
    for _ in range(50):
        policy.act(obs)
    dt = (time.perf_counter() - tic) / 50
    print(f"acting (10 copies, 16 environments in one forward): {dt * 1e3:.2f} ms a call, "
          f"{dt * 1e3 / 16:.3f} ms per environment step")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(20):
            policy.act(obs)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows))


if __name__ == "__main__":
    main()
