"""Relabellings (Table 6, appendix Figure 4): the policy on each relabelling of ``abcd``,
conditioned on a demonstration of that relabelling (:mod:`osil.stacking.data.relabelled`);
:func:`osil.significance.homogeneity_test` asks whether the 24 rates are equal."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from osil.config import config_hash, seed_for
from osil.data.hdf5 import StoredDemo
from osil.io import cached_pickle
from osil.plotting import rate_fraction_cell
from osil.provenance import code_version, state_digest
from osil.stacking.config import StackingConfig
from osil.stacking.learning import evaluation, experiment, network, training
from osil.stacking.learning.runs import Run


def relabelling_path(cfg: StackingConfig | Run, method: str, spec: evaluation.NetSpec,
                     demos: Mapping[str, Sequence[StoredDemo]], episodes_per_task: int) -> Path:
    """Where :func:`evaluate_relabellings` keeps its episodes, in the run's folder: keyed by the
    weights, the ensemble, the demonstrations, the episodes and the code of this evaluation
    (``provenance.CODE["stacking_studies"]``: the run's learning code and this module)."""
    run = Run.of(cfg)
    key = {"method": method, "weights": state_digest(spec.state), "copies": spec.copies,
           "ensemble_seed": spec.seed, "net": repr(spec.config), "seed": run.cfg.seed,
           "episodes": int(episodes_per_task),
           "demos": {t: [d.attrs.get("seed") for d in ds] for t, ds in sorted(demos.items())},
           "demo_steps": {t: [int(d.actions.shape[0]) for d in ds]
                          for t, ds in sorted(demos.items())},
           "code": code_version("stacking_studies")}
    return run.folder() / f"relabel_{method}_{config_hash(key)}.pkl"


def evaluate_relabellings(cfg: StackingConfig | Run, demos: Mapping[str, Sequence[StoredDemo]],
                          method: str = "dagger", episodes_per_task: int = 30,
                          net: network.StackingPolicyNet | None = None, progress: bool = True
                          ) -> pd.DataFrame:
    """``method``'s policy (the main evaluation's ensemble) on every task of ``demos``,
    episode ``e`` of a task conditioned on its demonstration ``e mod n``; one row per episode
    (cached under the run directory, keyed by the weights, the ensemble, the demonstrations'
    file and the episodes)."""
    run = Run.of(cfg)
    cfg = run.cfg
    net = net if net is not None else training.load_policy(run, method)
    spec = experiment.policy_spec(run, method, net)
    path = relabelling_path(run, method, spec, demos, episodes_per_task)
    split_of = {t: "relabelled" for t in demos}
    return cached_pickle(path, lambda parts: evaluation.evaluate(
        spec, demos, int(episodes_per_task), seed_for(cfg.seed, "relabel evaluation"),
        split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs, progress=progress,
        parts_dir=parts, steps_per_stage=cfg.eval_steps_per_stage,
        freeze_steps=cfg.freeze_stop_steps).assign(method=method))


def relabelling_table(rows: pd.DataFrame) -> pd.DataFrame:
    """Success per relabelled task: rate, 95% interval, episodes (index ``layout``)."""
    out = evaluation.success_table(rows, by=["layout"])
    return out


def relabelling_paper_table(table: pd.DataFrame) -> pd.DataFrame:
    """Table 6 as a reader sees it, from :func:`relabelling_table`: per relabelling our cell
    with its interval and episodes beside the paper's number."""
    from osil import reference

    names = [str(t).replace("_", " ") for t in table.index]
    return pd.DataFrame({
        "ours": [rate_fraction_cell(r, n) for r, n in zip(table["success"], table["episodes"])],
        "paper": [f"{reference.TABLE_6[t]:.1f}%" if t in reference.TABLE_6.index else "-"
                  for t in names]}, index=pd.Index(names, name="layout"))


def plot_relabellings(table: pd.DataFrame, ax=None, paper: bool = True):
    """Appendix Figure 4: success (95% intervals) of each relabelled task; the paper's
    Table 6 as open markers."""
    import matplotlib.pyplot as plt

    from osil import reference

    ax = ax or plt.subplots(figsize=(9, 3.4))[1]
    x = np.arange(len(table))
    y = 100 * table["success"].to_numpy()
    from osil.plotting import OKABE_ITO, PAPER_MARK, interval_errorbars

    err = interval_errorbars(table["success"], table["ci_low"], table["ci_high"])

    ax.bar(x, y, color=OKABE_ITO["blue"], label="ours (95% interval)")
    ax.errorbar(x, y, yerr=err, fmt="none", ecolor="black", capsize=2, lw=1)
    if paper:
        ref = reference.TABLE_6.reindex([str(t).replace("_", " ") for t in table.index])
        ax.scatter(x, ref.to_numpy(), label="paper", **PAPER_MARK)
    ax.set_xticks(x, [str(t) for t in table.index], rotation=0, fontsize=7, family="monospace")
    n = int(table["episodes"].median())
    ax.set(ylabel="success (%)", ylim=(0, 105),
           title=f"Relabellings of one training task ({n} episodes each)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    return ax
