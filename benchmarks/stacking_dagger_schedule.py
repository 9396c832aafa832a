"""DAgger's schedule measured: the mixture and the rollouts per task that the full-demonstration
policy learns most from, each variant a round of DAgger from one shared BC pre-training.

    python benchmarks/stacking_dagger_schedule.py --scale small --variants 0.5:2 0:2 0:4
    python benchmarks/stacking_dagger_schedule.py --scale small --variants 0:4 --rounds 2

A variant ``beta:n`` is the scale's preset with ``dagger_beta = beta`` and
``dagger_episodes_per_task = n``, trained as the ``dagger`` method through
``osil.stacking.learning.training.train_method`` (so every round is cached in the run's folder
and resumes; the variants share the BC pre-training, whose files the round fields do not name,
and so does notebook 03's run of the same preset). For every variant and round it prints the
learning-curve probe at the end of the round (``evaluation.ProbeCallback``: full-task success on
the same held-out episodes, pooled per split, with 95% intervals and the episode count), the
rollouts' own success (each step the labeller's action with probability ``beta ** r``) and
their mean length in steps, and the wall time of the call (rollouts, training, probe and
stage-wise points of the rounds not cached yet). Runs the variants one after another; nothing else
should run beside it when the times matter.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import pandas as pd

from osil.config import load_config
from osil.stacking.learning import evaluation
from osil.stacking.learning.training import load_data, train_method


def _variant(text: str) -> tuple[float, int]:
    try:
        beta, n = text.split(":")
        return float(beta), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a variant: write beta:rollouts_per_task, e.g. 0.5:2") from None


def main(argv=None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", default="small", choices=("ci", "small", "paper"))
    ap.add_argument("--variants", nargs="+", type=_variant, default=[(0.5, 2), (0.0, 2)],
                    help="beta:rollouts_per_task, one per variant")
    ap.add_argument("--rounds", type=int, default=1, help="DAgger rounds per variant")
    args = ap.parse_args(argv)
    base = load_config("stacking", args.scale)
    data = load_data(base)
    out = []
    for beta, n in args.variants:
        cfg = dataclasses.replace(base, dagger_beta=beta, dagger_episodes_per_task=n,
                                  dagger_rounds=args.rounds)
        t0 = time.perf_counter()
        res = train_method(cfg, "dagger", data)
        wall = time.perf_counter() - t0
        curve = evaluation.learning_curve(res.history)
        pooled = curve[curve["stages"] == 0]
        for r in range(args.rounds + 1):
            at = pooled[pooled["round"] == r]
            if at.empty:
                continue
            last = at[at["iteration"] == at["iteration"].max()]
            row = {"beta": beta, "rollouts_per_task": n, "round": r,
                   "iteration": int(last["iteration"].iloc[0])}
            for _, p in last.iterrows():
                row[f"{p['split']}"] = (f"{100 * p['success']:.1f}% [{100 * p['lo']:.1f}, "
                                        f"{100 * p['hi']:.1f}] (n={p['episodes']})")
            if r > 0:
                rows = res.dagger_rows[r - 1]
                row["rollout_success"] = f"{100 * rows['success'].mean():.1f}% (n={len(rows)})"
                row["rollout_steps"] = round(float(rows["steps"].mean()), 1)
            out.append(row)
        print(f"beta {beta} rollouts/task {n}: {wall / 60:.1f} min this call "
              f"(cached rounds cost nothing)", flush=True)
    table = pd.DataFrame(out)
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(index=False))
    return table


if __name__ == "__main__":
    main()
