"""What notebook 04 reads of the main evaluation: the held-out slots its studies need, the
watched task and episode (Figures 4 and 8-11)."""

from __future__ import annotations

import pandas as pd

from osil.config import seed_for
from osil.stacking.config import StackingConfig
from osil.stacking.data import splits
from osil.stacking.learning import evaluation, experiment
from osil.stacking.reports import ensembles


def heldout_needed(cfg: StackingConfig, sc, data: splits.StackingData,
                   evals: pd.DataFrame | None = None) -> dict[str, int]:
    """How many leading held-out slots per task notebook 04 reads for the studies config ``sc``:
    the ensemble sweep's episodes, the watched episode and, with ``evals`` (the main
    evaluation) and ``sc.videos``, the first episode of each outcome of ``sc.method``."""
    need: dict[str, int] = {}

    def add(task: str, episode: int) -> None:
        slot = episode % len(data.heldout[task])
        need[task] = max(need.get(task, 0), slot + 1)

    for t, n in ensembles.ensemble_episodes(cfg, data, sc.ensemble_min_episodes_per_cell).items():
        for e in range(n):
            add(t, e)
    task = watched_task(data, sc)
    if task in data.heldout:
        add(task, sc.attention_episode)
    if evals is not None and sc.videos:
        rows = evals[evals["method"] == sc.method].sort_values(["stages", "task", "episode"])
        for _, g in rows.groupby("outcome"):
            add(g.iloc[0]["task"], int(g.iloc[0]["episode"]))
    return need


def watched_task(data: splits.StackingData, sc) -> str:
    """The task whose execution Figures 4 and 8-11 watch: ``sc.attention_layout``, or the first
    test task."""
    return (sc.attention_layout
            or sorted(t for t, s in data.split_of.items() if s == "test")[0]).replace(" ", "_")


def main_episode(cfg: StackingConfig, data: splits.StackingData, task: str, episode: int) -> dict:
    """Episode ``episode`` of ``task`` in the main evaluation (its seed and demonstration)."""
    n = experiment.eval_episodes(cfg, data).get(task)
    if n is None:
        raise ValueError(f"{task!r} is not a task of this run's data: choose one of "
                         f"{sorted(data.heldout)[:6]} ...")
    if not 0 <= episode < n:
        raise ValueError(f"the main evaluation has episodes 0..{n - 1} of {task!r}, not "
                         f"{episode}")
    held = data.heldout[task]
    slot = episode % len(held)
    # only this episode's demonstration is read (a HeldoutDemos collects no other slot)
    demos = [held[slot] if k == slot else None for k in range(len(held))]
    eps = evaluation.make_episodes({task: demos}, {task: n}, seed_for(cfg.seed, "evaluation"),
                           data.split_of, steps_per_stage=cfg.eval_steps_per_stage)
    return eps[episode]
