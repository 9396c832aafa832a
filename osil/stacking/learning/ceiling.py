"""The learners' ceiling: the scripted demonstrator acting through a policy head's own action
representation.

A head that cannot express the demonstrator's motions caps every policy trained with it: the
demonstrator's noise-free action, replaced at every step by what the head outputs closest to it
(:func:`osil.stacking.learning.network.head_representation`: the nearest grid point per
dimension for the discrete head, the sign of the grip for a logistic grip), must still stack.
:func:`ceiling_episodes` measures that, under the evaluation's time limit, on a fixed set of
layouts per stage count::

    from osil.stacking.learning import ceiling
    from osil.stacking.learning.network import StackingNetConfig

    df = ceiling.ceiling_episodes(StackingNetConfig(bins=(11, 11, 11, 2)), range(1, 9), 100)
    ceiling.success_by_stages(df)  # rate, 95% interval and episodes per stage count

``tests/test_ceiling.py`` holds the default heads to it; ``docs/methods.md`` has the table by
grid size.
"""

from __future__ import annotations

from collections.abc import Iterable

import pandas as pd

from osil.config import load_config, seed_for
from osil.executor import run_jobs
from osil.stacking.learning.network import StackingNetConfig, head_representation
from osil.stacking.world.demonstrator import DemoParams


def ceiling_layouts(stages: int, split_seed: int = 0) -> list[str]:
    """The layouts of ``stages`` stages the ceiling cycles through: the task set's training and
    test layouts of that count, in a fixed order."""
    from osil.stacking.data.dataset import task_set

    ts = task_set(split_seed)
    return sorted(str(lay) for lay in ts["train"] + ts["test"] if lay.num_stages == stages)


def _ceiling_job(job: dict) -> list[dict]:
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    represent = head_representation(job["net_config"])
    rows = []
    for e in job["episodes"]:
        seed = seed_for(job["seed"], "ceiling", job["layout"], e)
        env = load(job["layout"], seed=seed, steps_per_stage=job["steps_per_stage"])
        expert = ScriptedPolicy.for_env(env, params=job["params"])
        ep = run_episode(env, lambda obs, ex=expert: represent(ex.act(obs)))
        rows.append({"layout": job["layout"], "stages": env.task.layout.num_stages,
                     "episode": e, "success": bool(ep["success"]),
                     "outcome": ep["outcome"].value, "steps": ep["num_steps"],
                     "stages_completed": ep["stages_completed"]})
    return rows


def ceiling_episodes(net_config: StackingNetConfig, stages: Iterable[int],
                     episodes_per_stage: int, *, params: DemoParams | None = None,
                     steps_per_stage: int | None = None, seed: int = 0, workers: int = 1,
                     progress: bool = False) -> pd.DataFrame:
    """One row per episode of the noise-free scripted demonstrator (``params``; default: the
    label rule's, :data:`osil.stacking.world.demonstrator.LABEL_PARAMS`) whose every action is
    replaced by ``head_representation(net_config)`` of it: ``episodes_per_stage`` episodes per
    stage count, spread round-robin over :func:`ceiling_layouts`; an episode's placement
    depends on ``seed``, its layout and its index alone (not on ``workers``).
    ``steps_per_stage``: the time limit per stage (default: the ``small`` preset's evaluation
    limit, ``StackingConfig.eval_steps_per_stage``)."""
    if params is None:
        from osil.stacking.world.demonstrator import LABEL_PARAMS as params
    if steps_per_stage is None:
        steps_per_stage = load_config("stacking", "small").eval_steps_per_stage
    if episodes_per_stage < 1:
        raise ValueError(f"episodes_per_stage must be >= 1, got {episodes_per_stage}")
    jobs = []
    for s in stages:
        lays = ceiling_layouts(int(s))
        if not lays:
            raise ValueError(f"no layout of the task set has {s} stages (1-9 have)")
        for i, lay in enumerate(lays):
            eps = list(range(i, episodes_per_stage, len(lays)))
            if eps:
                jobs.append({"layout": lay, "episodes": eps, "net_config": net_config,
                             "params": params,
                             "steps_per_stage": int(steps_per_stage), "seed": int(seed)})
    rows = run_jobs(_ceiling_job, jobs, workers, progress, desc="ceiling")
    return pd.DataFrame([r for chunk in rows for r in chunk])


def success_by_stages(df: pd.DataFrame) -> pd.DataFrame:
    """Success rate, its 95% Wilson interval and the episode count per stage count."""
    from osil.stacking.data.dataset import success_by

    return success_by(df, "stages")


__all__ = ["ceiling_episodes", "ceiling_layouts", "success_by_stages"]
