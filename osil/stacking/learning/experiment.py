"""Block stacking end to end (what notebook 03 calls): train the BC / DAgger / Snapshot /
Final-state policies (:mod:`.training`), evaluate them and the scripted demonstrator (the Demo
column) on the held-out demonstrations, and the DAgger rounds between.

``train_workers > 1`` trains the methods in that many processes side by side (one BC
pre-training stays in one process) while this process evaluates. Every result is cached in the
run's folder (:class:`~.runs.Run`), keyed by what made it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from osil import provenance
from osil.config import seed_for
from osil.executor import spawn_context
from osil.io import cached_pickle, shown_path
from osil.stacking.config import StackingConfig
from osil.stacking.data.splits import StackingData, check_data
from osil.stacking.learning import evaluation
from osil.stacking.learning.network import StackingPolicyNet
from osil.stacking.learning.runs import Run, config_of
from osil.stacking.learning.training import (
    TrainResult,
    checkpoint_complete,
    load_data,
    load_policy,
    train_method,
)
from osil.stacking.methods import METHODS

__all__ = ["Results", "TrainResult", "bc_partner", "by_round", "eval_episodes",
           "evaluate_scripted", "evaluate_earlier_rounds", "evaluate_method", "load_data",
           "load_policy", "policy_spec", "resolve_methods", "run", "train_method",
           "training_groups"]


def policy_spec(cfg: StackingConfig | Run, method: str, net: StackingPolicyNet,
                copies: int | None = None) -> evaluation.NetSpec:
    """The spec the main evaluation acts ``method``'s ``net`` with (its ensemble seed), with
    ``copies`` (default ``cfg.ensemble``)."""
    cfg = config_of(cfg)
    return evaluation.NetSpec.from_net(net, copies or cfg.ensemble,
                                       seed_for(cfg.seed, method, "ensemble"))


def eval_episodes(cfg: StackingConfig | Run, data: StackingData, rounds: bool = False
                  ) -> dict[str, int]:
    """Episodes per task of a final evaluation (``rounds``: of an earlier DAgger round's):
    ``eval_episodes_per_task`` each, raised so that every cell (split x stages) gets
    ``eval_min_episodes_per_cell`` (:func:`.evaluation.episodes_per_cell`)."""
    cfg = config_of(cfg)
    if rounds:
        per_task = cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task
        per_cell = cfg.round_eval_min_episodes_per_cell
    else:
        per_task, per_cell = cfg.eval_episodes_per_task, cfg.eval_min_episodes_per_cell
    return evaluation.episodes_per_cell(sorted(data.heldout), per_task, per_cell, data.split_of)


def evaluate_method(cfg: StackingConfig | Run, method: str, net: StackingPolicyNet,
                    data: StackingData, progress: bool = True,
                    episodes: dict[str, int] | None = None, copies: int | None = None
                    ) -> pd.DataFrame:
    """Greedy policy (``ensemble`` copies), ``episodes`` per task (default
    :func:`eval_episodes`) of the held-out demonstrations (training and test layouts), one row
    per episode; ``copies``: another ensemble size than the config's (the same ensemble
    seed)."""
    run = Run.of(cfg)
    cfg = run.cfg
    check_data(cfg, data)
    episodes = episodes or eval_episodes(run, data)
    spec = policy_spec(run, method, net, copies)
    path = run.evaluation_path(method, spec, episodes)
    return cached_pickle(path, lambda parts: evaluation.evaluate(
        spec, data.heldout, episodes, seed_for(cfg.seed, "evaluation"),
        data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
        progress=progress, parts_dir=parts,
        steps_per_stage=cfg.eval_steps_per_stage,
        freeze_steps=cfg.freeze_stop_steps).assign(method=method))


def evaluate_scripted(cfg: StackingConfig | Run, data: StackingData, progress: bool = True
                  ) -> pd.DataFrame:
    """The scripted demonstrator (with the data's injected noise) on the policies' evaluation
    episodes: the paper's Demo column, method ``"demo"`` of the result rows."""
    run = Run.of(cfg)
    cfg = run.cfg
    check_data(cfg, data)
    spec = evaluation.ScriptedSpec(data.data_config.noise_std)
    episodes = eval_episodes(run, data)
    return cached_pickle(run.evaluation_path("demo", spec, episodes),
                         lambda parts: evaluation.evaluate(
        spec, data.heldout, episodes, seed_for(cfg.seed, "evaluation"),
        data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
        progress=progress, parts_dir=parts,
        steps_per_stage=cfg.eval_steps_per_stage,
        freeze_steps=cfg.freeze_stop_steps).assign(method="demo"))


@dataclass
class Results:
    evaluations: pd.DataFrame  # one row per episode, column ``method`` (incl. "demo")
    trained: dict  # method -> TrainResult
    rounds: pd.DataFrame | None = None  # DAgger methods after every round (:func:`by_round`)


def bc_partner(method: str) -> str | None:
    """The BC method whose policy is ``method``'s round 0 (same conditioning and head)."""
    spec = METHODS[method]
    for m, other in METHODS.items():
        if (not other["dagger"] and other["conditioning"] == spec["conditioning"]
                and other.get("action_head") == spec.get("action_head")):
            return m
    return None


def evaluate_earlier_rounds(cfg: StackingConfig | Run, method: str, data: StackingData,
                            progress: bool = True) -> pd.DataFrame:
    """Evaluations (as :func:`evaluate_method`, ``round_eval_episodes_per_task`` episodes per
    task) of ``method``'s policy after each DAgger round before its last
    (1 .. dagger_rounds - 1), column ``round``; empty for BC methods."""
    run = Run.of(cfg)
    n = eval_episodes(run, data, rounds=True)
    out = [evaluate_method(run, method, load_policy(run, method, round_=r), data,
                           progress, episodes=n).assign(round=r)
           for r in range(1, run.rounds_of(method))]
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame()


def by_round(cfg: StackingConfig | Run, evals: pd.DataFrame, data: StackingData,
             progress: bool = True) -> pd.DataFrame:
    """Every DAgger method of ``evals`` after every round: round 0 is its BC partner's
    evaluation (the same checkpoint; needs that method in ``evals``), the last round its own,
    the rounds between evaluated (cached) by :func:`evaluate_earlier_rounds` when
    ``eval_dagger_rounds`` is on (else left out). One row per
    episode, columns ``method`` (the DAgger method) and ``round``."""
    run = Run.of(cfg)
    parts = []
    for m in evals["method"].unique():
        if m not in METHODS or not METHODS[m]["dagger"]:
            continue
        bc = bc_partner(m)
        if bc in set(evals["method"]):
            parts.append(evals[evals["method"] == bc].assign(method=m, round=0))
        if run.cfg.eval_dagger_rounds:
            parts.append(evaluate_earlier_rounds(run, m, data, progress))
        parts.append(evals[evals["method"] == m].assign(round=run.rounds_of(m)))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


_OTHER_HEAD = {"discrete": "continuous", "continuous": "discrete"}


def resolve_methods(cfg: StackingConfig, methods: Sequence[str], verbose: bool = False
                    ) -> list[str]:
    """``methods`` checked, with each head-pinned method (``bc_continuous``, ``dagger_discrete``,
    ...) whose head is ``cfg.action_head`` while its unpinned partner (``bc`` / ``dagger``) is
    listed too swapped for the other head's: the two would be one policy evaluated twice, and a
    list meant as a head comparison (the default) stays one whichever ``action_head`` is set.
    Duplicates are dropped; the order is kept."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}: choose from {list(METHODS)}")
    out: list[str] = []
    for m in methods:
        head = METHODS[m].get("action_head")
        partner = "dagger" if METHODS[m]["dagger"] else "bc"
        if head == cfg.action_head and partner in methods:
            swapped = f"{partner}_{_OTHER_HEAD[head]}"
            if verbose:
                print(f"{m} is {partner} (action_head = {cfg.action_head!r}): comparing with "
                      f"{swapped} instead", flush=True)
            m = swapped
        if m not in out:
            out.append(m)
    return out


def _cost(run: Run, method: str) -> float:
    """Rough relative cost of training + evaluating ``method`` (for balancing processes)."""
    # measured ms per iteration at small (1 thread): full 75, snapshot 70, final_state 69
    per_it = {"full": 1.0, "snapshot": 0.93, "final_state": 0.92}[METHODS[method]["conditioning"]]
    cfg = run.cfg
    its = cfg.bc_iterations + run.rounds_of(method) * (cfg.dagger_iterations
                                                       + 0.3 * cfg.bc_iterations)
    return per_it * its + 0.2 * cfg.bc_iterations  # + evaluation


def training_groups(cfg: StackingConfig | Run, methods: Sequence[str], n: int
                    ) -> list[list[str]]:
    """``methods`` split into at most ``n`` groups of similar cost; methods sharing a training
    run (``bc`` and ``dagger``: one BC pre-training) always share a group."""
    run = Run.of(cfg)
    runs: dict[str, list[str]] = {}
    for m in methods:
        runs.setdefault(run.stem(m), []).append(m)
    cost = {k: sum(_cost(run, m) for m in ms) - (len(ms) - 1) * run.cfg.bc_iterations
            for k, ms in runs.items()}
    groups: list[list[str]] = [[] for _ in range(max(1, min(n, len(runs))))]
    load = [0.0] * len(groups)
    for k in sorted(runs, key=lambda k: -cost[k]):  # longest first onto the lightest group
        i = int(np.argmin(load))
        groups[i] += sorted(runs[k], key=run.rounds_of)
        load[i] += cost[k]
    return [g for g in groups if g]


def _train_group(cfg: StackingConfig, methods: Sequence[str], log_path: str,
                 not_evaluated: Sequence[str] = (), sources: dict | None = None) -> None:
    """Process body of ``run(train_workers > 1)``: train ``methods`` and evaluate their final
    policies except ``not_evaluated`` (the parent evaluates those, and every earlier DAgger
    round, meanwhile: :func:`_parent_jobs`). Results land in the cache, where the parent finds
    them. ``sources``: the parent's keyed sources; a process that imported other code refuses
    to train (its files would not be the ones the parent waits for)."""
    import sys

    with open(log_path, "a", buffering=1) as log:
        sys.stdout = sys.stderr = log
        provenance.check_sources(sources or {})
        run = Run.of(cfg)
        data = load_data(run, progress=False)
        for m in methods:
            tr = train_method(run, m, data, progress=True)
            if m not in not_evaluated:
                evaluate_method(run, m, tr.net, data, progress=True)
            print(f"{m}: done ({tr.train_seconds / 60:.1f} min of training)", flush=True)


def _parent_jobs(run: StackingConfig | Run, groups: Sequence[Sequence[str]]
                 ) -> list[tuple[str, int]]:
    """The evaluations ``run`` leaves to its own process while the training processes go on,
    as ``(method, round)``: the BC policy of a training run that its process continues with
    DAgger rounds (round 0), and with ``eval_dagger_rounds`` every DAgger method's rounds before
    its last. Each can start once its checkpoint is complete
    (:func:`.training.checkpoint_complete`), so
    a training process runs only its training and its final evaluations."""
    run = Run.of(run)
    jobs = []
    for g in groups:
        for m in g:
            if not METHODS[m]["dagger"] and any(
                    METHODS[o]["dagger"] and run.stem(o) == run.stem(m) for o in g):
                jobs.append((m, 0))
            if run.cfg.eval_dagger_rounds:
                jobs += [(m, r) for r in range(1, run.rounds_of(m))]
    return jobs


def _run_parent_jobs(run: Run, data: StackingData, jobs, procs, progress: bool,
                     poll_s: float = 5.0) -> None:
    """Run ``jobs`` (:func:`_parent_jobs`) as their checkpoints complete, until every one ran
    and every training process ended; a failed process raises with its log."""
    import time

    pending = list(jobs)
    while True:
        for p, g, log in procs:
            if not p.is_alive() and p.exitcode != 0:
                raise RuntimeError(f"training process for {g} failed (exit code {p.exitcode}); "
                                   f"its log is {log}. Rerun to resume from the last checkpoint.")
        ready = [j for j in pending if checkpoint_complete(run, *j)]
        for m, r in ready:
            episodes = eval_episodes(run, data, rounds=r > 0)
            evaluate_method(run, m, load_policy(run, m, round_=r), data, progress,
                            episodes=episodes)
            pending.remove((m, r))
        alive = any(p.is_alive() for p, _, _ in procs)
        if not pending and not alive:
            return
        if not alive and not ready:
            raise RuntimeError(f"the training processes ended without the checkpoints of "
                               f"{pending}: rerun to resume")
        if not ready:
            time.sleep(poll_s)


def run(cfg: StackingConfig | Run, methods: Sequence[str] | None = None, callbacks_for=None,
        progress: bool = True) -> Results:
    """Train every method of ``cfg.methods`` (cached), evaluate them and the Demo policy.

    With ``cfg.train_workers > 1`` the methods train in that many processes at once
    (:func:`training_groups`; their logs go to ``Run.of(cfg).dir/train_<i>.log``, and
    ``callbacks_for`` is not called); this process evaluates the Demo policy meanwhile, then
    each BC pre-training whose process goes on with DAgger rounds and the DAgger rounds before
    the last as their checkpoints complete (:func:`_parent_jobs`), and then loads everything
    from the cache. Which process evaluates a policy changes no number.
    """
    the_run = Run.of(cfg)
    cfg = the_run.cfg
    methods = resolve_methods(cfg, methods or cfg.methods, progress)
    data = load_data(the_run, progress)
    if cfg.train_workers > 1:
        groups = training_groups(the_run, methods, cfg.train_workers)
        sub = the_run.with_config(eval_workers=max(1, cfg.eval_workers // len(groups)))
        jobs = _parent_jobs(the_run, groups)
        parent_evaluates = sorted({m for m, r in jobs if r == 0})
        ctx = spawn_context()  # its processes do not import a calling script (no guard needed)
        procs = []
        for i, g in enumerate(groups):
            log = the_run.folder() / f"train_{i}.log"
            # the process builds its own Run (its key describes the code it imports)
            p = ctx.Process(target=_train_group, args=(sub.cfg, g, str(log), parent_evaluates,
                                                       provenance.keyed_sources()),
                            daemon=False)
            p.start()
            procs.append((p, g, log))
            if progress:
                print(f"process {i}: {', '.join(g)} (log: {shown_path(log)})", flush=True)
        try:
            evals = [evaluate_scripted(sub, data, progress)]
            _run_parent_jobs(sub, data, jobs, procs, progress)
            for p, g, log in procs:
                p.join()
                if p.exitcode != 0:
                    raise RuntimeError(f"training process for {g} failed (exit code "
                                       f"{p.exitcode}); its log is {log}. Rerun to resume "
                                       "from the last checkpoint.")
        finally:
            for p, _, _ in procs:
                if p.is_alive():
                    p.terminate()
    else:
        evals = [evaluate_scripted(the_run, data, progress)]
    trained = {}
    for m in methods:
        trained[m] = train_method(the_run, m, data, callbacks_for, progress)
        evals.append(evaluate_method(the_run, m, trained[m].net, data, progress))
    evals = pd.concat(evals, ignore_index=True)
    rounds = by_round(the_run, evals, data, progress)
    return Results(evals, trained, rounds)
