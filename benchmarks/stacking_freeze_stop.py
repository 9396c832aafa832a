"""The frozen-episode stop (``StackingConfig.freeze_stop_steps``): how much evaluation it saves
and whether it changes any outcome, on the shipped policies.

    python benchmarks/stacking_freeze_stop.py --per-cell 2              # side by side
    python benchmarks/stacking_freeze_stop.py --main --workers 2        # the whole evaluation

A learned policy that fails mostly stops moving: it executes the same zero-motion action, the
unchanged observation gives it the same greedy action again, and it stays so to the time limit.
``freeze_stop_steps = K`` ends such an episode after ``K`` still steps as the time-out it would
become (``osil.stacking.learning.lockstep``). The rule is measured, not exact, so this script
checks it against full-length runs of the same episodes (the shipped policies of ``--scale``,
acting as in the main evaluation: the ensemble, its seed, the time limit):

* ``--per-cell N``: a probe of ``N`` episodes per (split, stage count) cell, run in one process
  twice, in alternation per method: to the limit (before) and with the stop (after). Prints
  the steps and wall time of each, episodes/s and their ratio, and the episodes whose outcome
  class, success, completed stages or steps differ.
* ``--main``: the main evaluation's episodes (every task, >= 100 per cell at ``small``) with the
  stop, against the shipped policies' own full-length evaluation
  (``policies/stacking/<scale>/evaluations.csv.gz``, the same episodes): the same comparison,
  with the committed evaluation's steps as "before" (its wall time was not recorded).

``--freeze K`` (default: the scale's ``freeze_stop_steps``, else 20). Nothing else heavy should
run beside it when the times matter.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from osil.config import load_config, seed_for
from osil.stacking.learning import evaluation, experiment
from osil.stacking.learning.training import load_data
from osil.stacking.watch import shipped_policy

KEYS = ["task", "episode"]
COMPARED = ["outcome", "success", "stages_completed", "steps"]


def _spec(cfg, method: str):
    net, _ = shipped_policy(method, cfg.data_scale)
    return experiment.policy_spec(cfg, method, net)


def _run(spec, episodes, workers: int, batch_envs: int) -> tuple[pd.DataFrame, dict]:
    tic = time.perf_counter()
    rows, stats = evaluation.run_episodes(spec, episodes, workers=workers, batch_envs=batch_envs)
    stats["wall_s"] = time.perf_counter() - tic
    return pd.DataFrame(rows), stats


def differences(before: pd.DataFrame, after: pd.DataFrame) -> pd.DataFrame:
    """The episodes (matched by task and episode index) whose outcome, success, completed
    stages or steps differ between two runs of the same episodes."""
    m = before[KEYS + COMPARED].merge(after[KEYS + COMPARED], on=KEYS, suffixes=("", "_after"),
                                      validate="one_to_one")
    if len(m) != len(before) or len(m) != len(after):
        raise ValueError(f"the runs hold other episodes ({len(before)} / {len(after)} rows, "
                         f"{len(m)} matched)")
    differ = np.zeros(len(m), bool)
    for c in COMPARED:
        differ |= (m[c] != m[f"{c}_after"]).to_numpy()
    return m[differ]


def report(method: str, before: pd.DataFrame, after: pd.DataFrame, before_s: float | None,
           after_stats: dict) -> None:
    diff = differences(before, after)
    n = len(after)
    steps_before = int(before["steps"].sum())
    steps_after = int(after_stats["steps"])
    frozen = int(after["frozen_at"].notna().sum())
    print(f"{method}: {n} episodes; steps {steps_before} -> {steps_after} "
          f"({steps_after / steps_before:.1%}); {frozen} ended frozen "
          f"({frozen / max(1, (~after['success']).sum()):.0%} of the failures)")
    a_s = after_stats["wall_s"]
    if before_s is not None:
        print(f"  wall {before_s:.1f} s -> {a_s:.1f} s: {n / before_s:.2f} -> {n / a_s:.2f} "
              f"episodes/s ({before_s / a_s:.2f}x)")
    else:
        print(f"  wall {a_s:.1f} s with the stop ({n / a_s:.2f} episodes/s; the full-length "
              "evaluation's time was not recorded)")
    print(f"  outcome, success, stages completed or steps differ in {len(diff)} of {n} episodes")
    if len(diff):
        print(diff.to_string())


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="small")
    p.add_argument("--methods", nargs="+", default=["dagger", "bc", "snapshot", "final_state"])
    p.add_argument("--per-cell", type=int, default=2, help="probe episodes per cell")
    p.add_argument("--main", action="store_true",
                   help="the main evaluation against the shipped evaluations instead")
    p.add_argument("--freeze", type=int, default=None, help="still steps before the stop")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--batch-envs", type=int, default=16)
    args = p.parse_args(argv)
    cfg = load_config("stacking", args.scale)
    K = args.freeze if args.freeze is not None else (cfg.freeze_stop_steps or 20)
    data = load_data(cfg, progress=False)
    seed = seed_for(cfg.seed, "evaluation")
    print(f"freeze_stop_steps = {K}; {cfg.data_scale} shipped policies; "
          f"{args.workers} worker(s), {args.batch_envs} environments each")
    if args.main:
        shipped = pd.read_csv(f"policies/stacking/{args.scale}/evaluations.csv.gz")
        counts = experiment.eval_episodes(cfg, data)
        eps = evaluation.make_episodes(data.heldout, counts, seed, data.split_of,
                                       steps_per_stage=cfg.eval_steps_per_stage, freeze_steps=K)
        for method in args.methods:
            after, st = _run(_spec(cfg, method), eps, args.workers, args.batch_envs)
            before = shipped[shipped["method"] == method]
            report(method, before, after, None, st)
        return
    kw = dict(steps_per_stage=cfg.eval_steps_per_stage)
    eps0 = evaluation.probe_episodes(data.heldout, data.split_of, args.per_cell, seed, **kw)
    epsK = evaluation.probe_episodes(data.heldout, data.split_of, args.per_cell, seed,
                                     freeze_steps=K, **kw)
    for method in args.methods:
        spec = _spec(cfg, method)
        before, st0 = _run(spec, eps0, args.workers, args.batch_envs)
        after, stK = _run(spec, epsK, args.workers, args.batch_envs)
        report(method, before, after, st0["wall_s"], stK)


if __name__ == "__main__":
    main()
