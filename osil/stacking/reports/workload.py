"""What a run costs before it runs: episodes and steps per phase of notebook 03
(:func:`workload`) and of notebook 04 (:func:`studies_workload`), counted from the config, with
each episode's step bound (the policies' time limit)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import pandas as pd

from osil.stacking.config import StackingConfig
from osil.stacking.data import heldout, relabelled, splits
from osil.stacking.data.dataset import layout_of
from osil.stacking.learning import evaluation
from osil.stacking.learning.experiment import resolve_methods
from osil.stacking.learning.runs import Run
from osil.stacking.reports import ensembles
from osil.stacking.world.layouts import Layout


def _stagewise_points(cfg: StackingConfig, iterations: int, every: int | None = None) -> int:
    """Stage-wise evaluation points in one ``Trainer.fit(iterations)`` (a history row at every
    epoch end and at the last iteration; a point where the row's epoch is a multiple of
    ``every``, default ``stagewise_every_epochs``; the learning-curve probe counts the same
    way with ``probe_every_epochs``)."""
    every = cfg.stagewise_every_epochs if every is None else every
    if not every or iterations <= 0:
        return 0
    ipe, every = cfg.iterations_per_epoch, max(1, every)
    ends = list(range(ipe, iterations + 1, ipe))
    if not ends or ends[-1] != iterations:
        ends.append(iterations)
    return sum((it // ipe) % every == 0 for it in ends)


def workload(cfg: StackingConfig, methods: Sequence[str] | None = None) -> pd.DataFrame:
    """What :func:`run` does for ``cfg`` with no policy cached (the datasets are notebook 01's:
    ``load_data`` collects them if missing), counted from the config and the
    task set without loading data: one row per (phase, item) with ``count`` and ``unit``, and
    for episodes ``max_steps``, the control steps at the time limits (an episode ends earlier on
    success or, for full episodes, on a final failure).

    Phases: ``training`` (per training run ``<conditioning>_<head>``: iterations and
    observation-action samples, BC and every DAgger round), ``dagger rollouts`` (full episodes
    rolled out and labelled), ``stage-wise`` (one-stage episodes of the Figure 7 points),
    ``evaluation`` (full episodes per method, and ``demo``), ``earlier rounds`` (full episodes
    of the by-round evaluations), ``learning curve`` (the full episodes of the probe points of
    the full-demonstration run, ``probe_every_epochs``).
    """
    from osil.stacking.data.dataset import task_name
    from osil.stacking.world.task import STEPS_PER_STAGE

    sps = cfg.eval_steps_per_stage or STEPS_PER_STAGE  # the policies' time limit per stage
    run = Run.of(cfg)
    methods = resolve_methods(cfg, methods or cfg.methods)
    lays = splits.task_layouts(cfg, run.data_config)
    train = lays["train"]
    heldout = train + lays["test"]
    train_stages = sum(len(lay.stages) for lay in train)  # (task, stage start) pairs
    split_of = {task_name(lay): "train" for lay in train}
    split_of.update({task_name(lay): "test" for lay in lays["test"]})
    stages_of = {task_name(lay): lay.num_stages for lay in heldout}

    def full(n_per_task: int, tasks_stages: int, n_tasks: int) -> tuple:
        return n_per_task * n_tasks, "episodes", n_per_task * tasks_stages * sps

    def evaluated(per_task: int, per_cell: int) -> tuple:
        counts = evaluation.episodes_per_cell(sorted(split_of), per_task, per_cell, split_of)
        return (sum(counts.values()), "episodes",
                sum(n * stages_of[t] for t, n in counts.items()) * sps)

    final = evaluated(cfg.eval_episodes_per_task, cfg.eval_min_episodes_per_cell)
    rows = [("evaluation", "demo", *final)]
    if cfg.stagewise_episodes_per_stage:  # per stage index, whatever the number of tasks
        max_stage = max(lay.num_stages for lay in train)
        per_point = cfg.stagewise_episodes_per_stage * max_stage
    else:
        per_point = train_stages * cfg.stagewise_episodes
    runs: dict[str, int] = {}
    for m in methods:  # a run's rounds: the most of the methods that share it
        runs[run.stem(m)] = max(runs.get(run.stem(m), 0), run.rounds_of(m))
    for stem, rounds in runs.items():
        its = [cfg.bc_iterations] + [cfg.dagger_iterations] * rounds  # per round
        total = sum(its)
        one_stage = sum(_stagewise_points(cfg, n) for n in its) * per_point
        rows += [("training", stem, total, "iterations", None),
                 ("training", stem, total * cfg.batch_tasks * cfg.pairs_per_demo, "samples",
                  None),
                 ("dagger rollouts", stem,
                  *full(rounds * cfg.dagger_episodes_per_task, train_stages, len(train))),
                 ("stage-wise", stem, one_stage, "one-stage episodes",
                  one_stage * sps)]
    full_stem = run.stem("dagger")
    if cfg.probe_every_epochs and full_stem in runs:
        cells = {(sp, stages_of[t]) for t, sp in split_of.items()}  # (split, stages)
        per_cell = cfg.probe_episodes_per_cell
        its = [cfg.bc_iterations] + [cfg.dagger_iterations] * runs[full_stem]
        points = sum(_stagewise_points(cfg, n, cfg.probe_every_epochs) for n in its)
        rows.append(("learning curve", full_stem, points * per_cell * len(cells), "episodes",
                     points * per_cell * sum(st for _, st in cells) * sps))
    count, unit, steps = evaluated(
        cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task,
        cfg.round_eval_min_episodes_per_cell)
    for m in methods:
        rows.append(("evaluation", m, *final))
        if cfg.eval_dagger_rounds and run.rounds_of(m) > 1:
            k = run.rounds_of(m) - 1
            rows.append(("earlier rounds", m, k * count, unit, k * steps))
    out = pd.DataFrame(rows, columns=["phase", "item", "count", "unit", "max_steps"])
    out["max_steps"] = out["max_steps"].astype("Int64")
    return out


def studies_workload(cfg: StackingConfig, sc, data: splits.StackingData,
             first: Mapping[str, int] | None = None) -> pd.DataFrame:
    """What notebook 04 runs for the studies config ``sc`` (``StackingStudiesConfig``) when
    nothing of it is cached: episodes per phase with their step bound (time limits), and the
    demonstrations it collects (with ``first``, :func:`heldout_needed`: the held-out slots
    not collected yet). The main evaluation's ensemble size is read, not run."""
    from osil.stacking.world.task import STEPS_PER_STAGE

    sps = cfg.eval_steps_per_stage or STEPS_PER_STAGE  # the policies' time limit per stage
    steps = {t: sps * layout_of(t).num_stages for t in data.heldout}
    per = ensembles.ensemble_episodes(cfg, data, sc.ensemble_min_episodes_per_cell)
    sweep_eps = sum(per.values())
    sweep_steps = sum(n * steps[t] for t, n in per.items())
    sizes = [k for k in sc.ensemble_sizes if k != cfg.ensemble]
    lays = relabelled.relabellings(sc.relabel_layout)
    rl = sps * Layout.parse(sc.relabel_layout).num_stages
    rows = []
    if first:
        missing = {t: int(n) for t, n in first.items() if isinstance(data.heldout.get(t),
                   heldout.HeldoutDemos) and int(n) > data.heldout[t].collected()}
        if missing:
            rows.append({"phase": "held-out demonstrations", "item": f"{len(missing)} tasks",
                         "unit": "demonstrations", "count": sum(missing.values()),
                         "max_steps": None})
    rows += [
        {"phase": "ensemble sweep", "item": f"sizes {sizes}", "unit": "episodes",
         "count": sweep_eps * len(sizes), "max_steps": sweep_steps * len(sizes)},
        {"phase": "relabellings", "item": f"{len(lays)} tasks", "unit": "demonstrations",
         "count": len(lays) * sc.relabel_demos_per_task, "max_steps": None},
        {"phase": "relabellings", "item": f"{len(lays)} tasks", "unit": "episodes",
         "count": len(lays) * sc.relabel_episodes_per_task,
         "max_steps": len(lays) * sc.relabel_episodes_per_task * rl},
    ]
    return pd.DataFrame(rows).set_index(["phase", "item", "unit"])
