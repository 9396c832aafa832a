"""Whether a stacking policy underfits or overfits: its training loss beside its loss on held-out
demonstrations, for every round of one method's run.

    python benchmarks/stacking_generalisation.py --scale small --method dagger --batches 10

For each round's checkpoint of ``--method`` (BC pre-training, then each DAgger round) in the
scale's run folder (rounds not trained yet are skipped), the mean loss (the head's training loss,
``policy.loss_fn``, with the acting weights, no gradient) over ``--batches`` batches of the
run's own sampler (``batch_tasks`` demonstrations, ``pairs_per_demo`` pairs, the run's grouping),
drawn from the same generator seed for every checkpoint, on three sets of demonstrations:

* the training demonstrations (what the policy was fitted on; DAgger's rollouts not included);
* held-out demonstrations of the training tasks (new demonstrations, same tasks);
* held-out demonstrations of the test tasks (tasks never trained on).

Printed with the standard error over batches and, for the discrete head, the share of
observations whose greedy action is the label's grid point in every dimension. Held-out loss
well above the training loss means more data (or regularisation) should come before more
iterations; held-out loss equal to it and falling from round to round means the policy
underfits, and more training pays. Only loss is measured here, not success.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from osil.config import load_config
from osil.stacking.learning.policy import PairSampler, loss_fn, make_batch_fn
from osil.stacking.learning.runs import Run
from osil.stacking.learning.training import load_data, load_policy


def greedy_is_label(net, batch) -> torch.Tensor:
    """(B_obs,) bool: the discrete head's greedy bin equals the label's bin in every dimension
    (the same forward as ``policy.loss_fn``, its temporal dropout drawn from the batch's seed)."""
    g = torch.Generator().manual_seed(batch.seed)
    out = net(batch.demo, batch.obs, batch.demo_index, generator=g,
              stage_ends=batch.stage_ends)  # (B_obs, A, max_bins)
    return (out.argmax(-1) == net.action_to_bins(batch.target)).all(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", default="small")
    ap.add_argument("--method", default="dagger")
    ap.add_argument("--batches", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="the batches' generator seed")
    args = ap.parse_args()

    torch.set_num_threads(1)
    cfg = load_config("stacking", args.scale)
    run = Run.of(cfg)
    data = load_data(cfg, progress=False)
    split = {t: data.split_of.get(t, "train") for t in data.heldout}
    sets = {
        "training demos": dict(data.train),
        "held-out demos, training tasks": {t: d for t, d in data.heldout.items()
                                           if split[t] == "train"},
        "held-out demos, test tasks": {t: d for t, d in data.heldout.items()
                                       if split[t] == "test"},
    }
    print(f"{args.method} at {args.scale}: loss over {args.batches} batches (mean +- s.e.)")
    print(" | ".join(["round"] + list(sets)))
    for r in range(run.rounds_of(args.method) + 1):
        path = run.checkpoint_path(args.method, r)
        if not path.exists():
            continue
        net = load_policy(cfg, args.method, path=path, round_=r)
        cells = []
        for demos in sets.values():
            batch_fn = make_batch_fn(PairSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo,
                                                 grouping=cfg.batch_grouping))
            rng = np.random.default_rng(args.seed)
            losses, hits, n = [], 0, 0
            with torch.no_grad():
                for _ in range(args.batches):
                    batch = batch_fn(rng)
                    losses.append(float(loss_fn(net, batch)))
                    if net.config.action_head == "discrete":
                        right = greedy_is_label(net, batch)  # (B_obs,) bool
                        hits, n = hits + int(right.sum()), n + len(right)
            losses = np.array(losses)
            cell = f"{losses.mean():.3f} +- {losses.std() / np.sqrt(len(losses)):.3f}"
            cells.append(cell + (f" ({hits / n:.1%} of {n} labels)" if n else ""))
        print(" | ".join([str(r)] + cells), flush=True)


if __name__ == "__main__":
    main()
