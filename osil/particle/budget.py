"""How much training the plain LSTM needs on particle reaching (the budget curves of notebook 05).

The plain LSTM (Appendix A.2) is the architecture that lags the paper at ``small``: the paper
reports 92-100% on seen and 50.5-99% on unseen demonstrations, with 1000 demonstrations per task
and a training budget it does not state. This module trains it for longer, on the paper's 1000
demonstrations per task, and reads its learning curve (``curve_episodes`` episodes per split at
every curve point) against the paper's Tables 1-2:

* :func:`train_all` trains (or loads) every ``(architecture, N)`` policy of a config, in
  ``workers`` processes side by side; each policy trains exactly as
  :func:`osil.particle.experiment.train_policy` would in this process (same checkpoint, same
  numbers: the work is split by policy, never within one);
* :func:`curves` turns the histories into one row per curve point with its 95% interval;
* :func:`budget_table`: per ``(N, split)``, the paper's number, ours at the end, and the first
  curve point whose interval reaches the paper's number (its upper bound at or above it).
"""

from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from osil.particle.config import ParticleConfig
from osil.stats import Rate

SPLITS = ("train", "test")


def _train_one(args) -> tuple[str, int]:
    """Process body of :func:`train_all`: one policy, trained to its checkpoint."""
    from osil.particle import experiment

    cfg, arch, n = args
    experiment.train_policy(cfg, arch, n, progress=False)
    return arch, n


def train_all(cfg: ParticleConfig, workers: int = 1, progress: bool = True
              ) -> tuple[pd.DataFrame, dict]:
    """Train every architecture of ``cfg`` at every N (cached), then evaluate them:
    :func:`osil.particle.experiment.run`'s ``(results, histories)``.

    ``workers > 1`` first trains the policies in that many spawned processes (largest N first,
    one policy per process at a time); the final pass here then loads them from their
    checkpoints. The datasets are collected here first, so that processes never collect the
    same file at once.
    """
    from osil.particle import experiment

    jobs = [(cfg, a, n) for n in sorted(cfg.landmarks, reverse=True) for a in cfg.architectures
            if not _finished(cfg, a, n)]
    if workers > 1 and len(jobs) > 1:
        for n in cfg.landmarks:
            experiment.get_datasets(cfg, n)
        # the executor's pool (or Ray): workers that leave interrupts to this process and do
        # not import a calling script
        from osil.executor import run_jobs

        run_jobs(_train_one, jobs, min(workers, len(jobs)), progress=False,
                 on_done=(lambda r: print(f"trained {r[0]} N={r[1]}", flush=True))
                 if progress else None)
    return experiment.run(cfg, progress=progress)


def _finished(cfg: ParticleConfig, arch: str, n: int) -> bool:
    """Whether ``(arch, n)``'s checkpoint exists with all its iterations (loading it is cheap;
    a damaged or foreign checkpoint counts as unfinished and is handled by the trainer)."""
    from osil.particle import experiment
    from osil.train import load_checkpoint

    path = experiment.checkpoint_path(cfg, arch, n)
    if not path.exists():
        return False
    try:
        payload = load_checkpoint(path)
    except Exception:  # noqa: BLE001 - the trainer reports it properly
        return False
    return int(payload.get("iteration", 0)) >= experiment.iterations_for(cfg, arch)


def curves(histories: Mapping[tuple[str, int], pd.DataFrame], episodes: int) -> pd.DataFrame:
    """One row per (architecture, N, split, curve point): ``iteration``, ``train_seconds``,
    ``success`` with its 95% Wilson interval ``ci_low``/``ci_high`` and ``episodes``."""
    rows = []
    for (arch, n), h in histories.items():
        for split in SPLITS:
            col = f"{split}_success"
            if col not in h:
                continue
            for _, r in h.dropna(subset=[col]).iterrows():
                rate = Rate(int(round(r[col] * episodes)), episodes)
                rows.append({"architecture": arch, "landmarks": n, "split": split,
                             "iteration": int(r["iteration"]),
                             "train_seconds": float(r["train_seconds"]), **rate.as_dict()})
    return pd.DataFrame(rows)


def budget_table(curve: pd.DataFrame, paper: Mapping[str, pd.DataFrame],
                 architecture: str = "plain_lstm") -> pd.DataFrame:
    """Per (N, split): the paper's success (``paper[split]``: a Table 1/2 frame, percent), ours at
    the last curve point (``curve_%``, its interval and episodes: the curve's own episodes, not
    the final evaluation's that the Table 1-2 rows report), and the first curve point whose 95%
    interval reaches the paper's number (``reaches_paper_at``: iterations, and the optimisation
    minutes spent until then; empty when no point does)."""
    rows = []
    for (n, split), g in curve[curve["architecture"] == architecture].groupby(
            ["landmarks", "split"]):
        g = g.sort_values("iteration")
        target = float(paper[split].loc[n, architecture])
        last = g.iloc[-1]
        hit = g[100 * g["ci_high"] >= target]
        rows.append({
            "landmarks": int(n), "split": split, "paper_%": target,
            "curve_%": round(100 * last["success"], 1),
            "curve_95%_interval": f"[{100 * last['ci_low']:.1f}, {100 * last['ci_high']:.1f}]",
            "curve_episodes": int(last["episodes"]), "iterations": int(last["iteration"]),
            "reaches_paper_at": int(hit["iteration"].iloc[0]) if len(hit) else None,
            "minutes_to_paper": (round(hit["train_seconds"].iloc[0] / 60, 1)
                                 if len(hit) else None),
        })
    out = pd.DataFrame(rows)
    out["reaches_paper_at"] = out["reaches_paper_at"].astype("Int64")  # empty where never
    return out.set_index(["landmarks", "split"])
