"""What the long-horizon training levers do to learning (one run, side by side).

    python benchmarks/stacking_levers.py [--iterations 2000] [--val-batches 10]

Trains the ``small`` full-demonstration BC policy on notebook 01's ``small`` dataset (every
training layout, 1-7 stages; collected first if missing) once per setting of the levers
(``batch_grouping``, ``max_frames_per_stage``), each for the same number of iterations from the
same initialisation, and prints side by side:

* seconds per iteration and samples/s (1 thread; compare within one run: other jobs move both);
* the loss on held-out demonstrations of the training layouts (``--val-batches`` batches per
  number of stages, the same batches for every setting), per number of stages and their mean,
  after the training: lower is better at equal iterations; the time per iteration says what
  each costs.

Nothing is cached: each setting trains from scratch in this process.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

SETTINGS = [("none", 0), ("stages", 0), ("stages", 8), ("stages", 5)]


def _validation_batches(data, cfg, n: int) -> dict:
    """``{stages: [batch]}``: ``n`` batches per number of stages from the held-out
    demonstrations of the training layouts (fixed seed: the same for every setting)."""
    from osil.stacking.data.dataset import layout_of
    from osil.stacking.learning.policy import PairSampler, make_batch_fn

    out = {}
    for stages in sorted({layout_of(t).num_stages for t in data.heldout}):
        held = {t: d for t, d in data.heldout.items()
                if data.split_of[t] == "train" and layout_of(t).num_stages == stages}
        if not held:
            continue
        batch_fn = make_batch_fn(PairSampler(held, cfg.batch_tasks, cfg.pairs_per_demo))
        rng = np.random.default_rng(12345 + stages)
        out[stages] = [batch_fn(rng) for _ in range(n)]
    return out


@torch.no_grad()
def _loss_by_stages(net, batches: dict) -> dict:
    from osil.stacking.learning.policy import loss_fn

    net.eval()
    out = {s: float(np.mean([float(loss_fn(net, b)) for b in bs])) for s, bs in batches.items()}
    out["all"] = float(np.mean(list(out.values())))  # every stage count weighs the same
    net.train()
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=2000)
    p.add_argument("--scale", default="small", help="stacking preset (ci for a quick check)")
    p.add_argument("--val-batches", type=int, default=10, help="per number of stages")
    args = p.parse_args(argv)

    from osil.config import load_config, seed_for
    from osil.nn import set_torch_threads
    from osil.stacking.learning import experiment
    from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
    from osil.stacking.learning.runs import Run
    from osil.train import Trainer

    set_torch_threads(1)
    base = load_config("stacking", args.scale)
    data = experiment.load_data(base, progress=False)
    rows = []
    for grouping, cap in SETTINGS:
        cfg = dataclasses.replace(base, batch_grouping=grouping, max_frames_per_stage=cap)
        nc = Run.of(cfg).net_config("bc")
        sampler = PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo,
                              grouping=grouping)
        seed = seed_for(cfg.seed, "levers")
        net = build_net(nc, data.train, seed, cfg.batch_tasks, cfg.pairs_per_demo)
        trainer = Trainer(net, make_batch_fn(sampler), loss_fn, seed=seed, device="cpu",
                          iterations_per_epoch=cfg.iterations_per_epoch,
                          ema_decay=cfg.ema_decay)
        tic = time.perf_counter()
        trainer.fit(args.iterations, progress=False)
        seconds = time.perf_counter() - tic
        val = _loss_by_stages(trainer.eval_model, _validation_batches(data, cfg,
                                                                       args.val_batches))
        rows.append({"batch_grouping": grouping, "max_frames_per_stage": cap,
                     "s_per_iteration": seconds / args.iterations,
                     "samples_per_s": args.iterations * cfg.batch_tasks * cfg.pairs_per_demo
                     / seconds, **{f"val_loss_{k}": v for k, v in val.items()}})
        r = rows[-1]
        print(f"batch_grouping={grouping:6s} max_frames_per_stage={cap}: "
              f"{r['s_per_iteration'] * 1e3:6.1f} ms/iteration, {r['samples_per_s']:6.1f} "
              f"samples/s, held-out loss {r['val_loss_all']:.4f} after {args.iterations} "
              "iterations", flush=True)
    import pandas as pd

    table = pd.DataFrame(rows)
    cols = sorted([c for c in table.columns if c.startswith("val_loss_") and c != "val_loss_all"],
                  key=lambda c: int(c.rsplit("_", 1)[1]))
    print("\nheld-out loss per number of stages (and their mean), after the same iterations:")
    print(table[["batch_grouping", "max_frames_per_stage", "val_loss_all", *cols]]
          .to_string(index=False, float_format=lambda v: f"{v:.4f}"))


if __name__ == "__main__":
    main()
