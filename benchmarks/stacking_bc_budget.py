"""BC's budget measured past the preset: a policy's BC pre-training (the full demonstration's
by default) continued beyond ``bc_iterations`` in steps, each checkpoint on the main
evaluation's short training cells.

    python benchmarks/stacking_bc_budget.py --scale small --to 48000 --step 3000
    python benchmarks/stacking_bc_budget.py --scale small --from 12000 --to 24000
    python benchmarks/stacking_bc_budget.py --scale small --method final_state --to 48000

Starts from the BC checkpoint of the scale's run (round 0 of ``--method``'s training: ``bc``,
which is also ``dagger``'s, ``snapshot`` or ``final_state``, as notebook 03 or
``training.train_method`` leaves it at ``bc_iterations``; with ``--from``, of the run of
the preset with that many BC iterations; trained first if missing) and continues
it, weights, optimiser, weight average and sampler state alike, so that every checkpoint is the
one a preset with that many BC iterations would train with the same seed. The continued
checkpoints go to ``<cache>/stacking/bc_budget/<run id>/`` (never the run's folder: the run
stays as the preset trains it) and resume there. Each checkpoint (the run's own included) acts
greedily, with the main evaluation's ensemble, on the main evaluation's episodes of the
training tasks with at most ``--max-stages`` stages (the same episodes, seeds and time limits
as notebook 03's Table 3 cells), and the script prints per checkpoint: the mean training loss of
its last ``evaluation.LOSS_WINDOW`` iterations, then per stage count the success with its 95%
interval and episode count and how many of the failures were frozen (ended by the freeze stop),
and the wall time of the training step and of the evaluation. Nothing else should run beside it
when the times matter.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time

import pandas as pd

from osil.config import load_config, seed_for
from osil.io import cache_dir, cached_pickle
from osil.stacking.learning import evaluation, experiment
from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
from osil.stacking.learning.runs import Run, training_device
from osil.stacking.learning.training import load_data, train_method
from osil.stats import Rate
from osil.train import Trainer

# the methods with a BC pre-training of their own (DAGGER's is BC's: the same round 0)
METHODS = ("bc", "snapshot", "final_state")


def _trainer(run: Run, data, path, method: str) -> Trainer:
    """A round-0 trainer of ``run``'s ``method`` policy saving to ``path`` (resuming from it),
    built as ``training.train_method`` builds it."""
    cfg = run.cfg
    nc = run.net_config(method)
    cond = run.stem(method) if nc.action_head != "continuous" else nc.conditioning  # seeds
    seed = seed_for(cfg.seed, cond, "round", 0)
    sampler = PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo,
                          grouping=cfg.batch_grouping)
    net = build_net(nc, data.train, seed, cfg.batch_tasks, cfg.pairs_per_demo)
    return Trainer(net, make_batch_fn(sampler), loss_fn, seed=seed, device=training_device(),
                   meta=run.model_meta(method, 0), checkpoint_path=path,
                   iterations_per_epoch=cfg.iterations_per_epoch, checkpoint_every=1,
                   ema_decay=cfg.ema_decay)


def _short_cells(run: Run, data, max_stages: int) -> list[dict]:
    """The main evaluation's episodes of the training tasks with <= ``max_stages`` stages."""
    cfg = run.cfg
    eps = evaluation.make_episodes(data.heldout, experiment.eval_episodes(run, data),
                                   seed_for(cfg.seed, "evaluation"), data.split_of,
                                   steps_per_stage=cfg.eval_steps_per_stage,
                                   freeze_steps=cfg.freeze_stop_steps)
    return [e for e in eps if e["split"] == "train" and e["stages"] <= max_stages]


def main(argv=None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", default="small", choices=("ci", "small", "paper"))
    ap.add_argument("--from", dest="start", type=int, default=None,
                    help="start from the run with this many BC iterations (default: the "
                    "preset's bc_iterations)")
    ap.add_argument("--to", type=int, required=True, help="continue BC to this many iterations")
    ap.add_argument("--method", default="bc", choices=METHODS,
                    help="whose BC pre-training (default: bc, which is DAGGER's too)")
    ap.add_argument("--step", type=int, default=3000, help="iterations between checkpoints")
    ap.add_argument("--max-stages", type=int, default=2,
                    help="evaluate the training cells of 1 .. this many stages")
    args = ap.parse_args(argv)
    preset = load_config("stacking", args.scale)
    run = Run.of(preset if args.start is None
                 else dataclasses.replace(preset, bc_iterations=args.start))
    cfg = run.cfg
    if args.step < 1 or args.to <= cfg.bc_iterations:
        ap.error(f"--to must exceed the starting run's bc_iterations ({cfg.bc_iterations}) "
                 "and --step must be >= 1")
    if args.step % cfg.iterations_per_epoch:
        ap.error(f"--step must be a multiple of iterations_per_epoch "
                 f"({cfg.iterations_per_epoch}): checkpoints are written at epoch ends")
    data = load_data(run)
    method = args.method
    own = run.checkpoint_path(method, 0)
    if not own.exists():  # the run's BC pre-training, as notebook 03 trains it
        train_method(run, method, data)
    folder = cache_dir() / "stacking" / "bc_budget" / run.dir.name
    folder.mkdir(parents=True, exist_ok=True)
    episodes = _short_cells(run, data, args.max_stages)
    targets = list(range(cfg.bc_iterations, args.to + 1, args.step))
    out = []
    previous = own
    for it in targets:
        path = own if it == cfg.bc_iterations else folder / f"{run.stem(method)}_it{it}.pt"
        t0 = time.perf_counter()
        if not path.exists():
            tmp = folder / f".{path.name}.start"
            shutil.copyfile(previous, tmp)  # continue from the last checkpoint
            trainer = _trainer(run, data, tmp, method)
            trainer.fit(it, progress=False, desc=f"bc to {it}")
            tmp.replace(path)
        train_s = time.perf_counter() - t0
        trainer = _trainer(run, data, path, method)
        hist = trainer.history
        window = hist[hist["iteration"] > it - evaluation.LOSS_WINDOW]["loss"]
        spec = experiment.policy_spec(run, method, trainer.eval_model)
        t0 = time.perf_counter()
        rows = cached_pickle(folder / f"{path.stem}_eval_{len(episodes)}.pkl",
                             lambda parts, spec=spec: evaluation.run_episodes_in_parts(
                                 spec, episodes, parts, workers=cfg.eval_workers,
                                 batch_envs=cfg.batch_envs)[0])
        eval_s = time.perf_counter() - t0
        df = pd.DataFrame(rows)
        for stages, g in df.groupby("stages"):
            rate = Rate(int(g["success"].sum()), len(g))
            failed = g[~g["success"]]
            frozen = int(failed["frozen_at"].notna().sum())
            out.append({"iterations": it, "loss": float(window.mean()), "stages": int(stages),
                        "success": str(rate), "frozen / failed": f"{frozen} / {len(failed)}",
                        "train_s": round(train_s), "eval_s": round(eval_s)})
        previous = path
    table = pd.DataFrame(out)
    print(f"{method}'s BC pre-training, run {run.dir.name} ({args.scale}), main-evaluation "
          f"episodes of the training tasks with <= {args.max_stages} stages:")
    print(table.to_string(index=False))
    return table


if __name__ == "__main__":
    main()
